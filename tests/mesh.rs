//! The face mesh (headless): topology, openings, normals, texture coordinates, export.

use facetrace::camera::Camera;
use facetrace::face3d::{self, Shape3};
use facetrace::fit::project_shape;
use facetrace::pictures::mesh::{self, Mesh, MeshOptions, N_COARSE, N_FOREHEAD, OPENINGS};
use facetrace::pose::Pose;
use facetrace::shape::{read_pts, Shape, N_POINTS};
use glam::{Vec2, Vec3};
use std::collections::HashSet;
use std::path::{Path, PathBuf};

const FRAME: (u32, u32) = (640, 480);

/// The shipped mean shape seen frontally 50 cm in front of the default camera.
fn frontal() -> (Shape3, Shape, Camera, Pose) {
    let model = face3d::default_model();
    let camera = Camera::from_frame_size(FRAME.0, FRAME.1);
    let pose = Pose {
        angles_deg: [0.0; 3],
        translation_cm: Vec3::new(0.0, 0.0, 50.0),
    };
    let shape2 = project_shape(&camera, &pose, &model.mean);
    let cam3 = model.mean.map(|p| pose.apply(p));
    (cam3, shape2, camera, pose)
}

fn edge_count(triangles: &[[u32; 3]]) -> usize {
    let e: HashSet<(u32, u32)> = triangles
        .iter()
        .flat_map(|&[a, b, c]| [(a, b), (b, c), (c, a)])
        .map(|(a, b)| (a.min(b), a.max(b)))
        .collect();
    e.len()
}

fn inside(poly: &[Vec2], p: Vec2) -> bool {
    let mut c = false;
    for i in 0..poly.len() {
        let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
        if (a.y > p.y) != (b.y > p.y) && p.x < a.x + (p.y - a.y) / (b.y - a.y) * (b.x - a.x) {
            c = !c;
        }
    }
    c
}

/// Triangles whose centroid, in the frame, lies inside opening `k` (landmark polygon).
fn triangles_in_opening(m: &Mesh, shape2: &Shape, k: usize) -> usize {
    let poly: Vec<Vec2> = OPENINGS[k].clone().map(|i| shape2[i]).collect();
    let px = |i: u32| m.uvs[i as usize] * Vec2::new(FRAME.0 as f32, FRAME.1 as f32) - 0.5;
    m.triangles
        .iter()
        .filter(|t| inside(&poly, t.iter().map(|&i| px(i)).sum::<Vec2>() / 3.0))
        .count()
}

#[test]
fn coarse_mesh_is_a_disk_with_three_openings_and_subdivision_quadruples_it() {
    let (s3, s2, ..) = frontal();
    let coarse = mesh::build(
        &s3,
        &s2,
        FRAME,
        &MeshOptions {
            subdivisions: 0,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(coarse.positions.len(), N_COARSE);
    assert_eq!(N_COARSE, 68 + N_FOREHEAD);
    let (v, e, f) = (
        coarse.positions.len() as i64,
        edge_count(&coarse.triangles) as i64,
        coarse.triangles.len() as i64,
    );
    // A disk with h holes has Euler characteristic 1 − h; every vertex is used.
    assert_eq!(v - e + f, 1 - 3, "V {v} E {e} F {f}");
    let used: HashSet<u32> = coarse.triangles.iter().flatten().copied().collect();
    assert_eq!(used.len(), N_COARSE);
    // Closed lips fill the mouth: one hole fewer.
    let closed = mesh::topology(true, false);
    let e2 = edge_count(&closed.triangles) as i64;
    assert_eq!(v - e2 + closed.triangles.len() as i64, 1 - 2);
    assert_eq!(closed.holes.len(), 2);
    // Closed eyes as well: no hole left.
    let solid = mesh::topology(true, true);
    let e3 = edge_count(&solid.triangles) as i64;
    assert_eq!(v - e3 + solid.triangles.len() as i64, 1);
    assert!(solid.holes.is_empty());

    let mut prev = coarse;
    for level in 1..=2 {
        let m = mesh::build(
            &s3,
            &s2,
            FRAME,
            &MeshOptions {
                subdivisions: level,
                ..Default::default()
            },
        )
        .unwrap();
        assert_eq!(m.triangles.len(), 4 * prev.triangles.len());
        assert_eq!(
            m.positions.len(),
            prev.positions.len() + edge_count(&prev.triangles)
        );
        assert_eq!(m.normals.len(), m.positions.len());
        assert_eq!(m.uvs.len(), m.positions.len());
        prev = m;
    }
    println!(
        "coarse {} triangles; 2 levels: {} vertices, {} triangles",
        f,
        prev.positions.len(),
        prev.triangles.len()
    );
}

#[test]
fn no_triangle_spans_the_eyes_or_the_mouth_unless_lips_are_closed() {
    let (s3, s2, ..) = frontal();
    for level in [0, 2] {
        let opts = MeshOptions {
            subdivisions: level,
            ..Default::default()
        };
        let m = mesh::build(&s3, &s2, FRAME, &opts).unwrap();
        for k in 0..3 {
            assert_eq!(
                triangles_in_opening(&m, &s2, k),
                0,
                "opening {k}, level {level}"
            );
        }
        // No triangle joins an upper and a lower point of an eye or of the inner lip.
        for t in &m.triangles {
            let lm: Vec<usize> = t
                .iter()
                .map(|&i| i as usize)
                .filter(|&i| i < N_POINTS)
                .collect();
            for o in OPENINGS {
                let on: Vec<usize> = lm.iter().copied().filter(|i| o.contains(i)).collect();
                assert!(on.len() < 3, "triangle {t:?} lies on an opening's contour");
            }
        }
        let closed = mesh::build(
            &s3,
            &s2,
            FRAME,
            &MeshOptions {
                closed_lips: true,
                ..opts
            },
        )
        .unwrap();
        assert!(triangles_in_opening(&closed, &s2, 2) > 0);
        assert_eq!(triangles_in_opening(&closed, &s2, 0), 0);
    }
}

#[test]
fn normals_are_unit_and_face_the_camera_for_a_frontal_pose() {
    let (s3, s2, ..) = frontal();
    let m = mesh::build(&s3, &s2, FRAME, &MeshOptions::default()).unwrap();
    let mut facing = 0;
    let mut worst = f32::INFINITY;
    for (p, n) in m.positions.iter().zip(&m.normals) {
        assert!((n.length() - 1.0).abs() < 1e-4, "normal {n} is not unit");
        let to_camera = (-*p).normalize();
        let c = n.dot(to_camera);
        worst = worst.min(c);
        if c > 0.0 {
            facing += 1;
        }
    }
    println!(
        "{facing} of {} normals face the camera; worst cosine {worst:.3}",
        m.positions.len()
    );
    assert_eq!(facing, m.positions.len(), "worst cosine {worst}");
    // The nose tip's and the mid-forehead's normals look almost straight at the camera.
    for i in [30usize, mesh::forehead_vertex(21) as usize] {
        let c = m.normals[i].dot((-m.positions[i]).normalize());
        assert!(c > 0.8, "vertex {i}: cosine {c}");
    }
}

#[test]
fn texture_coordinates_land_on_the_tracked_landmarks() {
    let (s3, s2, ..) = frontal();
    let m = mesh::build(&s3, &s2, FRAME, &MeshOptions::default()).unwrap();
    let size = Vec2::new(FRAME.0 as f32, FRAME.1 as f32);
    for i in 0..N_POINTS {
        let px = m.uvs[i] * size - 0.5;
        assert!(px.distance(s2[i]) < 1e-3, "landmark {i}: {px} vs {}", s2[i]);
    }
    // The forehead row is above the brows, in the frame and in 3D.
    for b in mesh::BROW_POINTS {
        let f = mesh::forehead_vertex(b) as usize;
        assert!(m.uvs[f].y * size.y - 0.5 < s2[b].y - 10.0);
        assert!(m.positions[f].y < s3[b].y - 2.0);
    }
    // Every other vertex lies inside the box of the coarse vertices' pixels.
    let coarse: Vec<Vec2> = m.uvs[..N_COARSE].to_vec();
    let lo = coarse.iter().copied().fold(Vec2::INFINITY, Vec2::min);
    let hi = coarse.iter().copied().fold(Vec2::NEG_INFINITY, Vec2::max);
    for uv in &m.uvs {
        assert!(uv.cmpge(lo - 1e-6).all() && uv.cmple(hi + 1e-6).all());
    }
    // Moving the 2D shape moves the texture coordinates with it, not the 3D positions.
    let shifted = s2.transformed(1.0, 0.0, Vec2::new(20.0, -10.0));
    let m2 = mesh::build(&s3, &shifted, FRAME, &MeshOptions::default()).unwrap();
    assert_eq!(m2.positions, m.positions);
    for (a, b) in m.uvs.iter().zip(&m2.uvs) {
        assert!(((*b - *a) * size - Vec2::new(20.0, -10.0)).length() < 1e-2);
    }
}

#[test]
fn basis_displacement_is_the_basis_length_at_the_landmarks() {
    let model = face3d::default_model();
    let d = mesh::basis_displacement(&model, 0, &MeshOptions::default()).unwrap();
    assert_eq!(
        d.len(),
        mesh::build(
            &model.mean,
            &Shape(model.mean.map(|p| p.truncate())),
            (1, 1),
            &MeshOptions::default()
        )
        .unwrap()
        .positions
        .len()
    );
    let sigma = model.variances[0].sqrt();
    for (i, (got, b)) in d.iter().zip(&model.bases[0]).enumerate() {
        let want = sigma * b.length();
        assert!(
            (got - want).abs() < 1e-4 * (1.0 + want),
            "point {i}: {got} vs {want}"
        );
    }
    assert!(d.iter().all(|x| x.is_finite() && *x >= 0.0));
    assert!(mesh::basis_displacement(&model, model.num_bases(), &MeshOptions::default()).is_err());
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("facetrace-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn assets() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("assets")
}

#[test]
fn obj_and_ply_exports_reread_with_the_right_counts_and_colours() {
    let model = face3d::default_model();
    let texture = image::open(assets().join("meanface.png"))
        .unwrap()
        .to_rgb8();
    let shape2 = read_pts(&assets().join("meanface.pts")).unwrap();
    let m = mesh::build(
        &model.mean,
        &shape2,
        texture.dimensions(),
        &MeshOptions::default(),
    )
    .unwrap();
    let dir = temp_dir("export");
    let obj = mesh::write_obj(&dir, "face", &m, &texture, "").unwrap();
    let text = std::fs::read_to_string(&obj).unwrap();
    let count = |prefix: &str| text.lines().filter(|l| l.starts_with(prefix)).count();
    assert_eq!(count("v "), m.positions.len());
    assert_eq!(count("vt "), m.positions.len());
    assert_eq!(count("vn "), m.positions.len());
    assert_eq!(count("f "), m.triangles.len());
    for l in text.lines().filter(|l| l.starts_with("f ")) {
        for corner in l.split_whitespace().skip(1) {
            let idx: Vec<usize> = corner.split('/').map(|s| s.parse().unwrap()).collect();
            assert_eq!(idx.len(), 3);
            assert!(idx.iter().all(|&i| i >= 1 && i <= m.positions.len()));
        }
    }
    // The first vertex re-reads as the first landmark.
    let v0: Vec<f32> = text
        .lines()
        .find(|l| l.starts_with("v "))
        .unwrap()
        .split_whitespace()
        .skip(1)
        .map(|s| s.parse().unwrap())
        .collect();
    assert!((Vec3::from_slice(&v0) - model.mean[0]).length() < 1e-4);
    assert!(text.contains("mtllib face.mtl"));
    let mtl = std::fs::read_to_string(dir.join("face.mtl")).unwrap();
    assert!(mtl.contains("map_Kd face.png"));
    let back = image::open(dir.join("face.png")).unwrap().to_rgb8();
    assert_eq!(back, texture);

    let colors = m.sample_colors(&texture);
    let ply = dir.join("face.ply");
    mesh::write_ply(&ply, &m, &colors, "").unwrap();
    let text = std::fs::read_to_string(&ply).unwrap();
    let (header, body) = text.split_once("end_header\n").unwrap();
    let declared = |what: &str| -> usize {
        header
            .lines()
            .find_map(|l| l.strip_prefix(&format!("element {what} ")))
            .unwrap()
            .parse()
            .unwrap()
    };
    assert_eq!(declared("vertex"), m.positions.len());
    assert_eq!(declared("face"), m.triangles.len());
    let lines: Vec<&str> = body.lines().collect();
    assert_eq!(lines.len(), m.positions.len() + m.triangles.len());
    // Landmark 30 (nose tip) carries the texture's colour at its pixel.
    let row: Vec<&str> = lines[30].split_whitespace().collect();
    assert_eq!(row.len(), 9);
    let rgb: Vec<u8> = row[6..].iter().map(|s| s.parse().unwrap()).collect();
    let p = shape2[30];
    let want = texture.get_pixel(p.x.round() as u32, p.y.round() as u32).0;
    assert_eq!(rgb, want.to_vec());
    for l in &lines[m.positions.len()..] {
        let f: Vec<usize> = l.split_whitespace().map(|s| s.parse().unwrap()).collect();
        assert_eq!(f[0], 3);
        assert!(f[1..].iter().all(|&i| i < m.positions.len()));
    }
    assert!(mesh::write_ply(&ply, &m, &colors[1..], "").is_err());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_options_and_inputs_are_refused() {
    let (s3, s2, ..) = frontal();
    let bad = |o: MeshOptions| mesh::build(&s3, &s2, FRAME, &o).is_err();
    assert!(bad(MeshOptions {
        subdivisions: 5,
        ..Default::default()
    }));
    assert!(bad(MeshOptions {
        forehead: 0.0,
        ..Default::default()
    }));
    assert!(mesh::build(&s3, &s2, (0, 480), &MeshOptions::default()).is_err());
    let mut nan = s2;
    nan[3].x = f32::NAN;
    assert!(mesh::build(&s3, &nan, FRAME, &MeshOptions::default()).is_err());
}

#[test]
fn frontal_texture_keeps_what_frontal_frames_saw() {
    let model = face3d::default_model();
    let (texture, shape2) = facetrace::eval::meanface::embedded();
    let opts = MeshOptions::default();
    let mut ft = mesh::FrontalTexture::new(128, &opts).unwrap();
    assert_eq!(
        ft.uvs().len(),
        mesh::build(&model.mean, &shape2, texture.dimensions(), &opts)
            .unwrap()
            .positions
            .len()
    );
    // A frontal frame: the mean face, its 3D shape 50 cm in front of the camera.
    let frontal = model.mean.map(|p| p + Vec3::new(0.0, 0.0, 50.0));
    let m = mesh::build(&frontal, &shape2, texture.dimensions(), &opts).unwrap();
    ft.add(&texture, &m).unwrap();
    let img = ft.composite();
    let seen = ft.weights().iter().filter(|&&w| w > 0.0).count();
    assert!(seen > 128 * 128 / 3, "{seen} texels seen");
    // The atlas texel of a landmark holds the frame's colour there (inside the mesh: on the
    // outline a texel also takes in what lies beyond it).
    for i in [30usize, 57, 19, 33] {
        let a = ft.landmark_pixel(i);
        let got = img.get_pixel(a.x.round() as u32, a.y.round() as u32).0;
        let p = shape2[i];
        let want = texture.get_pixel(p.x.round() as u32, p.y.round() as u32).0;
        for c in 0..3 {
            assert!(
                (got[c] as i32 - want[c] as i32).abs() <= 12,
                "landmark {i}: {got:?} vs {want:?}"
            );
        }
    }
    // A frame of pure blue seen with the head turned 80°: almost nothing faces that camera, so
    // the atlas stays the frontal frame's.
    let blue = image::RgbImage::from_pixel(256, 256, image::Rgb([0, 0, 255]));
    let pose = Pose {
        angles_deg: [0.0, 80.0, 0.0],
        translation_cm: Vec3::new(0.0, 0.0, 50.0),
    };
    let turned = model.mean.map(|p| pose.apply(p));
    let m2 = mesh::build(&turned, &shape2, texture.dimensions(), &opts).unwrap();
    ft.add(&blue, &m2).unwrap();
    let after = ft.composite();
    let a = ft.landmark_pixel(30);
    let nose = after.get_pixel(a.x.round() as u32, a.y.round() as u32).0;
    assert!(
        nose[2] < nose[0] + 20,
        "the turned frame took over the nose: {nose:?}"
    );
    assert_eq!(ft.frames(), 2);
    // A mesh built with other options is refused.
    let coarse = mesh::build(
        &frontal,
        &shape2,
        texture.dimensions(),
        &MeshOptions {
            subdivisions: 0,
            ..opts
        },
    )
    .unwrap();
    assert!(ft.add(&texture, &coarse).is_err());
}
