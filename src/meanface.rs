//! A statistical mean face: every annotated training face moved by the similarity that best
//! aligns its landmarks to the mean shape, then averaged pixel by pixel. No one's photo, and its
//! landmarks are known exactly (the mean shape), so tests can search it for a known answer.
//!
//! (The piecewise-affine warp over the face mesh, which gives a sharper mean, comes with the
//! mesh module; this similarity-aligned mean needs nothing but the shapes.)

use crate::asm::shape_model::{align, procrustes};
use crate::asm::train::AnnotatedFace;
use crate::error::{Error, Result};
use crate::shape::{mean_shape, Shape};
use glam::Vec2;
use image::RgbImage;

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
    let (_, mean) = procrustes(&shapes);
    let target = mean.transformed(radius / mean.rms_radius(), 0.0, Vec2::splat(0.5 * size as f32));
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
        // Output pixel -> source pixel.
        let back = align(&target, &face.shape, None);
        let (w, h) = (img.width() as f32, img.height() as f32);
        for y in 0..size {
            for x in 0..size {
                let p = back.apply(Vec2::new(x as f32, y as f32));
                if p.x < 0.0 || p.y < 0.0 || p.x > w - 1.0 || p.y > h - 1.0 {
                    continue;
                }
                let px = img.get_pixel(p.x.round() as u32, p.y.round() as u32);
                // 300-W crops pad with black where the photo ended: skip the padding.
                if px.0 == [0, 0, 0] {
                    continue;
                }
                let i = (y * size + x) as usize;
                for c in 0..3 {
                    sum[i][c] += px[c] as f32;
                }
                weight[i] += 1.0;
            }
        }
        progress(k + 1, faces.len());
    }
    let mut out = RgbImage::new(size, size);
    for (i, p) in out.pixels_mut().enumerate() {
        let w = weight[i].max(1.0);
        p.0 = [
            (sum[i][0] / w).round() as u8,
            (sum[i][1] / w).round() as u8,
            (sum[i][2] / w).round() as u8,
        ];
    }
    // The landmarks of the averaged image are the aligned mean of the shapes.
    let aligned: Vec<Shape> = shapes
        .iter()
        .map(|s| align(s, &target, None).apply_shape(s))
        .collect();
    Ok((out, mean_shape(&aligned)))
}
