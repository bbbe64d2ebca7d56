//! Drawing landmarks, their contours and detector boxes over an RGB image (for overlay PNGs).

use crate::landmarks::detect::FaceBox;
use crate::shape::{Shape, CONTOURS};
use glam::Vec2;
use image::RgbImage;

fn put(img: &mut RgbImage, x: i64, y: i64, c: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, image::Rgb(c));
    }
}

/// A 1-px line from `a` to `b`.
pub fn draw_line(img: &mut RgbImage, a: Vec2, b: Vec2, c: [u8; 3]) {
    if !(a.is_finite() && b.is_finite()) {
        return;
    }
    let steps = (b - a).abs().max_element().ceil().min(1.0e4) as usize + 1;
    for s in 0..=steps {
        let p = a.lerp(b, s as f32 / steps as f32);
        put(img, p.x.round() as i64, p.y.round() as i64, c);
    }
}

/// The contours of the iBUG scheme as lines and each landmark as a 3x3 dot.
pub fn draw_shape(img: &mut RgbImage, s: &Shape, c: [u8; 3]) {
    for contour in CONTOURS {
        for i in contour.first..contour.last {
            draw_line(img, s[i], s[i + 1], c);
        }
        if contour.closed {
            draw_line(img, s[contour.last], s[contour.first], c);
        }
    }
    for p in s.points() {
        if !p.is_finite() {
            continue;
        }
        let (x, y) = (p.x.round() as i64, p.y.round() as i64);
        for dy in -1..=1 {
            for dx in -1..=1 {
                put(img, x + dx, y + dy, [255, 40, 40]);
            }
        }
    }
}

pub fn draw_box(img: &mut RgbImage, b: &FaceBox, c: [u8; 3]) {
    let p0 = Vec2::new(b.x, b.y);
    let p1 = Vec2::new(b.x + b.width, b.y);
    let p2 = Vec2::new(b.x + b.width, b.y + b.height);
    let p3 = Vec2::new(b.x, b.y + b.height);
    for (a, e) in [(p0, p1), (p1, p2), (p2, p3), (p3, p0)] {
        draw_line(img, a, e, c);
    }
}
