//! A frontal texture accumulated over frames, so the face stays textured where the current
//! frame does not see it (the far cheek of a turned head).
//!
//! The texture is an atlas laid out like [`super::REFERENCE_LAYOUT`] seen frontally (x = the
//! atlas's middle column is the face's mirror plane). A frame is first seen in the atlas
//! ([`AtlasLayout::sample`]): texel by texel, through the mesh (a piecewise-affine warp), its
//! colour and how well the frame sees that texel, `seen = t⁴ · visible · inside` with
//! `t = (cos θ − MIN_COSINE) / (1 − MIN_COSINE)`, θ the angle between the surface normal
//! (interpolated from the mesh's smoothed vertex normals, so it varies smoothly) and the ray
//! to the camera, `visible` 1 where the texel is the nearest surface along its ray, falling to
//! 0 over [`DEPTH_RAMP_CM`] behind it (a depth buffer of the mesh in the frame: the cheek behind
//! the nose), and `inside` 0 within [`SILHOUETTE_PX`] of the mesh's silhouette in the frame,
//! rising to 1 over as much again (the outline, where the background shows). Triangles facing
//! away add nothing. Frontal views dominate; turned-away or hidden texels add nothing; and as
//! every weight falls smoothly to zero, frames blend without seams.
//! [`FrontalTexture::add_sample`] adds it with a weight of the whole frame (focus, fit).
//!
//! [`FrontalTexture::composite`] makes the picture: each texel the weighted mean of what the
//! frames saw, with a share of its mirror texel's that grows as its own weight shrinks (so a
//! texel no frame saw is its mirror's, and the change from seen to mirrored is gradual), and
//! texels neither side saw filled from their neighbours (a push-pull pyramid), so nothing of
//! an unseen colour shows at the mesh's edges.
//!
//! `facetrace demo --texture --texture-out DIR` writes the atlases of the demo clip (the clip
//! texture, the truth, the error and weight per texel, where background shows).

use super::{build, coarse_vertices, Mesh, MeshOptions, REFERENCE_LAYOUT};
use crate::error::{Error, Result};
use crate::face3d::Shape3;
use crate::pictures::sampling::{bilinear, scan_triangle};
use crate::shape::{Shape, N_POINTS};
use glam::{Vec2, Vec3};
use image::{Rgb, RgbImage};

/// Surfaces seen at a cosine below this add nothing.
pub const MIN_COSINE: f32 = 0.2;
/// How far behind the nearest surface (cm) a texel's visibility falls from 1 to 0, after the
/// same distance of tolerance.
pub const DEPTH_RAMP_CM: f32 = 0.5;
/// The depth buffer's resolution, a share of the frame's each way (it only needs to tell the
/// cheek from the nose in front of it, and the silhouette to a pixel or two).
pub const DEPTH_SCALE: f32 = 0.5;
/// Frame pixels this close (px) to the edge of the mesh's silhouette add nothing; the weight
/// rises to 1 over the same distance again. The outline there mixes in the background (the
/// fitted outline is a pixel or two off the face's, and the face's edge is anti-aliased).
pub const SILHOUETTE_PX: f32 = 4.0;
/// The summed weight below which a texel's own colour gives way to its neighbours' (a frame
/// that saw it barely, as at the silhouette, may have seen the background). At 0.05 one texel
/// at the chin's edge showed the background on the demo clip (`facetrace demo --texture`); at
/// 0.12 none does, and the clip texture's error is the same to a hundredth of a grey level.
pub const FAINT: f32 = 0.12;
/// Rings of texels around the seen ones that take the nearest seen colour (within the mesh)
/// before the rest is filled smoothly.
pub const EXTEND_TEXELS: usize = 6;
/// The summed weight at which a texel counts as seen well enough to need nothing of its mirror
/// (a quarter of one frontal view).
pub const WELL_SEEN: f32 = 0.25;

/// Where a mesh's vertices lie in a square atlas: what frames are seen through.
#[derive(Clone, Debug, PartialEq)]
pub struct AtlasLayout {
    size: u32,
    opts: MeshOptions,
    /// Per mesh vertex, where it sits in the atlas (0..1, like [`Mesh::uvs`]).
    uvs: Vec<glam::Vec2>,
    /// The texels the mesh covers, each with its triangle and barycentrics, by triangle: the
    /// layout is fixed, so every frame is read through these without rasterising again.
    texels: std::sync::Arc<[AtlasTexel]>,
    triangles: usize,
}

/// An atlas texel and where in the mesh it lies.
#[derive(Clone, Copy, Debug, PartialEq)]
struct AtlasTexel {
    /// Row-major index.
    k: u32,
    triangle: u32,
    barycentric: [f32; 3],
}

/// Colour sums and weights over a square atlas.
#[derive(Clone, Debug)]
pub struct FrontalTexture {
    layout: AtlasLayout,
    sum: Vec<[f32; 3]>,
    weight: Vec<f32>,
    frames: usize,
}

/// One frame seen in the atlas: per texel (row-major) its colour and how well the frame sees
/// it (0: not at all, 1: squarely and unoccluded).
#[derive(Clone, Debug, PartialEq)]
pub struct FrameAtlas {
    pub size: u32,
    pub rgb: Vec<[f32; 3]>,
    pub seen: Vec<f32>,
}

impl FrameAtlas {
    /// The colours as an image; texels not seen are `fill`.
    pub fn image(&self, fill: [u8; 3]) -> RgbImage {
        RgbImage::from_fn(self.size, self.size, |x, y| {
            let k = (y * self.size + x) as usize;
            if self.seen[k] > 0.0 {
                Rgb(self.rgb[k].map(|v| v.round().clamp(0.0, 255.0) as u8))
            } else {
                Rgb(fill)
            }
        })
    }
}

impl AtlasLayout {
    /// A `size` x `size` atlas for meshes built with `opts`.
    pub fn new(size: u32, opts: &MeshOptions) -> Result<AtlasLayout> {
        if !(16..=4096).contains(&size) {
            return Err(Error::Invalid(format!(
                "frontal texture: size {size}, expected 16..=4096"
            )));
        }
        let layout = Shape(REFERENCE_LAYOUT.map(|[x, y]| Vec2::new(x, y)));
        let flat3: Shape3 = layout.0.map(|p| p.extend(0.0));
        let (_, coarse) = coarse_vertices(&flat3, &layout, opts.forehead);
        let lo = coarse.iter().copied().fold(Vec2::INFINITY, Vec2::min);
        let hi = coarse.iter().copied().fold(Vec2::NEG_INFINITY, Vec2::max);
        let margin = 0.04 * size as f32;
        let scale = (size as f32 - 2.0 * margin) / (hi - lo).max_element();
        // The layout is symmetric about x = 0: put that on the middle column, so that texel
        // (x, y) and (size − 1 − x, y) are mirror images.
        let centre = Vec2::new(0.0, 0.5 * (lo.y + hi.y));
        let half = 0.5 * size as f32 - 0.5;
        let atlas = Shape(layout.0.map(|p| (p - centre) * scale + Vec2::splat(half)));
        let m = build(&flat3, &atlas, (size, size), opts)?;
        // Each texel in the triangle it lies deepest inside (a little past the edges counts,
        // so neighbouring triangles leave no cracks).
        let n = (size * size) as usize;
        let mut best: Vec<Option<AtlasTexel>> = vec![None; n];
        let mut depth = vec![f32::NEG_INFINITY; n];
        let s = size as f32;
        for (t, tri) in m.triangles.iter().enumerate() {
            let dst = tri.map(|i| m.uvs[i as usize] * s - 0.5);
            scan_triangle(dst, (size, size), 1e-3, |x, y, l| {
                let k = (y * size + x) as usize;
                let inside = l[0].min(l[1]).min(l[2]);
                if inside > depth[k] {
                    depth[k] = inside;
                    best[k] = Some(AtlasTexel {
                        k: k as u32,
                        triangle: t as u32,
                        barycentric: l,
                    });
                }
            });
        }
        let mut texels: Vec<AtlasTexel> = best.into_iter().flatten().collect();
        texels.sort_by_key(|t| (t.triangle, t.k));
        Ok(AtlasLayout {
            size,
            opts: *opts,
            uvs: m.uvs,
            texels: texels.into(),
            triangles: m.triangles.len(),
        })
    }

    /// Where each vertex of a mesh built with the atlas's options lies in the atlas: give
    /// these to a mesh (`mesh.uvs = layout.uvs().to_vec()`) to draw it with an atlas image.
    pub fn uvs(&self) -> &[Vec2] {
        &self.uvs
    }

    pub fn size(&self) -> u32 {
        self.size
    }

    /// The texel mirroring texel `k` across the face's middle column.
    pub fn mirror(&self, k: usize) -> usize {
        let n = self.size as usize;
        let (x, y) = (k % n, k / n);
        y * n + (n - 1 - x)
    }

    /// The options meshes must be built with.
    pub fn options(&self) -> &MeshOptions {
        &self.opts
    }

    /// Where landmark `i` lies in the atlas, pixels.
    pub fn landmark_pixel(&self, i: usize) -> Vec2 {
        assert!(i < N_POINTS);
        self.uvs[i] * self.size as f32 - 0.5
    }

    /// How `frame` sees the atlas. `mesh` must be built with the atlas's options from the
    /// frame's landmarks and the 3D landmarks in the camera frame (the fitted pose applied), so
    /// that its uvs point into `frame` and its positions and normals give the depth and the
    /// viewing angle (camera at the origin).
    pub fn sample(&self, frame: &RgbImage, mesh: &Mesh) -> Result<FrameAtlas> {
        self.check(frame, mesh)?;
        let depth = DepthBuffer::new(mesh, frame.dimensions());
        let cosines = view_cosines(mesh);
        let depth = &depth;
        let cosines = &cosines;
        Ok(self.scan(frame, mesh, |tri| {
            let p = tri.map(|i| mesh.positions[i]);
            // Facing away (folded over in the frame: what the frame shows there is a surface
            // in front of it), or seen too obliquely at every corner.
            if (p[1] - p[0]).cross(p[2] - p[0]).dot(p[0]) >= 0.0
                || tri.iter().all(|&i| cosines[i] < MIN_COSINE)
            {
                return None;
            }
            let c = tri.map(|i| cosines[i]);
            let z = tri.map(|i| mesh.positions[i].z);
            Some(move |l: [f32; 3], q: Vec2| {
                let cos = l[0] * c[0] + l[1] * c[1] + l[2] * c[2];
                let t = ((cos - MIN_COSINE) / (1.0 - MIN_COSINE)).clamp(0.0, 1.0);
                let (nearest, inside) = depth.at(q);
                let behind = l[0] * z[0] + l[1] * z[1] + l[2] * z[2] - nearest;
                let visible = (2.0 - behind / DEPTH_RAMP_CM).clamp(0.0, 1.0);
                let inside = (inside / SILHOUETTE_PX - 1.0).clamp(0.0, 1.0);
                let t2 = t * t;
                t2 * t2 * visible * inside
            })
        }))
    }

    /// `frame` warped into the atlas through every triangle of `mesh` (built with the atlas's
    /// options; its uvs point into `frame`), with no regard to how it is seen: what a mesh
    /// textured with the frame itself shows (`seen` is 1 wherever the frame has a pixel).
    pub fn warp(&self, frame: &RgbImage, mesh: &Mesh) -> Result<FrameAtlas> {
        self.check(frame, mesh)?;
        Ok(self.scan(frame, mesh, |_| Some(|_: [f32; 3], _: Vec2| 1.0)))
    }

    fn check(&self, frame: &RgbImage, mesh: &Mesh) -> Result<()> {
        if mesh.positions.len() != self.uvs.len() || mesh.triangles.len() != self.triangles {
            return Err(Error::Invalid(format!(
                "frontal texture: a mesh of {} vertices and {} triangles, expected {} and {} (built with other options?)",
                mesh.positions.len(),
                mesh.triangles.len(),
                self.uvs.len(),
                self.triangles
            )));
        }
        let (fw, fh) = frame.dimensions();
        if fw == 0 || fh == 0 {
            return Err(Error::Invalid("frontal texture: empty frame".into()));
        }
        Ok(())
    }

    /// Visits every atlas texel of `mesh`'s triangles: `weigh(triangle)` gives None to skip the
    /// triangle, or the texel's weight from its barycentrics and its frame pixel; texels of
    /// weight 0 are not read.
    fn scan<W: Fn([f32; 3], Vec2) -> f32>(
        &self,
        frame: &RgbImage,
        mesh: &Mesh,
        weigh: impl Fn([usize; 3]) -> Option<W>,
    ) -> FrameAtlas {
        let n = (self.size * self.size) as usize;
        let mut out = FrameAtlas {
            size: self.size,
            rgb: vec![[0.0; 3]; n],
            seen: vec![0.0; n],
        };
        let (fw, fh) = frame.dimensions();
        let fsize = Vec2::new(fw as f32, fh as f32);
        let views: Vec<Option<(W, [Vec2; 3])>> = mesh
            .triangles
            .iter()
            .map(|tri| {
                let tri = tri.map(|i| i as usize);
                Some((weigh(tri)?, tri.map(|i| mesh.uvs[i] * fsize - 0.5)))
            })
            .collect();
        for t in self.texels.iter() {
            let Some((w, src)) = &views[t.triangle as usize] else {
                continue;
            };
            let l = t.barycentric;
            let q = l[0] * src[0] + l[1] * src[1] + l[2] * src[2];
            let seen = w(l, q);
            if seen > 0.0 {
                if let Some(rgb) = bilinear(frame, q) {
                    let k = t.k as usize;
                    out.rgb[k] = rgb;
                    out.seen[k] = seen;
                }
            }
        }
        out
    }
}

impl FrontalTexture {
    /// An empty `size` x `size` atlas for meshes built with `opts`.
    pub fn new(size: u32, opts: &MeshOptions) -> Result<FrontalTexture> {
        let layout = AtlasLayout::new(size, opts)?;
        let n = (size * size) as usize;
        Ok(FrontalTexture {
            layout,
            sum: vec![[0.0; 3]; n],
            weight: vec![0.0; n],
            frames: 0,
        })
    }

    /// The atlas the sums are over.
    pub fn layout(&self) -> &AtlasLayout {
        &self.layout
    }

    /// [`AtlasLayout::uvs`].
    pub fn uvs(&self) -> &[Vec2] {
        self.layout.uvs()
    }

    pub fn size(&self) -> u32 {
        self.layout.size
    }

    /// Frames added so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// The summed weight at each texel (0 where unseen), row-major.
    pub fn weights(&self) -> &[f32] {
        &self.weight
    }

    /// [`AtlasLayout::landmark_pixel`].
    pub fn landmark_pixel(&self, i: usize) -> Vec2 {
        self.layout.landmark_pixel(i)
    }

    /// Adds a frame seen by [`AtlasLayout::sample`], each texel weighted by `weight` (the
    /// whole frame's: its focus, its fit) times how well the frame sees it.
    pub fn add_sample(&mut self, sample: &FrameAtlas, weight: f32) {
        if sample.size == self.layout.size && weight > 0.0 && weight.is_finite() {
            for ((acc, w), (rgb, seen)) in self
                .sum
                .iter_mut()
                .zip(self.weight.iter_mut())
                .zip(sample.rgb.iter().zip(&sample.seen))
            {
                let v = weight * seen;
                if v > 0.0 {
                    for (a, c) in acc.iter_mut().zip(rgb) {
                        *a += v * c;
                    }
                    *w += v;
                }
            }
        }
        self.frames += 1;
    }

    /// Adds one frame with weight 1 ([`AtlasLayout::sample`], then
    /// [`FrontalTexture::add_sample`]).
    pub fn add(&mut self, frame: &RgbImage, mesh: &Mesh) -> Result<()> {
        let s = self.layout.sample(frame, mesh)?;
        self.add_sample(&s, 1.0);
        Ok(())
    }

    /// The atlas picture: seen texels their weighted mean, blended with their mirror texel's as
    /// their own weight falls below [`WELL_SEEN`]; texels whose weight and their mirror's come
    /// to less than [`FAINT`] blended toward (at 0: filled from) their neighbours: the nearest
    /// seen colour [`EXTEND_TEXELS`] rings out, beyond that a smooth fill. Grey when nothing
    /// was added.
    pub fn composite(&self) -> RgbImage {
        let n = self.layout.size as usize;
        let mut mean = vec![[0.0f32; 3]; n * n];
        let mut seen = vec![0.0f32; n * n];
        for y in 0..n {
            for x in 0..n {
                let k = y * n + x;
                let m = self.layout.mirror(k);
                let own = self.weight[k];
                let lack = (1.0 - own / WELL_SEEN).max(0.0);
                let share = lack * lack;
                let w = own + share * self.weight[m];
                if w > 0.0 {
                    let (a, b) = (self.sum[k], self.sum[m]);
                    mean[k] = std::array::from_fn(|c| (a[c] + share * b[c]) / w);
                    seen[k] = w;
                }
            }
        }
        let mut fill = mean.clone();
        let mut known: Vec<f32> = seen.iter().map(|&w| (w >= FAINT) as u8 as f32).collect();
        // The edge's own colour first (the face darkens toward its outline), then the rest.
        let mut open: Vec<usize> = self
            .layout
            .texels
            .iter()
            .map(|t| t.k as usize)
            .filter(|&k| known[k] == 0.0)
            .collect();
        for _ in 0..EXTEND_TEXELS {
            extend(&mut fill, &mut known, &mut open, n);
        }
        push_pull_fill(&mut fill, &mut known, n);
        RgbImage::from_fn(self.layout.size, self.layout.size, |x, y| {
            let k = (y as usize) * n + x as usize;
            let t = (seen[k] / FAINT).min(1.0);
            Rgb(std::array::from_fn(|c| {
                (fill[k][c] + t * (mean[k][c] - fill[k][c]))
                    .round()
                    .clamp(0.0, 255.0) as u8
            }))
        })
    }
}

/// Per vertex of a mesh in the camera frame (camera at the origin), the cosine between its
/// (smoothed) normal and the ray toward the camera.
fn view_cosines(mesh: &Mesh) -> Vec<f32> {
    mesh.positions
        .iter()
        .zip(&mesh.normals)
        .map(|(p, n)| n.dot(-p.normalize_or(Vec3::Z)))
        .collect()
}

/// The nearest depth (camera z, cm) of a mesh over the frame it covers, and how far (frame px)
/// each point lies inside the mesh's silhouette, at [`DEPTH_SCALE`] of the frame's resolution.
struct DepthBuffer {
    origin: (u32, u32),
    width: u32,
    height: u32,
    z: Vec<f32>,
    /// Distance (frame px, chamfer: 1 along a row or column, √2 diagonally) to the nearest
    /// pixel the mesh does not cover, up to `2 SILHOUETTE_PX`.
    inside: Vec<f32>,
}

impl DepthBuffer {
    fn new(mesh: &Mesh, (fw, fh): (u32, u32)) -> DepthBuffer {
        // Its own pixels, DEPTH_SCALE of the frame's each way.
        let fsize = Vec2::new(fw as f32, fh as f32) * DEPTH_SCALE;
        let px: Vec<Vec2> = mesh.uvs.iter().map(|uv| *uv * fsize - 0.5).collect();
        let frame_max = fsize.ceil() - 1.0;
        let lo = px
            .iter()
            .copied()
            .fold(Vec2::INFINITY, Vec2::min)
            .floor()
            .clamp(Vec2::ZERO, frame_max);
        let hi = px
            .iter()
            .copied()
            .fold(Vec2::NEG_INFINITY, Vec2::max)
            .ceil()
            .clamp(Vec2::ZERO, frame_max);
        let (width, height) = if hi.x >= lo.x && hi.y >= lo.y {
            ((hi.x - lo.x) as u32 + 1, (hi.y - lo.y) as u32 + 1)
        } else {
            (0, 0)
        };
        let mut z = vec![f32::INFINITY; (width * height) as usize];
        for tri in &mesh.triangles {
            let t = tri.map(|i| i as usize);
            let v = t.map(|i| px[i] - lo);
            let d = t.map(|i| mesh.positions[i].z);
            scan_triangle(v, (width, height), 1e-3, |x, y, l| {
                let k = (y * width + x) as usize;
                z[k] = z[k].min(l[0] * d[0] + l[1] * d[1] + l[2] * d[2]);
            });
        }
        let cap = 2.0 * SILHOUETTE_PX * DEPTH_SCALE;
        let mut inside = distance_inside(&z, width as usize, height as usize, cap);
        for d in inside.iter_mut() {
            *d /= DEPTH_SCALE;
        }
        DepthBuffer {
            origin: (lo.x as u32, lo.y as u32),
            width,
            height,
            z,
            inside,
        }
    }

    /// The nearest depth at frame pixel `q` and how far `q` lies inside the silhouette
    /// (infinite and 0 off the mesh).
    fn at(&self, q: Vec2) -> (f32, f32) {
        // In the buffer's pixels: the nearest for the depth, bilinear for the distance (so
        // that it falls smoothly toward the outline, not in steps of the coarser pixels).
        let gx = (q.x + 0.5) * DEPTH_SCALE - 0.5 - self.origin.0 as f32;
        let gy = (q.y + 0.5) * DEPTH_SCALE - 0.5 - self.origin.1 as f32;
        let (x0, y0) = (floor(gx), floor(gy));
        let (fx, fy) = (gx - x0 as f32, gy - y0 as f32);
        let (w, h) = (self.width as i64, self.height as i64);
        let inside = |x: i64, y: i64| {
            if x < 0 || y < 0 || x >= w || y >= h {
                0.0
            } else {
                self.inside[(y * w + x) as usize]
            }
        };
        let d = (inside(x0, y0) * (1.0 - fx) + inside(x0 + 1, y0) * fx) * (1.0 - fy)
            + (inside(x0, y0 + 1) * (1.0 - fx) + inside(x0 + 1, y0 + 1) * fx) * fy;
        let (x, y) = (x0 + (fx >= 0.5) as i64, y0 + (fy >= 0.5) as i64);
        if x < 0 || y < 0 || x >= w || y >= h {
            return (f32::INFINITY, 0.0);
        }
        (self.z[(y * w + x) as usize], d)
    }
}

/// `v.floor()` without a libm call (the default x86-64 target has no rounding instruction).
fn floor(v: f32) -> i64 {
    let t = v as i64;
    t - ((v < t as f32) as i64)
}

/// Per pixel of a `w` x `h` depth buffer, the chamfer distance to the nearest pixel outside it
/// or of infinite depth (uncovered), capped at `cap`: two passes, forward and back.
fn distance_inside(z: &[f32], w: usize, h: usize, cap: f32) -> Vec<f32> {
    const DIAGONAL: f32 = std::f32::consts::SQRT_2;
    let mut d: Vec<f32> = z
        .iter()
        .map(|v| if v.is_finite() { cap } else { 0.0 })
        .collect();
    // Outside the buffer counts as uncovered: distance 0 just past each border.
    let at = |d: &[f32], x: isize, y: isize| -> f32 {
        if x < 0 || y < 0 || x >= w as isize || y >= h as isize {
            0.0
        } else {
            d[y as usize * w + x as usize]
        }
    };
    for y in 0..h as isize {
        for x in 0..w as isize {
            let k = y as usize * w + x as usize;
            if d[k] > 0.0 {
                let n = (at(&d, x - 1, y) + 1.0)
                    .min(at(&d, x, y - 1) + 1.0)
                    .min(at(&d, x - 1, y - 1) + DIAGONAL)
                    .min(at(&d, x + 1, y - 1) + DIAGONAL);
                d[k] = d[k].min(n);
            }
        }
    }
    for y in (0..h as isize).rev() {
        for x in (0..w as isize).rev() {
            let k = y as usize * w + x as usize;
            if d[k] > 0.0 {
                let n = (at(&d, x + 1, y) + 1.0)
                    .min(at(&d, x, y + 1) + 1.0)
                    .min(at(&d, x + 1, y + 1) + DIAGONAL)
                    .min(at(&d, x - 1, y + 1) + DIAGONAL);
                d[k] = d[k].min(n);
            }
        }
    }
    d
}

/// One ring of growth of the known texels (weight > 0) of an `n` x `n` image into the `open`
/// ones: each with known 8-neighbours takes their mean (and leaves `open`).
fn extend(rgb: &mut [[f32; 3]], weight: &mut [f32], open: &mut Vec<usize>, n: usize) {
    let grown: Vec<(usize, [f32; 3])> = open
        .iter()
        .filter_map(|&k| {
            let (x, y) = (k % n, k / n);
            let (mut sum, mut count) = ([0.0f32; 3], 0.0f32);
            for ny in y.saturating_sub(1)..(y + 2).min(n) {
                for nx in x.saturating_sub(1)..(x + 2).min(n) {
                    let j = ny * n + nx;
                    if weight[j] > 0.0 {
                        for c in 0..3 {
                            sum[c] += rgb[j][c];
                        }
                        count += 1.0;
                    }
                }
            }
            (count > 0.0).then(|| (k, sum.map(|v| v / count)))
        })
        .collect();
    for &(k, c) in &grown {
        rgb[k] = c;
        weight[k] = 1.0;
    }
    open.retain(|&k| weight[k] == 0.0);
}

/// Fills the texels of weight 0 of an `n` x `n` image from their neighbours: each coarser level
/// of a pyramid averages the known texels below it, and an unknown texel takes the nearest
/// coarser level's value there (bilinear).
pub(crate) fn push_pull_fill(rgb: &mut [[f32; 3]], weight: &mut [f32], n: usize) {
    if n <= 1 || weight.iter().all(|&w| w > 0.0) {
        return;
    }
    if weight.iter().all(|&w| w <= 0.0) {
        rgb.fill([128.0; 3]);
        return;
    }
    let m = n.div_ceil(2);
    let mut coarse = vec![[0.0f32; 3]; m * m];
    let mut cw = vec![0.0f32; m * m];
    for y in 0..n {
        for x in 0..n {
            let k = y * n + x;
            if weight[k] > 0.0 {
                let c = (y / 2) * m + x / 2;
                for ch in 0..3 {
                    coarse[c][ch] += rgb[k][ch];
                }
                cw[c] += 1.0;
            }
        }
    }
    for (c, w) in coarse.iter_mut().zip(&cw) {
        if *w > 0.0 {
            for v in c.iter_mut() {
                *v /= w;
            }
        }
    }
    push_pull_fill(&mut coarse, &mut cw, m);
    for y in 0..n {
        for x in 0..n {
            let k = y * n + x;
            if weight[k] > 0.0 {
                continue;
            }
            // Texel centre in the coarse grid's coordinates.
            let cx = ((x as f32 + 0.5) / 2.0 - 0.5).clamp(0.0, (m - 1) as f32);
            let cy = ((y as f32 + 0.5) / 2.0 - 0.5).clamp(0.0, (m - 1) as f32);
            let (x0, y0) = (cx.floor() as usize, cy.floor() as usize);
            let (x1, y1) = ((x0 + 1).min(m - 1), (y0 + 1).min(m - 1));
            let (fx, fy) = (cx - x0 as f32, cy - y0 as f32);
            for ch in 0..3 {
                let a = coarse[y0 * m + x0][ch] * (1.0 - fx) + coarse[y0 * m + x1][ch] * fx;
                let b = coarse[y1 * m + x0][ch] * (1.0 - fx) + coarse[y1 * m + x1][ch] * fx;
                rgb[k][ch] = a * (1.0 - fy) + b * fy;
            }
            weight[k] = 1.0;
        }
    }
}
