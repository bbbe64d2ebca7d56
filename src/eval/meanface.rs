//! A statistical mean face: every annotated training face warped onto the mean shape and
//! averaged pixel by pixel. No one's photo, and its landmarks are known exactly (the mean
//! shape), so tests can search it for a known answer and the synthetic faces wear it.
//!
//! The warp is piecewise affine over the face mesh's coarse triangles ([`mesh::topology`] with
//! the eyes and mouth filled, the forehead row above the brows), so eyes, nose and mouth line
//! up face after face and the mean stays sharp; outside the mesh (hair, ears, neck) each face is
//! moved by the similarity that best aligns its landmarks.

use crate::error::{Error, Result};
use crate::landmarks::asm::shape_model::{align, procrustes};
use crate::landmarks::asm::train::AnnotatedFace;
use crate::pictures::mesh::{self, MeshOptions};
use crate::pictures::sampling::{bilinear, scan_triangle};
use crate::shape::Shape;
use glam::Vec2;
use image::RgbImage;

/// For each output pixel, the coarse triangle it lies in and its barycentric coordinates.
fn triangle_map(
    vertices: &[Vec2],
    triangles: &[[u32; 3]],
    size: u32,
) -> Vec<Option<(usize, [f32; 3])>> {
    let mut map = vec![None; (size * size) as usize];
    for (k, t) in triangles.iter().enumerate() {
        scan_triangle(
            t.map(|i| vertices[i as usize]),
            (size, size),
            0.0,
            |x, y, l| {
                map[(y * size + x) as usize] = Some((k, l));
            },
        );
    }
    map
}

/// Averages the faces into a `size` x `size` image in which the mean shape has RMS radius
/// `radius` and sits at the centre. Returns the image and that shape.
pub fn build(
    faces: &[AnnotatedFace],
    size: u32,
    radius: f32,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<(RgbImage, Shape)> {
    if faces.is_empty() {
        return Err(Error::Invalid("no faces to average".into()));
    }
    let shapes: Vec<Shape> = faces.iter().map(|f| f.shape).collect();
    let (_, mean) = procrustes(&shapes)?;
    let target = mean.transformed(
        radius / mean.rms_radius(),
        0.0,
        Vec2::splat(0.5 * size as f32),
    );
    let forehead = MeshOptions::default().forehead;
    let triangles = &mesh::topology(true, true).triangles;
    let map = triangle_map(&mesh::coarse_pixels(&target, forehead), triangles, size);
    let n = (size * size) as usize;
    let mut sum = vec![[0.0f32; 3]; n];
    let mut weight = vec![0.0f32; n];
    for (k, face) in faces.iter().enumerate() {
        let img = image::open(&face.image)
            .map_err(|e| Error::Image {
                path: face.image.clone(),
                msg: e.to_string(),
            })?
            .to_rgb8();
        let src = mesh::coarse_pixels(&face.shape, forehead);
        // Output pixel -> source pixel, outside the mesh.
        let back = align(&target, &face.shape, None);
        let (w, h) = (img.width() as f32, img.height() as f32);
        for y in 0..size {
            for x in 0..size {
                let i = (y * size + x) as usize;
                let p = match map[i] {
                    Some((t, b)) => {
                        let [u, v, s] = triangles[t].map(|j| src[j as usize]);
                        b[0] * u + b[1] * v + b[2] * s
                    }
                    None => back.apply(Vec2::new(x as f32, y as f32)),
                };
                if p.x < 0.0 || p.y < 0.0 || p.x > w - 1.0 || p.y > h - 1.0 {
                    continue;
                }
                // 300-W crops pad with black where the photo ended: skip the padding.
                if img.get_pixel(p.x.round() as u32, p.y.round() as u32).0 == [0, 0, 0] {
                    continue;
                }
                let Some(c) = bilinear(&img, p) else {
                    continue;
                };
                for ch in 0..3 {
                    sum[i][ch] += c[ch];
                }
                weight[i] += 1.0;
            }
        }
        progress(k + 1, faces.len());
    }
    let mut out = RgbImage::new(size, size);
    for (i, p) in out.pixels_mut().enumerate() {
        let w = weight[i].max(1.0);
        p.0 = sum[i].map(|v| (v / w).round() as u8);
    }
    Ok((out, target))
}

static MEAN_FACE_PNG: &[u8] = include_bytes!("../../assets/meanface.png");
static MEAN_FACE_PTS: &str = include_str!("../../assets/meanface.pts");

/// The shipped mean face (built by `facetrace build-mean-face` from the 300-W training faces)
/// and its 68 landmarks.
pub fn embedded() -> (RgbImage, Shape) {
    let img = image::load_from_memory(MEAN_FACE_PNG)
        .expect("the embedded mean face is a valid PNG")
        .to_rgb8();
    let shape = crate::shape::parse_pts(
        MEAN_FACE_PTS,
        std::path::Path::new("<embedded meanface.pts>"),
    )
    .expect("the embedded mean-face landmarks are valid");
    (img, shape)
}

/// One frame of a clip made from the mean face: the face moved by a similarity (scale, in-plane
/// rotation, translation of its centre) over a soft textured background, or the background
/// alone. Returns the frame and, when the face is shown, its exact landmarks.
pub fn moved_frame(
    face: &RgbImage,
    shape: &Shape,
    size: (u32, u32),
    placement: Option<(f32, f32, Vec2)>,
) -> (RgbImage, Option<Shape>) {
    let (w, h) = size;
    let c = Vec2::new(face.width() as f32, face.height() as f32) * 0.5;
    let mut out = RgbImage::from_fn(w, h, |x, y| {
        let v = 110.0 + 25.0 * ((x as f32 * 0.05).sin() * (y as f32 * 0.07).cos());
        image::Rgb([v as u8, (v * 0.95) as u8, (v * 0.9) as u8])
    });
    let Some((scale, angle, centre)) = placement else {
        return (out, None);
    };
    let rot = Vec2::from_angle(angle);
    let inv = Vec2::from_angle(-angle);
    for y in 0..h {
        for x in 0..w {
            // Output pixel -> mean-face pixel; a soft edge blends the tile into the background.
            let q = inv.rotate(Vec2::new(x as f32, y as f32) - centre) / scale + c;
            let edge = (q
                .min_element()
                .min(face.width() as f32 - 1.0 - q.x)
                .min(face.height() as f32 - 1.0 - q.y)
                / 16.0)
                .clamp(0.0, 1.0);
            if edge <= 0.0 {
                continue;
            }
            let src = face.get_pixel(q.x as u32, q.y as u32);
            let dst = out.get_pixel_mut(x, y);
            for k in 0..3 {
                dst[k] = (dst[k] as f32 * (1.0 - edge) + src[k] as f32 * edge).round() as u8;
            }
        }
    }
    let mut truth = *shape;
    for p in truth.0.iter_mut() {
        *p = rot.rotate(*p - c) * scale + centre;
    }
    (out, Some(truth))
}
