//! The face mesh: a fixed triangulation of the 68 landmarks, extended over the forehead and made
//! denser by subdivision, with per-vertex normals and texture coordinates taken from the video
//! frame the 2D landmarks were tracked in. Plain data, no GPU: the wgpu renderer, the exporters
//! (OBJ + MTL + PNG, PLY) and a CPU renderer all read the same [`Mesh`].
//!
//! How the mesh is made, once per frame, in [`build`]:
//! 1. The coarse vertices: the 68 landmarks (vertex `i` is landmark `i`), then [`N_FOREHEAD`]
//!    forehead vertices, one above each brow point (17..26), pushed up from it by
//!    [`MeshOptions::forehead`] times the face height (chin to mid-brow) and, in 3D, back from the
//!    face plane by a tenth of that height, so the forehead recedes as a real one does.
//! 2. The coarse triangles ([`topology`]): chosen once, on [`REFERENCE_LAYOUT`] (the frontal x, y
//!    of the shipped 3D mean shape): a Delaunay triangulation with the eye contours, the inner
//!    lip contour and the outline (jaw, then the forehead row) forced in as edges, then the
//!    triangles inside the eyes (unless [`MeshOptions::closed_eyes`]) and the mouth opening
//!    (unless [`MeshOptions::closed_lips`]) and outside the outline removed.
//! 3. [`MeshOptions::subdivisions`] levels of midpoint subdivision (each triangle into four). A
//!    new vertex's texture coordinate is the midpoint of its edge's; its position is the edge
//!    midpoint, or with [`MeshOptions::curved`] the midpoint of the cubic edge curve that the two
//!    end normals define (PN triangles), so the surface rounds between landmarks and still passes
//!    through them.
//! 4. Area-weighted per-vertex normals, averaged over their neighbours [`NORMAL_SMOOTHING`]
//!    times: the 68-landmark geometry creases where no landmark lies (from the eyes' inner
//!    corners down beside the nose), and a light would show every crease as a streak, as would
//!    the clip texture's weights (by other frames than their neighbours').
//!
//! [`FrontalTexture`] accumulates a frontal texture atlas over frames, weighted by how squarely
//! and how unoccluded each frame sees each texel, for when the current frame does not see the
//! whole face ([`crate::pictures::texture`] gathers a clip's texture with it).
//!
//! Axes are the 3D shape's (camera style: x right, y down, z away from the camera, cm); triangles
//! are wound so that `(b − a) × (c − a)` points toward the camera (−z) on a frontal face.

use crate::error::{Error, Result};
use crate::face3d::{FaceModel3d, Shape3};
use crate::shape::{Shape, N_POINTS};
use glam::{Vec2, Vec3};
use image::RgbImage;
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

mod frontal;
pub use frontal::{AtlasLayout, FrameAtlas, FrontalTexture};

/// The brow points (right brow 17..21, left brow 22..26) that each get a forehead vertex above.
pub const BROW_POINTS: std::ops::RangeInclusive<usize> = 17..=26;
/// Forehead vertices, one per brow point.
pub const N_FOREHEAD: usize = 10;
/// Vertices of the coarse mesh: the landmarks, then the forehead row.
pub const N_COARSE: usize = N_POINTS + N_FOREHEAD;
/// The chin landmark (bottom of the jaw), used for the face height.
const CHIN: usize = 8;
/// Rounds of averaging the mesh's vertex normals get (see the module's step 4).
pub const NORMAL_SMOOTHING: usize = 4;

/// The frontal layout the triangulation is chosen on: x, y (cm, y down) of the shipped 3D mean
/// shape S₀, symmetrised and rounded. Fixed here so that the mesh's topology does not change
/// when the 3D model is rebuilt.
pub const REFERENCE_LAYOUT: [[f32; 2]; N_POINTS] = [
    [-7.22, -4.17],
    [-7.13, -2.29],
    [-6.91, -0.45],
    [-6.53, 1.34],
    [-5.82, 3.04],
    [-4.69, 4.58],
    [-3.27, 5.94],
    [-1.73, 7.06],
    [0.00, 7.39],
    [1.73, 7.06],
    [3.27, 5.94],
    [4.69, 4.58],
    [5.82, 3.04],
    [6.53, 1.34],
    [6.91, -0.45],
    [7.13, -2.29],
    [7.22, -4.17], // jaw
    [-5.98, -4.99],
    [-5.08, -5.69],
    [-3.78, -5.87],
    [-2.44, -5.64],
    [-1.18, -5.16],
    [1.18, -5.16],
    [2.44, -5.64],
    [3.78, -5.87],
    [5.08, -5.69],
    [5.98, -4.99], // brows
    [0.00, -3.66],
    [0.00, -2.39],
    [0.00, -1.14],
    [0.00, 0.15], // nose bridge
    [-1.50, 0.78],
    [-0.77, 1.06],
    [0.00, 1.30],
    [0.77, 1.06],
    [1.50, 0.78], // nostrils
    [-4.49, -3.70],
    [-3.68, -4.08],
    [-2.73, -4.05],
    [-1.89, -3.46],
    [-2.78, -3.30],
    [-3.74, -3.33], // right eye
    [1.89, -3.46],
    [2.73, -4.05],
    [3.68, -4.08],
    [4.49, -3.70],
    [3.74, -3.33],
    [2.78, -3.30], // left eye
    [-2.84, 2.72],
    [-1.79, 2.47],
    [-0.73, 2.35],
    [0.00, 2.52],
    [0.73, 2.35],
    [1.79, 2.47],
    [2.84, 2.72],
    [1.83, 3.83],
    [0.79, 4.34],
    [0.00, 4.42],
    [-0.79, 4.34],
    [-1.83, 3.83], // outer lip
    [-2.41, 2.79],
    [-0.74, 2.89],
    [0.00, 2.97],
    [0.74, 2.89],
    [2.41, 2.79],
    [0.76, 3.44],
    [0.00, 3.54],
    [-0.76, 3.44], // inner lip
];

/// The openings the mesh leaves empty: right eye, left eye, and the mouth (inner lip).
pub const OPENINGS: [std::ops::RangeInclusive<usize>; 3] = [36..=41, 42..=47, 60..=67];

/// How to build the mesh.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MeshOptions {
    /// Levels of midpoint subdivision (0: the coarse mesh; each level multiplies the triangles
    /// by four). At most 4.
    pub subdivisions: u32,
    /// How far above the brows the forehead row sits, as a fraction of the face height (chin to
    /// mid-brow). Must be in (0, 1].
    pub forehead: f32,
    /// Triangulate the mouth opening (for a face tracked with closed lips).
    pub closed_lips: bool,
    /// Triangulate the eye openings (for drawing the eyes from a texture, as the synthetic
    /// faces do).
    pub closed_eyes: bool,
    /// Round the surface between vertices (PN-triangle edge curves) instead of flat midpoints.
    pub curved: bool,
}

impl Default for MeshOptions {
    fn default() -> Self {
        MeshOptions {
            subdivisions: 2,
            forehead: 0.3,
            closed_lips: false,
            closed_eyes: false,
            curved: true,
        }
    }
}

impl MeshOptions {
    fn validate(&self) -> Result<()> {
        if self.subdivisions > 4 {
            return Err(Error::Invalid(format!(
                "mesh: {} subdivision levels, at most 4",
                self.subdivisions
            )));
        }
        if !(self.forehead > 0.0 && self.forehead <= 1.0) {
            return Err(Error::Invalid(format!(
                "mesh: forehead fraction {} is not in (0, 1]",
                self.forehead
            )));
        }
        Ok(())
    }
}

/// A triangle mesh with one normal and one texture coordinate per vertex.
#[derive(Clone, Debug, PartialEq)]
pub struct Mesh {
    /// Vertex positions in the 3D shape's frame (cm). The first [`N_POINTS`] are the landmarks,
    /// the next [`N_FOREHEAD`] the forehead row, the rest subdivision vertices.
    pub positions: Vec<Vec3>,
    /// Unit normals, pointing out of the face (toward the camera on a frontal face), smoothed
    /// over [`NORMAL_SMOOTHING`] rounds.
    pub normals: Vec<Vec3>,
    /// Texture coordinates in the frame: (0, 0) is the frame's top-left corner and (1, 1) its
    /// bottom-right, so a pixel-centre point (x, y) has `((x + 0.5) / w, (y + 0.5) / h)`.
    pub uvs: Vec<Vec2>,
    pub triangles: Vec<[u32; 3]>,
}

/// The coarse triangulation of the [`N_COARSE`] vertices.
#[derive(Clone, Debug, PartialEq)]
pub struct Topology {
    pub triangles: Vec<[u32; 3]>,
    /// Openings left empty, as closed vertex loops (eyes; the mouth unless lips are closed).
    pub holes: Vec<Vec<u32>>,
    /// The outline: jaw 0..16, then the forehead row from above 26 back to above 17.
    pub outline: Vec<u32>,
}

/// The coarse triangulation for the chosen openings (computed once per choice).
pub fn topology(closed_lips: bool, closed_eyes: bool) -> &'static Topology {
    static CELLS: [OnceLock<Topology>; 4] = [const { OnceLock::new() }; 4];
    CELLS[closed_lips as usize + 2 * closed_eyes as usize]
        .get_or_init(|| triangulate_reference(closed_lips, closed_eyes))
}

/// Builds the mesh of one frame.
///
/// - `shape3`: the 68 landmarks in 3D (cm; model space, or the camera frame to draw the face
///   where the camera sees it).
/// - `shape2d`: the 68 landmarks tracked in the frame (0-based pixel centres): they set the
///   texture coordinates.
/// - `frame_size`: (width, height) of that frame in pixels.
///
/// Landmarks all at one place (or on a line) give a flat mesh whose normals fall back to −z, all
/// finite.
///
/// Errors: [`Error::Invalid`] for bad options, an empty frame or non-finite input;
/// [`Error::Numeric`] for coordinates so large that they overflow f32 on the way.
pub fn build(
    shape3: &Shape3,
    shape2d: &Shape,
    frame_size: (u32, u32),
    opts: &MeshOptions,
) -> Result<Mesh> {
    opts.validate()?;
    let (w, h) = frame_size;
    if w == 0 || h == 0 {
        return Err(Error::Invalid(format!("mesh: empty frame {w} x {h}")));
    }
    if !shape2d.is_finite() || !shape3.iter().all(|p| p.is_finite()) {
        return Err(Error::Invalid("mesh: a landmark is not finite".into()));
    }
    let (positions, pixels) = coarse_vertices(shape3, shape2d, opts.forehead);
    let topo = topology(opts.closed_lips, opts.closed_eyes);
    let mut positions = positions;
    let mut uvs: Vec<Vec2> = pixels
        .iter()
        .map(|p| Vec2::new((p.x + 0.5) / w as f32, (p.y + 0.5) / h as f32))
        .collect();
    let mut triangles = topo.triangles.clone();
    for _ in 0..opts.subdivisions {
        let normals = vertex_normals(&positions, &triangles);
        subdivide(
            &mut positions,
            &mut uvs,
            &mut triangles,
            &normals,
            opts.curved,
        );
    }
    let normals = smoothed_normals(
        &vertex_normals(&positions, &triangles),
        &triangles,
        NORMAL_SMOOTHING,
    );
    // Finite landmarks can still overflow f32 on the way (coordinates beyond about 1e18).
    if !positions.iter().all(|p| p.is_finite()) || !uvs.iter().all(|p| p.is_finite()) {
        return Err(Error::Numeric {
            stage: "mesh",
            msg: "the landmarks are too large: a vertex overflowed f32".into(),
        });
    }
    Ok(Mesh {
        positions,
        normals,
        uvs,
        triangles,
    })
}

/// The coarse vertices: the landmarks then the forehead row, in 3D and in the frame.
fn coarse_vertices(shape3: &Shape3, shape2d: &Shape, forehead: f32) -> (Vec<Vec3>, Vec<Vec2>) {
    let brow_mid3 = BROW_POINTS.map(|i| shape3[i]).sum::<Vec3>() / N_FOREHEAD as f32;
    let up3 = brow_mid3 - shape3[CHIN];
    let right3 = shape3[16] - shape3[0];
    // Away from the camera, perpendicular to the face's up direction.
    let mut back = up3.cross(right3);
    back -= back.dot(up3) / up3.length_squared().max(1e-12) * up3;
    let back = back.normalize_or_zero() * up3.length() * 0.1;
    let mut p3: Vec<Vec3> = shape3.to_vec();
    for i in BROW_POINTS {
        p3.push(shape3[i] + forehead * up3 + back);
    }
    (p3, coarse_pixels(shape2d, forehead))
}

/// The coarse vertices of a 2D shape: the landmarks, then the forehead row above the brows
/// (`forehead` times the chin-to-mid-brow height), in the order of [`topology`]'s indices.
pub fn coarse_pixels(shape2d: &Shape, forehead: f32) -> Vec<Vec2> {
    let brow_mid2 = BROW_POINTS.map(|i| shape2d[i]).sum::<Vec2>() / N_FOREHEAD as f32;
    let up2 = brow_mid2 - shape2d[CHIN];
    let mut p2: Vec<Vec2> = shape2d.0.to_vec();
    p2.extend(BROW_POINTS.map(|i| shape2d[i] + forehead * up2));
    p2
}

/// Index of the forehead vertex above brow point `brow` (17..=26).
pub fn forehead_vertex(brow: usize) -> u32 {
    (N_POINTS + brow - BROW_POINTS.start()) as u32
}

/// One level of midpoint subdivision, in place.
fn subdivide(
    positions: &mut Vec<Vec3>,
    uvs: &mut Vec<Vec2>,
    triangles: &mut Vec<[u32; 3]>,
    normals: &[Vec3],
    curved: bool,
) {
    let mut mid: HashMap<(u32, u32), u32> = HashMap::new();
    let mut midpoint = |a: u32, b: u32, positions: &mut Vec<Vec3>, uvs: &mut Vec<Vec2>| -> u32 {
        let key = (a.min(b), a.max(b));
        *mid.entry(key).or_insert_with(|| {
            let (pa, pb) = (positions[a as usize], positions[b as usize]);
            let mut p = 0.5 * (pa + pb);
            if curved {
                let (na, nb) = (normals[a as usize], normals[b as usize]);
                // Midpoint of the cubic Bézier edge of a PN triangle.
                p -= ((pb - pa).dot(na) * na + (pa - pb).dot(nb) * nb) / 8.0;
            }
            positions.push(p);
            uvs.push(0.5 * (uvs[a as usize] + uvs[b as usize]));
            (positions.len() - 1) as u32
        })
    };
    let mut out = Vec::with_capacity(4 * triangles.len());
    for &[a, b, c] in triangles.iter() {
        let ab = midpoint(a, b, positions, uvs);
        let bc = midpoint(b, c, positions, uvs);
        let ca = midpoint(c, a, positions, uvs);
        out.extend([[a, ab, ca], [ab, b, bc], [ca, bc, c], [ab, bc, ca]]);
    }
    *triangles = out;
}

/// Vertex normals averaged over their triangles' vertices `rounds` times.
fn smoothed_normals(normals: &[Vec3], triangles: &[[u32; 3]], rounds: usize) -> Vec<Vec3> {
    let mut n = normals.to_vec();
    for _ in 0..rounds {
        let mut acc = vec![Vec3::ZERO; n.len()];
        for t in triangles {
            let sum: Vec3 = t.iter().map(|&i| n[i as usize]).sum();
            for &i in t {
                acc[i as usize] += sum;
            }
        }
        for (v, a) in n.iter_mut().zip(acc) {
            *v = a.try_normalize().unwrap_or(*v);
        }
    }
    n
}

/// Area-weighted vertex normals, `(b − a) × (c − a)` summed over each vertex's triangles.
pub fn vertex_normals(positions: &[Vec3], triangles: &[[u32; 3]]) -> Vec<Vec3> {
    let mut n = vec![Vec3::ZERO; positions.len()];
    for t in triangles {
        let [a, b, c] = t.map(|i| positions[i as usize]);
        let f = (b - a).cross(c - a);
        for &i in t {
            n[i as usize] += f;
        }
    }
    n.into_iter()
        .map(|v| v.try_normalize().unwrap_or(Vec3::NEG_Z))
        .collect()
}

impl Mesh {
    /// Each undirected edge once, for a wireframe.
    pub fn edges(&self) -> Vec<[u32; 2]> {
        let mut e: Vec<[u32; 2]> = self
            .triangles
            .iter()
            .flat_map(|&[a, b, c]| [[a, b], [b, c], [c, a]])
            .map(|[a, b]| [a.min(b), a.max(b)])
            .collect();
        e.sort_unstable();
        e.dedup();
        e
    }

    /// The texture colour at each vertex (nearest pixel of `texture` at its uv, clamped).
    pub fn sample_colors(&self, texture: &RgbImage) -> Vec<[u8; 3]> {
        let (w, h) = texture.dimensions();
        self.uvs
            .iter()
            .map(|uv| {
                let x = (uv.x * w as f32 - 0.5).round().clamp(0.0, (w - 1) as f32) as u32;
                let y = (uv.y * h as f32 - 0.5).round().clamp(0.0, (h - 1) as f32) as u32;
                texture.get_pixel(x, y).0
            })
            .collect()
    }

    /// The centre and radius of a sphere around every vertex (centre: the bounding box's).
    pub fn bounding_sphere(&self) -> (Vec3, f32) {
        let min = self
            .positions
            .iter()
            .copied()
            .fold(Vec3::INFINITY, Vec3::min);
        let max = self
            .positions
            .iter()
            .copied()
            .fold(Vec3::NEG_INFINITY, Vec3::max);
        let c = 0.5 * (min + max);
        let r = self
            .positions
            .iter()
            .map(|p| p.distance(c))
            .fold(0.0f32, f32::max);
        (c, r)
    }
}

/// How far basis `basis` moves each vertex: the distance between the meshes of S₀ + σ Sᵢ and
/// S₀, with σ the basis coefficient's standard deviation (1 where the model records none), in cm.
pub fn basis_displacement(
    model: &FaceModel3d,
    basis: usize,
    opts: &MeshOptions,
) -> Result<Vec<f32>> {
    if basis >= model.num_bases() {
        return Err(Error::Invalid(format!(
            "basis {basis} does not exist: the model has {} bases (0-based)",
            model.num_bases()
        )));
    }
    let sigma = match model.variances.get(basis) {
        Some(v) if *v > 0.0 => v.sqrt(),
        _ => 1.0,
    };
    let mut coeffs = vec![0.0; basis + 1];
    coeffs[basis] = sigma;
    let moved = model.shape(&coeffs);
    // Any frame will do: only the positions are compared.
    let flat = Shape(REFERENCE_LAYOUT.map(|[x, y]| Vec2::new(x, y)));
    let a = build(&model.mean, &flat, (1, 1), opts)?;
    let b = build(&moved, &flat, (1, 1), opts)?;
    Ok(a.positions
        .iter()
        .zip(&b.positions)
        .map(|(p, q)| p.distance(*q))
        .collect())
}

// ---------------------------------------------------------------------------------------------
// Export

/// Writes `<dir>/<stem>.obj`, `<stem>.mtl` and `<stem>.png` (the texture): positions, texture
/// coordinates (OBJ's v axis points up, so `v = 1 − uv.y`) and normals, one material. Creates
/// `dir` if needed. Returns the OBJ's path.
/// `note` (e.g. the 3D model the face was fitted with) goes into a comment line when not empty.
pub fn write_obj(
    dir: &Path,
    stem: &str,
    mesh: &Mesh,
    texture: &RgbImage,
    note: &str,
) -> Result<PathBuf> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let obj = dir.join(format!("{stem}.obj"));
    let mtl = dir.join(format!("{stem}.mtl"));
    let png = dir.join(format!("{stem}.png"));
    texture.save(&png).map_err(|e| Error::Image {
        path: png.clone(),
        msg: e.to_string(),
    })?;
    let mut m = String::new();
    m.push_str("# facetrace face mesh material\nnewmtl face\n");
    m.push_str("Ka 1 1 1\nKd 1 1 1\nKs 0 0 0\nillum 1\n");
    m.push_str(&format!("map_Kd {stem}.png\n"));
    std::fs::write(&mtl, m).map_err(|e| Error::io(&mtl, e))?;
    let file = std::fs::File::create(&obj).map_err(|e| Error::io(&obj, e))?;
    let mut out = std::io::BufWriter::new(file);
    let io = |e| Error::io(&obj, e);
    writeln!(
        out,
        "# facetrace face mesh: {} vertices, {} triangles (cm; x right, y down, z away from the camera)",
        mesh.positions.len(),
        mesh.triangles.len()
    )
    .map_err(io)?;
    if !note.is_empty() {
        writeln!(out, "# {note}").map_err(io)?;
    }
    writeln!(out, "mtllib {stem}.mtl\no face").map_err(io)?;
    for p in &mesh.positions {
        writeln!(out, "v {:.5} {:.5} {:.5}", p.x, p.y, p.z).map_err(io)?;
    }
    for t in &mesh.uvs {
        writeln!(out, "vt {:.6} {:.6}", t.x, 1.0 - t.y).map_err(io)?;
    }
    for n in &mesh.normals {
        writeln!(out, "vn {:.5} {:.5} {:.5}", n.x, n.y, n.z).map_err(io)?;
    }
    writeln!(out, "usemtl face\ns 1").map_err(io)?;
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| i + 1);
        writeln!(out, "f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}").map_err(io)?;
    }
    out.flush().map_err(io)?;
    Ok(obj)
}

/// Writes an ASCII PLY with positions, normals and one colour per vertex (`colors`, e.g.
/// [`Mesh::sample_colors`]); `note` as in [`write_obj`].
pub fn write_ply(path: &Path, mesh: &Mesh, colors: &[[u8; 3]], note: &str) -> Result<()> {
    if colors.len() != mesh.positions.len() {
        return Err(Error::Invalid(format!(
            "PLY export: {} colours for {} vertices",
            colors.len(),
            mesh.positions.len()
        )));
    }
    let file = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    let mut out = std::io::BufWriter::new(file);
    let io = |e| Error::io(path, e);
    let note = if note.is_empty() {
        String::new()
    } else {
        format!("comment {note}\n")
    };
    write!(
        out,
        "ply\nformat ascii 1.0\n{note}comment facetrace face mesh (cm; x right, y down, z away from the camera)\n\
         element vertex {}\nproperty float x\nproperty float y\nproperty float z\n\
         property float nx\nproperty float ny\nproperty float nz\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\n\
         element face {}\nproperty list uchar int vertex_indices\nend_header\n",
        mesh.positions.len(),
        mesh.triangles.len()
    )
    .map_err(io)?;
    for ((p, n), c) in mesh.positions.iter().zip(&mesh.normals).zip(colors) {
        writeln!(
            out,
            "{:.5} {:.5} {:.5} {:.5} {:.5} {:.5} {} {} {}",
            p.x, p.y, p.z, n.x, n.y, n.z, c[0], c[1], c[2]
        )
        .map_err(io)?;
    }
    for [a, b, c] in &mesh.triangles {
        writeln!(out, "3 {a} {b} {c}").map_err(io)?;
    }
    out.flush().map_err(io)
}

// ---------------------------------------------------------------------------------------------
// The reference triangulation

/// The coarse vertices laid out frontally: [`REFERENCE_LAYOUT`] and its forehead row.
pub fn reference_vertices() -> Vec<Vec2> {
    let shape3: Shape3 = REFERENCE_LAYOUT.map(|[x, y]| Vec3::new(x, y, 0.0));
    let shape2 = Shape(REFERENCE_LAYOUT.map(|[x, y]| Vec2::new(x, y)));
    let (_, p2) = coarse_vertices(&shape3, &shape2, MeshOptions::default().forehead);
    p2
}

fn triangulate_reference(closed_lips: bool, closed_eyes: bool) -> Topology {
    let pts = reference_vertices();
    let mut tris = delaunay(&pts);
    let ring = |r: std::ops::RangeInclusive<usize>| r.map(|i| i as u32).collect::<Vec<u32>>();
    let mut outline: Vec<u32> = ring(0..=16);
    outline.extend(BROW_POINTS.rev().map(forehead_vertex));
    let mut loops = vec![outline.clone()];
    let mut holes: Vec<Vec<u32>> = Vec::new();
    for (k, opening) in OPENINGS.iter().enumerate() {
        let closed = if k == 2 { closed_lips } else { closed_eyes };
        if closed {
            loops.push(ring(opening.clone()));
        } else {
            holes.push(ring(opening.clone()));
        }
    }
    loops.extend(holes.iter().cloned());
    for l in &loops {
        for k in 0..l.len() {
            force_edge(&pts, &mut tris, l[k], l[(k + 1) % l.len()]);
        }
    }
    let poly = |l: &[u32]| l.iter().map(|&i| pts[i as usize]).collect::<Vec<Vec2>>();
    let outline_poly = poly(&outline);
    let hole_polys: Vec<Vec<Vec2>> = holes.iter().map(|h| poly(h)).collect();
    tris.retain(|t| {
        let c = t.iter().map(|&i| pts[i as usize]).sum::<Vec2>() / 3.0;
        inside(&outline_poly, c) && !hole_polys.iter().any(|h| inside(h, c))
    });
    // Wind each triangle so that its normal points toward the camera (−z) when frontal: with
    // y down, that is a negative 2D cross product.
    for t in tris.iter_mut() {
        let [a, b, c] = t.map(|i| pts[i as usize]);
        if (b - a).perp_dot(c - a) > 0.0 {
            t.swap(1, 2);
        }
    }
    tris.sort_unstable();
    Topology {
        triangles: tris,
        holes,
        outline,
    }
}

/// Whether `p` is inside the polygon (even-odd rule).
pub(crate) fn inside(poly: &[Vec2], p: Vec2) -> bool {
    let mut c = false;
    let n = poly.len();
    for i in 0..n {
        let (a, b) = (poly[i], poly[(i + 1) % n]);
        if (a.y > p.y) != (b.y > p.y) {
            let x = a.x + (p.y - a.y) / (b.y - a.y) * (b.x - a.x);
            if p.x < x {
                c = !c;
            }
        }
    }
    c
}

/// Bowyer–Watson Delaunay triangulation of distinct points.
fn delaunay(pts: &[Vec2]) -> Vec<[u32; 3]> {
    let n = pts.len() as u32;
    let (min, max) = pts
        .iter()
        .fold((Vec2::INFINITY, Vec2::NEG_INFINITY), |(lo, hi), p| {
            (lo.min(*p), hi.max(*p))
        });
    let c = 0.5 * (min + max);
    let r = (max - min).max_element() * 20.0;
    // A super-triangle around everything; its vertices are n, n + 1, n + 2.
    let mut all: Vec<Vec2> = pts.to_vec();
    all.push(c + Vec2::new(-r, -r));
    all.push(c + Vec2::new(r, -r));
    all.push(c + Vec2::new(0.0, r));
    let mut tris: Vec<[u32; 3]> = vec![[n, n + 1, n + 2]];
    for i in 0..n {
        let p = all[i as usize];
        let (bad, good): (Vec<[u32; 3]>, Vec<[u32; 3]>) = tris
            .into_iter()
            .partition(|t| in_circumcircle(t.map(|k| all[k as usize]), p));
        tris = good;
        // The boundary of the cavity: edges of bad triangles that no other bad triangle shares.
        let mut edges: Vec<(u32, u32)> = Vec::new();
        for t in &bad {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                if let Some(j) = edges.iter().position(|&(x, y)| x == b && y == a) {
                    edges.swap_remove(j);
                } else {
                    edges.push((a, b));
                }
            }
        }
        for (a, b) in edges {
            tris.push([a, b, i]);
        }
    }
    tris.retain(|t| t.iter().all(|&k| k < n));
    tris
}

/// Whether `p` is strictly inside the circumcircle of triangle `t` (either winding).
fn in_circumcircle(t: [Vec2; 3], p: Vec2) -> bool {
    let [a, b, c] = t.map(|v| (v - p).as_dvec2());
    let det = (a.length_squared()) * b.perp_dot(c) - (b.length_squared()) * a.perp_dot(c)
        + (c.length_squared()) * a.perp_dot(b);
    let orient = (b - a).perp_dot(c - a);
    det * orient.signum() > 1e-12
}

/// Whether segments ab and cd cross at a point interior to both.
fn segments_cross(a: Vec2, b: Vec2, c: Vec2, d: Vec2) -> bool {
    let o = |p: Vec2, q: Vec2, r: Vec2| (q - p).perp_dot(r - p);
    let (d1, d2) = (o(a, b, c), o(a, b, d));
    let (d3, d4) = (o(c, d, a), o(c, d, b));
    d1 * d2 < 0.0 && d3 * d4 < 0.0
}

/// Makes a-b an edge of the triangulation by flipping the edges that cross it.
fn force_edge(pts: &[Vec2], tris: &mut [[u32; 3]], a: u32, b: u32) {
    let has_edge = |tris: &[[u32; 3]]| tris.iter().any(|t| t.contains(&a) && t.contains(&b));
    let p = |i: u32| pts[i as usize];
    for _ in 0..10_000 {
        if has_edge(tris) {
            return;
        }
        let mut flipped = false;
        'search: for i in 0..tris.len() {
            for k in 0..3 {
                let (c, d) = (tris[i][k], tris[i][(k + 1) % 3]);
                if [c, d].contains(&a) || [c, d].contains(&b) {
                    continue;
                }
                if !segments_cross(p(a), p(b), p(c), p(d)) {
                    continue;
                }
                let x = tris[i][(k + 2) % 3];
                let Some(j) = (0..tris.len())
                    .find(|&j| j != i && tris[j].contains(&c) && tris[j].contains(&d))
                else {
                    continue;
                };
                let y = *tris[j].iter().find(|&&v| v != c && v != d).unwrap();
                // Flippable only if the quad c-x-d-y is convex: its diagonals cross.
                if !segments_cross(p(c), p(d), p(x), p(y)) {
                    continue;
                }
                tris[i] = [x, y, c];
                tris[j] = [y, x, d];
                flipped = true;
                break 'search;
            }
        }
        if !flipped {
            break;
        }
    }
    panic!("mesh: cannot force the edge {a}-{b} into the reference triangulation");
}
