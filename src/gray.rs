//! Grey-level images as the ASM sees them: f32 intensities on the 8-bit scale (0..255),
//! bilinear sampling, 2x pyramid reduction, a similarity-resampled crop and the Sobel magnitude.

use glam::Vec2;

#[derive(Clone, Debug, PartialEq)]
pub struct GrayImage {
    pub width: usize,
    pub height: usize,
    /// Row-major intensities, 0..255.
    pub data: Vec<f32>,
}

/// Rec. 601 luma of each RGB pixel of `rgb` into `out`.
fn luma(rgb: &[u8], out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        return unsafe { luma_avx2(rgb, out) };
    }
    luma_one_by_one(rgb, out);
}

#[inline(always)]
fn luma_one_by_one(rgb: &[u8], out: &mut [f32]) {
    for (o, p) in out.iter_mut().zip(rgb.chunks_exact(3)) {
        *o = 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32;
    }
}

/// [`luma_one_by_one`] for AVX2, eight pixels at a time, which the compiler turns into vector
/// code there (about 1.5 times as fast; the same arithmetic, so the same values).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn luma_avx2(rgb: &[u8], out: &mut [f32]) {
    let mut blocks = out.chunks_exact_mut(8);
    let mut pixels = rgb.chunks_exact(24);
    for (o, p) in (&mut blocks).zip(&mut pixels) {
        luma_one_by_one(p, o);
    }
    luma_one_by_one(pixels.remainder(), blocks.into_remainder());
}

/// One row of [`GrayImage::half`]: `out[x]` the mean of `top[2x..2x + 2]` and
/// `bottom[2x..2x + 2]`, each column's pair summed first.
fn half_row(top: &[f32], bottom: &[f32], out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        return unsafe { half_row_avx2(top, bottom, out) };
    }
    half_row_one_by_one(top, bottom, out);
}

#[inline(always)]
fn half_row_one_by_one(top: &[f32], bottom: &[f32], out: &mut [f32]) {
    let blocks = top.chunks_exact(2).zip(bottom.chunks_exact(2));
    for (o, (t, b)) in out.iter_mut().zip(blocks) {
        *o = 0.25 * ((t[0] + b[0]) + (t[1] + b[1]));
    }
}

/// [`half_row_one_by_one`] eight outputs at a time: the same additions in the same order, so
/// the same values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn half_row_avx2(top: &[f32], bottom: &[f32], out: &mut [f32]) {
    use std::arch::x86_64::*;
    let blocks = out.len() / 8;
    assert!(top.len() >= 16 * blocks && bottom.len() >= 16 * blocks);
    for k in 0..blocks {
        // SAFETY: 16 values from 16·k lie in both rows (the assertion), 8 from 8·k in out.
        unsafe {
            let (t, b) = (top.as_ptr().add(16 * k), bottom.as_ptr().add(16 * k));
            let columns =
                |i: usize| _mm256_add_ps(_mm256_loadu_ps(t.add(i)), _mm256_loadu_ps(b.add(i)));
            // Neighbouring columns summed: outputs 0 1, 4 5 | 2 3, 6 7 of the eight, then the
            // 64-bit quarters put back in order.
            let pairs = _mm256_hadd_ps(columns(0), columns(8));
            let pairs = _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(
                pairs,
            )));
            _mm256_storeu_ps(
                out.as_mut_ptr().add(8 * k),
                _mm256_mul_ps(_mm256_set1_ps(0.25), pairs),
            );
        }
    }
    let done = 8 * blocks;
    half_row_one_by_one(&top[2 * done..], &bottom[2 * done..], &mut out[done..]);
}

impl GrayImage {
    pub fn new(width: usize, height: usize) -> GrayImage {
        GrayImage {
            width,
            height,
            data: vec![0.0; width * height],
        }
    }

    /// Luma (Rec. 601) of an RGB image.
    pub fn from_rgb(img: &::image::RgbImage) -> GrayImage {
        let (w, h) = img.dimensions();
        let rgb = img.as_raw();
        let mut data = vec![0.0; rgb.len() / 3];
        luma(rgb, &mut data);
        GrayImage {
            width: w as usize,
            height: h as usize,
            data,
        }
    }

    pub fn from_luma8(img: &::image::GrayImage) -> GrayImage {
        let (w, h) = img.dimensions();
        GrayImage {
            width: w as usize,
            height: h as usize,
            data: img.as_raw().iter().map(|&v| v as f32).collect(),
        }
    }

    pub fn to_luma8(&self) -> ::image::GrayImage {
        let raw = self
            .data
            .iter()
            .map(|&v| {
                // Rounded half away from zero, as `f32::round` does, without its library call
                // (about one in five of a still's detection samples went to it).
                let v = v.clamp(0.0, 255.0);
                let t = v as u8;
                t + (v - t as f32 >= 0.5) as u8
            })
            .collect();
        ::image::GrayImage::from_raw(self.width as u32, self.height as u32, raw)
            .expect("buffer size matches dimensions")
    }

    #[inline]
    pub fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }

    /// Pixel at integer coordinates, clamped to the border.
    #[inline]
    pub fn at_clamped(&self, x: isize, y: isize) -> f32 {
        let x = x.clamp(0, self.width as isize - 1) as usize;
        let y = y.clamp(0, self.height as isize - 1) as usize;
        self.at(x, y)
    }

    /// Bilinear sample at a sub-pixel position (pixel centres at integer coordinates),
    /// clamped to the border so that search near the edge stays defined.
    #[inline]
    pub fn sample(&self, p: Vec2) -> f32 {
        let (x0, x1, fx) = tap(p.x, self.width);
        let (y0, y1, fy) = tap(p.y, self.height);
        let top = self.at(x0, y0) * (1.0 - fx) + self.at(x1, y0) * fx;
        let bottom = self.at(x0, y1) * (1.0 - fx) + self.at(x1, y1) * fx;
        top * (1.0 - fy) + bottom * fy
    }

    /// Bilinear sample at a point known to lie in `[0, width−1) x [0, height−1)`: no clamping,
    /// for the hot loops that check their whole window once.
    #[inline]
    pub fn sample_inside(&self, p: Vec2) -> f32 {
        let x0 = p.x as usize;
        let y0 = p.y as usize;
        let fx = p.x - x0 as f32;
        let fy = p.y - y0 as f32;
        let i = y0 * self.width + x0;
        let top = self.data[i] + (self.data[i + 1] - self.data[i]) * fx;
        let j = i + self.width;
        let bottom = self.data[j] + (self.data[j + 1] - self.data[j]) * fx;
        top + (bottom - top) * fy
    }

    /// Whether every point of the parallelogram `origin + s·u + t·v`, s, t in [0, 1], lies where
    /// `sample_inside` is valid.
    pub fn contains_parallelogram(&self, origin: Vec2, u: Vec2, v: Vec2) -> bool {
        let (w, h) = ((self.width - 1) as f32, (self.height - 1) as f32);
        [origin, origin + u, origin + v, origin + u + v]
            .iter()
            .all(|c| c.x >= 0.0 && c.y >= 0.0 && c.x < w && c.y < h)
    }

    /// The left-right mirror image: pixel x becomes `width − 1 − x`, so a point mirrors about
    /// `x = (width − 1) / 2` ([`crate::shape::Shape::mirrored`]).
    pub fn mirrored(&self) -> GrayImage {
        let mut out = self.clone();
        if self.width > 0 {
            for row in out.data.chunks_exact_mut(self.width) {
                row.reverse();
            }
        }
        out
    }

    /// The axis [`GrayImage::mirrored`] mirrors about.
    pub fn mirror_axis(&self) -> f32 {
        0.5 * (self.width as f32 - 1.0)
    }

    /// Half-size image, each pixel the mean of a 2x2 block (the next pyramid level).
    pub fn half(&self) -> GrayImage {
        let w = (self.width / 2).max(1);
        let h = (self.height / 2).max(1);
        let mut out = GrayImage::new(w, h);
        if self.width >= 2 && self.height >= 2 {
            // Every 2x2 block lies inside: two source rows at a time, nothing to clamp.
            for (y, row) in out.data.chunks_exact_mut(w).enumerate() {
                let top = &self.data[2 * y * self.width..][..2 * w];
                let bottom = &self.data[(2 * y + 1) * self.width..][..2 * w];
                half_row(top, bottom, row);
            }
            return out;
        }
        for y in 0..h {
            for x in 0..w {
                let (sx, sy) = (2 * x as isize, 2 * y as isize);
                out.data[y * w + x] = 0.25
                    * ((self.at_clamped(sx, sy) + self.at_clamped(sx, sy + 1))
                        + (self.at_clamped(sx + 1, sy) + self.at_clamped(sx + 1, sy + 1)));
            }
        }
        out
    }

    /// A `width` x `height` image whose pixel (u, v) is this image at `origin + (u, v) / scale`:
    /// the face frame the ASM works in, at a fixed face size whatever the input's.
    /// Downscaling by more than 2 first halves the source so the crop does not alias.
    pub fn resampled(&self, origin: Vec2, scale: f32, width: usize, height: usize) -> GrayImage {
        if scale < 0.5 && self.width > 2 && self.height > 2 {
            return self
                .half()
                .resampled(origin * 0.5, scale * 2.0, width, height);
        }
        let mut out = GrayImage::new(width, height);
        if self.width == 0 || self.height == 0 {
            return out;
        }
        // The grid is axis-aligned, so each column's x taps and each row's y taps are worked
        // out once (the same arithmetic as `sample`, so the same values).
        let inv = 1.0 / scale;
        let taps = |start: f32, n: usize, len: usize| -> Vec<(usize, usize, f32)> {
            (0..n).map(|i| tap(start + i as f32 * inv, len)).collect()
        };
        let columns = taps(origin.x, width, self.width);
        for ((y0, y1, fy), row) in taps(origin.y, height, self.height)
            .into_iter()
            .zip(out.data.chunks_exact_mut(width.max(1)))
        {
            let (r0, r1) = (&self.data[y0 * self.width..], &self.data[y1 * self.width..]);
            for (o, &(x0, x1, fx)) in row.iter_mut().zip(&columns) {
                let top = r0[x0] * (1.0 - fx) + r0[x1] * fx;
                let bottom = r1[x0] * (1.0 - fx) + r1[x1] * fx;
                *o = top * (1.0 - fy) + bottom * fy;
            }
        }
        out
    }

    /// Sobel gradient magnitude at an integer pixel (8-bit scale: up to about 1,440).
    #[inline]
    pub fn sobel_at(&self, x: isize, y: isize) -> f32 {
        // Saturating: a point far outside the image (cast from a huge f32) must still clamp.
        let p = |dx: isize, dy: isize| self.at_clamped(x.saturating_add(dx), y.saturating_add(dy));
        let gx = (p(1, -1) + 2.0 * p(1, 0) + p(1, 1)) - (p(-1, -1) + 2.0 * p(-1, 0) + p(-1, 1));
        let gy = (p(-1, 1) + 2.0 * p(0, 1) + p(1, 1)) - (p(-1, -1) + 2.0 * p(0, -1) + p(1, -1));
        (gx * gx + gy * gy).sqrt()
    }
}

/// The two pixels along one axis (of `len`, at least 1) that a bilinear sample at `t` blends, and
/// the weight of the second: `t` clamped to the image, so the border is repeated beyond it.
#[inline]
fn tap(t: f32, len: usize) -> (usize, usize, f32) {
    let t = t.clamp(0.0, (len - 1) as f32);
    let t0 = t.floor() as usize;
    (t0, (t0 + 1).min(len - 1), t - t0 as f32)
}

/// Coarse-to-fine levels: `levels[0]` is the full-resolution image, each next one half the size.
pub fn pyramid(base: GrayImage, levels: usize) -> Vec<GrayImage> {
    let mut out = vec![base];
    while out.len() < levels {
        let next = out.last().expect("pyramid has a base").half();
        out.push(next);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_resampled_crop_is_the_image_sampled_at_each_of_its_pixels() {
        let mut img = GrayImage::new(13, 9);
        for (i, v) in img.data.iter_mut().enumerate() {
            *v = ((i * 37) % 251) as f32;
        }
        // Off the image's edges on every side (clamped), and at a scale between 0.5 and 1.
        let (origin, scale) = (Vec2::new(-2.3, -1.7), 0.7);
        let crop = img.resampled(origin, scale, 15, 11);
        for v in 0..11 {
            for u in 0..15 {
                let p = origin + Vec2::new(u as f32, v as f32) * (1.0 / scale);
                assert_eq!(crop.at(u, v), img.sample(p), "pixel ({u}, {v})");
            }
        }
    }

    #[test]
    fn bilinear_sampling_reproduces_a_linear_ramp() {
        let mut img = GrayImage::new(8, 4);
        for y in 0..4 {
            for x in 0..8 {
                img.data[y * 8 + x] = 10.0 * x as f32 + y as f32;
            }
        }
        let v = img.sample(Vec2::new(2.25, 1.5));
        assert!((v - 24.0).abs() < 1e-4, "{v}");
    }

    #[test]
    fn half_averages_blocks() {
        let img = GrayImage {
            width: 2,
            height: 2,
            data: vec![0.0, 4.0, 8.0, 12.0],
        };
        assert_eq!(img.half().data, vec![6.0]);
    }

    #[test]
    fn luma_is_the_same_by_blocks_and_one_by_one() {
        // 13 x 7: blocks of eight pixels and three left over.
        let rgb = ::image::RgbImage::from_fn(13, 7, |x, y| {
            ::image::Rgb([
                (x * 19 + y) as u8,
                (x * y * 7) as u8,
                (250 - x * 3 - y) as u8,
            ])
        });
        let mut want = vec![0.0; 13 * 7];
        luma_one_by_one(rgb.as_raw(), &mut want);
        assert_eq!(GrayImage::from_rgb(&rgb).data, want);
        let p = rgb.get_pixel(12, 6).0.map(f32::from);
        assert_eq!(want[90], 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2]);
    }

    #[test]
    fn half_is_the_same_by_blocks_and_one_by_one() {
        // 37 x 9 of fractional values: 18 outputs a row, two blocks of eight and two left over.
        let mut img = GrayImage::new(37, 9);
        for (k, v) in img.data.iter_mut().enumerate() {
            *v = (k as f32 * 0.737).sin() * 100.0 + 101.3;
        }
        let half = img.half();
        assert_eq!((half.width, half.height), (18, 4));
        for y in 0..4 {
            let mut want = vec![0.0; 18];
            half_row_one_by_one(
                &img.data[2 * y * 37..][..36],
                &img.data[(2 * y + 1) * 37..][..36],
                &mut want,
            );
            assert_eq!(&half.data[y * 18..][..18], &want[..]);
            let (t, b) = (&img.data[2 * y * 37..], &img.data[(2 * y + 1) * 37..]);
            assert_eq!(want[17], 0.25 * ((t[34] + b[34]) + (t[35] + b[35])));
        }
    }

    #[test]
    fn to_luma8_rounds_as_round_does() {
        let values = [
            -3.0,
            -0.5,
            0.0,
            0.49999997,
            0.5,
            1.5,
            2.5,
            127.49,
            127.5,
            254.5,
            254.9,
            255.0,
            300.0,
            f32::NAN,
        ];
        let img = GrayImage {
            width: values.len(),
            height: 1,
            data: values.to_vec(),
        };
        let want: Vec<u8> = values
            .iter()
            .map(|v| v.round().clamp(0.0, 255.0) as u8)
            .collect();
        assert_eq!(img.to_luma8().into_raw(), want);
    }
}
