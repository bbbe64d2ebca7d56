//! Pixel-level helpers shared by everything that resamples images through triangles: the
//! mesh's frontal texture atlas, the mean face's piecewise-affine warp and the synthetic
//! renderer.

use glam::Vec2;
use image::RgbImage;

/// Bilinear colour at pixel-centre coordinates `p` (0-based); None outside the image.
pub fn bilinear(img: &RgbImage, p: Vec2) -> Option<[f32; 3]> {
    let (w, h) = img.dimensions();
    if w == 0
        || h == 0
        || !(p.x >= 0.0 && p.y >= 0.0)
        || p.x > (w - 1) as f32
        || p.y > (h - 1) as f32
    {
        return None;
    }
    // p is non-negative here, so truncation is the floor (and needs no libm call).
    let (x0, y0) = (p.x as u32, p.y as u32);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (p.x - x0 as f32, p.y - y0 as f32);
    let raw = img.as_raw();
    let px = |x: u32, y: u32| {
        let k = 3 * (y as usize * w as usize + x as usize);
        [raw[k] as f32, raw[k + 1] as f32, raw[k + 2] as f32]
    };
    let (a, b, c, d) = (px(x0, y0), px(x1, y0), px(x0, y1), px(x1, y1));
    Some(std::array::from_fn(|ch| {
        (a[ch] * (1.0 - fx) + b[ch] * fx) * (1.0 - fy) + (c[ch] * (1.0 - fx) + d[ch] * fx) * fy
    }))
}

/// The whole factor [`shrink`] divides a `w` x `h` image by, and the size it makes; None when
/// the image is within `max_pixels` already.
pub fn shrunk_size(w: usize, h: usize, max_pixels: usize) -> Option<(usize, usize, usize)> {
    let factor = (1..).find(|f| (w / f) * (h / f) <= max_pixels.max(1))?;
    (factor > 1).then_some((factor, w / factor, h / factor))
}

/// `img` made smaller by the least whole factor that brings it within `max_pixels` (each pixel
/// the mean of a factor x factor block; edge pixels that make no whole block are dropped), or
/// None when it is within already.
pub fn shrink(img: &RgbImage, max_pixels: usize) -> Option<RgbImage> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let (factor, sw, sh) = shrunk_size(w, h, max_pixels)?;
    let raw = img.as_raw();
    let mut out = vec![0u8; sw * sh * 3];
    let mut sums = vec![0u32; sw * 3];
    let area = (factor * factor) as u32;
    for (y, row) in out.chunks_exact_mut(sw * 3).enumerate() {
        sums.fill(0);
        for line in raw[y * factor * w * 3..].chunks_exact(w * 3).take(factor) {
            for (sum, block) in sums.chunks_exact_mut(3).zip(line.chunks_exact(factor * 3)) {
                for px in block.chunks_exact(3) {
                    sum[0] += px[0] as u32;
                    sum[1] += px[1] as u32;
                    sum[2] += px[2] as u32;
                }
            }
        }
        for (o, s) in row.iter_mut().zip(&sums) {
            *o = ((s + area / 2) / area) as u8;
        }
    }
    RgbImage::from_raw(sw as u32, sh as u32, out)
}

/// Calls `f(x, y, barycentrics)` for every pixel centre of a `width` x `height` grid inside
/// triangle `v` (or up to `slack` outside it in barycentric terms, so that neighbouring
/// triangles leave no cracks). Degenerate or non-finite triangles visit nothing.
pub fn scan_triangle(
    v: [Vec2; 3],
    (width, height): (u32, u32),
    slack: f32,
    mut f: impl FnMut(u32, u32, [f32; 3]),
) {
    let area = (v[1] - v[0]).perp_dot(v[2] - v[0]);
    // NaN vertices give a NaN area, which fails this test too.
    if area.is_nan() || area.abs() < 1e-9 || width == 0 || height == 0 {
        return;
    }
    let lo = v[0].min(v[1]).min(v[2]).floor().max(Vec2::ZERO);
    let hi = v[0]
        .max(v[1])
        .max(v[2])
        .ceil()
        .min(Vec2::new(width as f32 - 1.0, height as f32 - 1.0));
    if !(hi.x >= lo.x && hi.y >= lo.y) {
        return;
    }
    for y in lo.y as u32..=hi.y as u32 {
        for x in lo.x as u32..=hi.x as u32 {
            let p = Vec2::new(x as f32, y as f32);
            let l0 = (v[1] - p).perp_dot(v[2] - p) / area;
            let l1 = (v[2] - p).perp_dot(v[0] - p) / area;
            let l2 = 1.0 - l0 - l1;
            if l0 >= -slack && l1 >= -slack && l2 >= -slack {
                f(x, y, [l0, l1, l2]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shrink_averages_whole_blocks_by_the_least_factor() {
        let img = RgbImage::from_fn(7, 4, |x, y| image::Rgb([(10 * x) as u8, (10 * y) as u8, 7]));
        assert!(shrink(&img, 28).is_none());
        // 7 x 4 = 28 pixels over 12: factor 2 gives 3 x 2; column 6 is dropped.
        let s = shrink(&img, 12).unwrap();
        assert_eq!(s.dimensions(), (3, 2));
        assert_eq!(shrunk_size(7, 4, 12), Some((2, 3, 2)));
        assert_eq!(shrunk_size(7, 4, 28), None);
        // Block (2, 1): x 4..6, y 2..4 -> red (40 + 50) / 2, green (20 + 30) / 2.
        assert_eq!(s.get_pixel(2, 1).0, [45, 25, 7]);
        assert_eq!(shrink(&img, 1).unwrap().dimensions(), (1, 1));
    }
}
