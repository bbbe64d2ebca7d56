//! The wgpu renderer, offscreen (feature `gui`). Pinned to Vulkan (lavapipe on CI) so snapshots
//! are stable. Without any Vulkan adapter the tests print a skip notice and pass, unless
//! `FACETRACE_REQUIRE_GPU=1` (CI sets it), when they fail. `UPDATE_SNAPSHOTS=1` rewrites the
//! reference images under tests/snapshots/.
#![cfg(feature = "gui")]

use facetrace::camera::Camera;
use facetrace::face3d;
use facetrace::fit::project_shape;
use facetrace::pictures::mesh::{self, Mesh, MeshOptions};
use facetrace::pictures::render::{
    FaceRenderer, Gpu, GraphicsApi, Mode, Offscreen, Scene, View, OFFSCREEN_FORMAT,
};
use facetrace::pose::Pose;
use facetrace::shape::read_pts;
use glam::{Vec2, Vec3};
use image::{Rgb, RgbImage, RgbaImage};
use std::path::PathBuf;

fn gpu() -> Option<Gpu> {
    match Gpu::new(GraphicsApi::Vulkan) {
        Ok(g) => {
            eprintln!("render tests on {}", g.describe());
            Some(g)
        }
        Err(e) => {
            if std::env::var("FACETRACE_REQUIRE_GPU").as_deref() == Ok("1") {
                panic!("FACETRACE_REQUIRE_GPU=1 but no Vulkan adapter: {e}");
            }
            eprintln!(
                "SKIPPED: no Vulkan adapter ({e}); set FACETRACE_REQUIRE_GPU=1 to fail instead"
            );
            None
        }
    }
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The shipped mean shape in model space, textured with the mean face image.
fn known_mesh() -> (Mesh, RgbImage) {
    let model = face3d::default_model();
    let texture = image::open(root().join("assets/meanface.png"))
        .unwrap()
        .to_rgb8();
    let shape2 = read_pts(&root().join("assets/meanface.pts")).unwrap();
    let m = mesh::build(
        &model.mean,
        &shape2,
        texture.dimensions(),
        &MeshOptions::default(),
    )
    .unwrap();
    (m, texture)
}

fn render(gpu: &Gpu, scene: &Scene, w: u32, h: u32) -> RgbaImage {
    let mut r = FaceRenderer::new(&gpu.device, OFFSCREEN_FORMAT);
    let target = Offscreen::new(gpu, w, h).unwrap();
    target.render(gpu, &mut r, scene).unwrap()
}

/// Compares with tests/snapshots/<name>.png: at most 0.5 % of pixels may differ by more than
/// 24 levels in a channel, and the mean absolute difference must stay under 1.5 levels.
fn check_snapshot(name: &str, img: &RgbaImage) {
    let path = root().join("tests/snapshots").join(format!("{name}.png"));
    if std::env::var("UPDATE_SNAPSHOTS").as_deref() == Ok("1") {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        img.save(&path).unwrap();
        eprintln!("updated {}", path.display());
        return;
    }
    let reference = match image::open(&path) {
        Ok(r) => r.to_rgba8(),
        Err(e) => panic!(
            "{}: {e} (run with UPDATE_SNAPSHOTS=1 to create it)",
            path.display()
        ),
    };
    assert_eq!(reference.dimensions(), img.dimensions(), "{name}: size");
    let mut bad = 0usize;
    let mut sum = 0u64;
    for (a, b) in reference.pixels().zip(img.pixels()) {
        let d = (0..4)
            .map(|c| (a[c] as i32 - b[c] as i32).unsigned_abs())
            .max()
            .unwrap();
        sum += (0..3)
            .map(|c| (a[c] as i32 - b[c] as i32).unsigned_abs() as u64)
            .sum::<u64>();
        if d > 24 {
            bad += 1;
        }
    }
    let n = (img.width() * img.height()) as usize;
    let mean = sum as f64 / (3 * n) as f64;
    let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("snapshot-{name}.png"));
    if bad * 200 > n || mean > 1.5 {
        img.save(&out).unwrap();
    }
    assert!(
        bad * 200 <= n && mean <= 1.5,
        "{name}: {bad} of {n} pixels differ, mean difference {mean:.2}; new render in {}",
        out.display()
    );
}

/// Pixels that are not the clear colour.
fn coverage(img: &RgbaImage) -> Vec<bool> {
    let bg = img.get_pixel(0, 0).0;
    img.pixels().map(|p| p.0 != bg).collect()
}

#[test]
fn offscreen_renders_match_the_reference_snapshots() {
    let Some(gpu) = gpu() else { return };
    let (m, tex) = known_mesh();
    let model = face3d::default_model();
    let basis0 = mesh::basis_displacement(&model, 0, &MeshOptions::default()).unwrap();
    let mut r = FaceRenderer::new(&gpu.device, OFFSCREEN_FORMAT);
    let target = Offscreen::new(&gpu, 256, 256).unwrap();
    let cases: Vec<(&str, Scene)> = vec![
        (
            "textured_frontal",
            Scene::new(&m, Some(&tex), View::orbit_around(&m, 0.0, 0.0)),
        ),
        (
            "shaded_yaw30_pitch10",
            Scene {
                mode: Mode::Shaded,
                ..Scene::new(&m, Some(&tex), View::orbit_around(&m, 30.0, 10.0))
            },
        ),
        (
            "wire_yaw-40",
            Scene {
                mode: Mode::Wire,
                ..Scene::new(&m, None, View::orbit_around(&m, -40.0, 0.0))
            },
        ),
        (
            "basis0_landmarks",
            Scene {
                mode: Mode::Basis(0),
                scalars: Some(&basis0),
                landmarks: true,
                ..Scene::new(&m, None, View::orbit_around(&m, 20.0, -10.0))
            },
        ),
        (
            "textured_wireframe_yaw60",
            Scene {
                wireframe: true,
                ..Scene::new(&m, Some(&tex), View::orbit_around(&m, 60.0, 0.0))
            },
        ),
    ];
    for (name, scene) in &cases {
        let img = target.render(&gpu, &mut r, scene).unwrap();
        // Every render shows a face-sized blob, not an empty or a full frame.
        let c = coverage(&img).iter().filter(|&&x| x).count();
        assert!(
            c > 256 * 256 / 8 && c < 256 * 256 * 3 / 4,
            "{name}: {c} pixels covered"
        );
        check_snapshot(name, &img);
    }
}

#[test]
fn yaw_plus_and_minus_30_give_mirrored_coverage() {
    let Some(gpu) = gpu() else { return };
    let (m, tex) = known_mesh();
    let (w, h) = (200u32, 200u32);
    let shot = |yaw: f32| {
        let scene = Scene {
            mode: Mode::Shaded,
            ..Scene::new(&m, Some(&tex), View::orbit_around(&m, yaw, 0.0))
        };
        coverage(&render(&gpu, &scene, w, h))
    };
    let (plus, minus, front) = (shot(30.0), shot(-30.0), shot(0.0));
    let at = |c: &[bool], x: u32, y: u32| c[(y * w + x) as usize];
    let iou = |f: &dyn Fn(u32, u32) -> (bool, bool)| {
        let (mut inter, mut union) = (0, 0);
        for y in 0..h {
            for x in 0..w {
                let (a, b) = f(x, y);
                inter += (a && b) as u32;
                union += (a || b) as u32;
            }
        }
        inter as f32 / union as f32
    };
    let mirrored = iou(&|x, y| (at(&plus, x, y), at(&minus, w - 1 - x, y)));
    let unmirrored = iou(&|x, y| (at(&plus, x, y), at(&minus, x, y)));
    let moved = iou(&|x, y| (at(&plus, x, y), at(&front, x, y)));
    println!("IoU mirrored {mirrored:.4}, unmirrored {unmirrored:.4}, +30 vs 0 {moved:.4}");
    assert!(mirrored > 0.97, "mirrored IoU {mirrored}");
    assert!(
        unmirrored < mirrored - 0.05,
        "the silhouette did not change: {unmirrored}"
    );
    assert!(moved < 0.97, "yaw 30 looks like yaw 0: {moved}");
    // The frontal view is itself symmetric.
    let sym = iou(&|x, y| (at(&front, x, y), at(&front, w - 1 - x, y)));
    assert!(sym > 0.97, "frontal symmetry {sym}");
}

#[test]
fn the_texture_lookup_puts_a_frame_pixel_where_the_camera_sees_it() {
    let Some(gpu) = gpu() else { return };
    let model = face3d::default_model();
    let (w, h) = (320u32, 240u32);
    let camera = Camera::from_frame_size(w, h);
    let pose = Pose {
        angles_deg: [5.0, -15.0, 3.0],
        translation_cm: Vec3::new(1.0, -0.5, 45.0),
    };
    let shape2 = project_shape(&camera, &pose, &model.mean);
    let cam3 = model.mean.map(|p| pose.apply(p));
    let m = mesh::build(&cam3, &shape2, (w, h), &MeshOptions::default()).unwrap();
    // A grey frame with a red patch on the nose tip (landmark 30) and a green one on the left
    // cheek, between landmarks 13 and 54.
    let mut frame = RgbImage::from_pixel(w, h, Rgb([90, 90, 90]));
    let red_at = shape2[30];
    let green_at = 0.5 * (shape2[13] + shape2[54]);
    let paint = |f: &mut RgbImage, c: Vec2, rgb: [u8; 3]| {
        for dy in -3i32..=3 {
            for dx in -3i32..=3 {
                let (x, y) = (c.x.round() as i32 + dx, c.y.round() as i32 + dy);
                f.put_pixel(x as u32, y as u32, Rgb(rgb));
            }
        }
    };
    paint(&mut frame, red_at, [250, 10, 10]);
    paint(&mut frame, green_at, [10, 250, 10]);
    let scene = Scene::new(
        &m,
        Some(&frame),
        View::Camera {
            camera,
            frame_size: (w, h),
        },
    );
    let img = render(&gpu, &scene, w, h);
    let px = |p: Vec2| img.get_pixel(p.x.round() as u32, p.y.round() as u32).0;
    let red = px(red_at);
    assert!(
        red[0] > 100 && red[0] > 3 * red[1] && red[0] > 3 * red[2],
        "nose tip {red:?}"
    );
    let green = px(green_at);
    assert!(green[1] > 100 && green[1] > 3 * green[0], "cheek {green:?}");
    // Away from the patches the face shows the grey frame, lit.
    let grey = px(0.5 * (shape2[30] + shape2[2]));
    assert!(
        (grey[0] as i32 - grey[1] as i32).abs() < 4 && grey[0] > 30,
        "{grey:?}"
    );
    // The same render at twice the size puts the patch at twice the coordinates.
    let big = render(&gpu, &scene, 2 * w, 2 * h);
    let p = (red_at + 0.5) * 2.0 - 0.5;
    let r2 = big.get_pixel(p.x.round() as u32, p.y.round() as u32).0;
    assert!(r2[0] > 3 * r2[1], "scaled render {r2:?}");
    // With the frame as background, pixels off the face show the frame.
    let with_bg = render(
        &gpu,
        &Scene {
            background: true,
            ..scene
        },
        w,
        h,
    );
    assert_eq!(&with_bg.get_pixel(3, 3).0[..3], &[90, 90, 90]);
}

#[test]
fn scenes_that_cannot_be_drawn_are_refused() {
    let Some(gpu) = gpu() else { return };
    let (m, tex) = known_mesh();
    let mut r = FaceRenderer::new(&gpu.device, OFFSCREEN_FORMAT);
    let view = View::orbit_around(&m, 0.0, 0.0);
    let scene = Scene {
        mode: Mode::Basis(0),
        ..Scene::new(&m, Some(&tex), view)
    };
    assert!(r.prepare(&gpu.device, &gpu.queue, &scene, 64, 64).is_err());
    let short = [0.0f32; 3];
    let scene = Scene {
        scalars: Some(&short),
        ..scene
    };
    assert!(r.prepare(&gpu.device, &gpu.queue, &scene, 64, 64).is_err());
    assert!(Offscreen::new(&gpu, 0, 64).is_err());
}
