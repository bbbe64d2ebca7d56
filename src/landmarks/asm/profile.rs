//! Local grey-level profiles: the normalised first derivative of the grey level sampled along
//! each landmark's contour normal (paper §1.1), shared by training and search so the two sample
//! exactly alike.

use crate::gray::GrayImage;
use crate::shape::{contour_neighbours, Shape, N_POINTS};
use glam::Vec2;

/// Unit normals to the shape's contours at every point (perpendicular to the chord between the
/// point's two neighbours along its contour).
pub fn normals(shape: &Shape) -> [Vec2; N_POINTS] {
    let nb = contour_neighbours();
    let mut out = [Vec2::X; N_POINTS];
    for (i, &(prev, next)) in nb.iter().enumerate() {
        let t = shape[next] - shape[prev];
        let n = Vec2::new(-t.y, t.x);
        out[i] = n.try_normalize().unwrap_or(Vec2::X);
    }
    out
}

/// Position of a level-0 point in pyramid level `level` (each level halves with 2x2 means, so a
/// level-l pixel centre sits at 2^l·x + (2^l − 1)/2 in level 0).
pub fn to_level(p: Vec2, level: usize) -> Vec2 {
    let f = (1u32 << level) as f32;
    (p - Vec2::splat(0.5 * (f - 1.0))) / f
}

pub fn from_level(p: Vec2, level: usize) -> Vec2 {
    let f = (1u32 << level) as f32;
    p * f + Vec2::splat(0.5 * (f - 1.0))
}

/// Derivative samples along the normal through `p`: value j is g(t + ½) − g(t − ½) at
/// t = j − `half`, for j in 0..2·`half`+1. Written into `out` (length 2·half+1).
pub fn derivatives(img: &GrayImage, p: Vec2, n: Vec2, half: usize, out: &mut [f32]) {
    let len = 2 * half + 1;
    debug_assert_eq!(out.len(), len);
    let mut prev = img.sample(p + n * (-(half as f32) - 0.5));
    for (j, o) in out.iter_mut().enumerate() {
        let t = j as f32 - half as f32 + 0.5;
        let g = img.sample(p + n * t);
        *o = g - prev;
        prev = g;
    }
}

/// Normalises a profile by the sum of its absolute values, which makes it invariant to global
/// contrast (Cootes & Taylor).
pub fn normalise(profile: &mut [f32]) {
    let s: f32 = profile.iter().map(|v| v.abs()).sum::<f32>() + 1e-3;
    for v in profile.iter_mut() {
        *v /= s;
    }
}

/// The normalised profile of length 2·half+1 at `p` along `n`.
pub fn sample(img: &GrayImage, p: Vec2, n: Vec2, half: usize) -> Vec<f32> {
    let mut out = vec![0.0; 2 * half + 1];
    derivatives(img, p, n, half, &mut out);
    normalise(&mut out);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ramp_gives_its_slope_as_derivative() {
        let mut img = GrayImage::new(40, 40);
        for y in 0..40 {
            for x in 0..40 {
                img.data[y * 40 + x] = 3.0 * x as f32;
            }
        }
        let mut d = vec![0.0; 9];
        derivatives(&img, Vec2::new(20.0, 20.0), Vec2::X, 4, &mut d);
        for v in &d {
            assert!((v - 3.0).abs() < 1e-4, "{d:?}");
        }
        let n = sample(&img, Vec2::new(20.0, 20.0), Vec2::X, 4);
        for v in &n {
            assert!((v - 1.0 / 9.0).abs() < 1e-3, "{n:?}");
        }
        // Along the other axis the ramp is flat.
        derivatives(&img, Vec2::new(20.0, 20.0), Vec2::Y, 4, &mut d);
        assert!(d.iter().all(|v| v.abs() < 1e-4));
    }

    #[test]
    fn level_mapping_round_trips() {
        let p = Vec2::new(13.25, 7.5);
        for l in 0..3 {
            assert!((from_level(to_level(p, l), l) - p).length() < 1e-5);
        }
    }
}
