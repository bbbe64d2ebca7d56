//! A learned refinement of the ASM fit, beyond the paper: a cascade of linear regressors from
//! local gradient-orientation descriptors to shape updates (supervised descent, Xiong & De la
//! Torre 2013). Each stage looks at the image around the current landmarks in a frame normalised
//! for the current similarity, and predicts the step toward the true shape.

use super::shape_model::{align, Similarity};
use crate::gray::GrayImage;
use crate::shape::{Shape, N_POINTS};
use glam::Vec2;

/// Samples per side of each landmark's descriptor window.
const GRID: usize = 8;
/// Orientation bins of the gradient histogram (signed, over 360°).
const BINS: usize = 8;
/// Descriptor length per landmark: 2 x 2 cells of BINS bins.
pub const DESC: usize = 4 * BINS;
/// Feature length: every landmark's descriptor plus a constant for the bias.
pub const FEATURES: usize = N_POINTS * DESC + 1;
/// RMS radius of the shape in the normalised frame, pixels.
pub const FRAME_RADIUS: f32 = 50.0;

/// Descriptor rows of a stage's regression matrix (all but the bias row).
pub const DESCRIPTOR_ROWS: usize = FEATURES - 1;

/// One stage: `Δshape = Σ_r φ_r W_r + bias`. W is stored as 8-bit integers with one scale per
/// output column: a quarter of the f32 size, so the six stages (1.8 MB) stay in cache between
/// searches; the rounding moves the result by far less than a pixel.
#[derive(Clone, Debug, PartialEq)]
pub struct Stage {
    /// Distance between descriptor samples, in frame pixels.
    pub spacing: f32,
    /// Row-major DESCRIPTOR_ROWS x 136; weight = q · scales[column].
    pub weights: Vec<i8>,
    pub scales: Vec<f32>,
    /// The constant row (136).
    pub bias: Vec<f32>,
}

impl Stage {
    /// Quantises a row-major FEATURES x 136 f32 matrix whose last row is the bias.
    pub fn from_f32(spacing: f32, w: &[f32]) -> Stage {
        let cols = 2 * N_POINTS;
        let mut scales = vec![0.0f32; cols];
        for r in 0..DESCRIPTOR_ROWS {
            for c in 0..cols {
                scales[c] = scales[c].max(w[r * cols + c].abs() / 127.0);
            }
        }
        let mut weights = vec![0i8; DESCRIPTOR_ROWS * cols];
        for r in 0..DESCRIPTOR_ROWS {
            for c in 0..cols {
                let s = scales[c];
                weights[r * cols + c] = if s > 0.0 {
                    (w[r * cols + c] / s).round().clamp(-127.0, 127.0) as i8
                } else {
                    0
                };
            }
        }
        Stage {
            spacing,
            weights,
            scales,
            bias: w[DESCRIPTOR_ROWS * cols..].to_vec(),
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Cascade {
    /// The frame's reference: the shape model's mean scaled to RMS radius FRAME_RADIUS.
    pub reference: Shape,
    pub stages: Vec<Stage>,
}

/// The image and its 2x pyramid, so descriptors sample at about one source pixel per sample.
pub struct Pyramid<'a> {
    /// The image itself: borrowed for a search, owned by a training set.
    image: std::borrow::Cow<'a, GrayImage>,
    /// Half, quarter and eighth size (while at least 32 px).
    halves: Vec<GrayImage>,
}

impl<'a> Pyramid<'a> {
    pub fn new(img: &'a GrayImage) -> Pyramid<'a> {
        Self::of(std::borrow::Cow::Borrowed(img))
    }

    /// A pyramid that keeps its image.
    pub fn owning(img: GrayImage) -> Pyramid<'static> {
        Pyramid::of(std::borrow::Cow::Owned(img))
    }

    fn of(image: std::borrow::Cow<'a, GrayImage>) -> Pyramid<'a> {
        let mut halves: Vec<GrayImage> = Vec::new();
        while halves.len() < 3 {
            let last = halves.last().unwrap_or(&image);
            if last.width < 32 || last.height < 32 {
                break;
            }
            let next = last.half();
            halves.push(next);
        }
        Pyramid { image, halves }
    }

    /// The level whose pixels are closest to (not larger than) `px_per_sample` source pixels,
    /// and its downscaling factor.
    pub fn level_for(&self, px_per_sample: f32) -> (&GrayImage, f32) {
        let mut level = 0;
        while level < self.halves.len() && (1u32 << (level + 1)) as f32 <= px_per_sample {
            level += 1;
        }
        let img = match level {
            0 => &*self.image,
            k => &self.halves[k - 1],
        };
        (img, (1u32 << level) as f32)
    }
}

/// The similarity from image pixels to the normalised frame of `shape`.
pub fn frame_of(shape: &Shape, reference: &Shape) -> Similarity {
    align(shape, reference, None)
}

/// Writes the descriptors of every landmark of `shape` into `out` (length FEATURES).
pub fn features(
    pyr: &Pyramid,
    shape: &Shape,
    to_frame: &Similarity,
    spacing: f32,
    out: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        return unsafe { features_avx2(pyr, shape, to_frame, spacing, out) };
    }
    features_with(
        pyr,
        shape,
        to_frame,
        spacing,
        out,
        |img, start, step, cells| sample_row_inside(img, start, step, 0, cells),
    )
}

/// [`features`] compiled for AVX2, reading eight samples of a row at once
/// ([`sample8_inside`]); the same arithmetic, so the same descriptors.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn features_avx2(
    pyr: &Pyramid,
    shape: &Shape,
    to_frame: &Similarity,
    spacing: f32,
    out: &mut [f32],
) {
    features_with(
        pyr,
        shape,
        to_frame,
        spacing,
        out,
        |img, start, step, cells| {
            // The gathers index with 32-bit offsets.
            if img.data.len() > i32::MAX as usize {
                return sample_row_inside(img, start, step, 0, cells);
            }
            let (eight, rest) = cells.split_at_mut(8);
            // SAFETY: AVX2 is enabled here, the caller's row lies inside the image, and every
            // offset into it fits in 32 bits.
            unsafe { sample8_inside(img, start, step, eight) };
            sample_row_inside(img, start, step, 8, rest);
        },
    )
}

/// Bilinear samples at `start + step·k` for k = first, first + 1, ... into `cells`, every one
/// inside the image (where [`GrayImage::sample_inside`] is valid).
#[inline(always)]
fn sample_row_inside(img: &GrayImage, start: Vec2, step: Vec2, first: usize, cells: &mut [f32]) {
    for (u, g) in cells.iter_mut().enumerate() {
        *g = img.sample_inside(start + step * (first + u) as f32);
    }
}

/// [`sample_row_inside`] for eight samples, by AVX2 gathers. The same operations in the same
/// order (no fused multiply-add), so the same values.
///
/// # Safety
/// The CPU must have AVX2, every `start + step·k`, k < 8, must lie in
/// `[0, width−1) x [0, height−1)`, and the image must hold at most `i32::MAX` pixels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn sample8_inside(img: &GrayImage, start: Vec2, step: Vec2, cells: &mut [f32]) {
    use std::arch::x86_64::*;
    assert!(cells.len() >= 8);
    let k = _mm256_setr_ps(0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0);
    let x = _mm256_add_ps(
        _mm256_set1_ps(start.x),
        _mm256_mul_ps(_mm256_set1_ps(step.x), k),
    );
    let y = _mm256_add_ps(
        _mm256_set1_ps(start.y),
        _mm256_mul_ps(_mm256_set1_ps(step.y), k),
    );
    // Truncation is the floor: the points are at non-negative coordinates.
    let (x0, y0) = (_mm256_cvttps_epi32(x), _mm256_cvttps_epi32(y));
    let fx = _mm256_sub_ps(x, _mm256_cvtepi32_ps(x0));
    let fy = _mm256_sub_ps(y, _mm256_cvtepi32_ps(y0));
    let w = img.width;
    let i = _mm256_add_epi32(_mm256_mullo_epi32(y0, _mm256_set1_epi32(w as i32)), x0);
    let p = img.data.as_ptr();
    // SAFETY: each point's 2x2 neighbourhood lies inside the image (the caller's promise), so
    // every index gathered from p, p + 1, p + w and p + w + 1 is within the data.
    unsafe {
        let a = _mm256_i32gather_ps::<4>(p, i);
        let b = _mm256_i32gather_ps::<4>(p.add(1), i);
        let c = _mm256_i32gather_ps::<4>(p.add(w), i);
        let d = _mm256_i32gather_ps::<4>(p.add(w + 1), i);
        let top = _mm256_add_ps(a, _mm256_mul_ps(_mm256_sub_ps(b, a), fx));
        let bottom = _mm256_add_ps(c, _mm256_mul_ps(_mm256_sub_ps(d, c), fx));
        let v = _mm256_add_ps(top, _mm256_mul_ps(_mm256_sub_ps(bottom, top), fy));
        _mm256_storeu_ps(cells.as_mut_ptr(), v);
    }
}

#[inline(always)]
fn features_with(
    pyr: &Pyramid,
    shape: &Shape,
    to_frame: &Similarity,
    spacing: f32,
    out: &mut [f32],
    row_inside: impl Fn(&GrayImage, Vec2, Vec2, &mut [f32]),
) {
    debug_assert_eq!(out.len(), FEATURES);
    let to_image = to_frame.inverse();
    let (img, f) = pyr.level_for(spacing / to_frame.scale());
    let offset = Vec2::splat(0.5 * (f - 1.0));
    // Frame axes in level pixels: one grid step along frame x and frame y.
    let ax = to_image.a.rotate(Vec2::X) * spacing / f;
    let ay = to_image.a.rotate(Vec2::Y) * spacing / f;
    let n = GRID + 2;
    let mut grid = [0.0f32; (GRID + 2) * (GRID + 2)];
    for i in 0..N_POINTS {
        let centre = (shape[i] - offset) / f;
        let start = centre - ax * (0.5 * (n - 1) as f32) - ay * (0.5 * (n - 1) as f32);
        let span = (n - 1) as f32;
        let inside = img.contains_parallelogram(start, ax * span, ay * span);
        for v in 0..n {
            let row = start + ay * v as f32;
            let cells = &mut grid[v * n..(v + 1) * n];
            if inside {
                row_inside(img, row, ax, cells);
            } else {
                for (u, g) in cells.iter_mut().enumerate() {
                    *g = img.sample(row + ax * u as f32);
                }
            }
        }
        // Each gradient's magnitude and signed orientation in bins, a row of the window at a
        // time (straight-line arithmetic, so it runs several lanes at once), then the votes.
        let mut mags = [0.0f32; GRID * GRID];
        let mut bins = [0.0f32; GRID * GRID];
        for v in 0..GRID {
            let (mag, pos) = (&mut mags[v * GRID..][..GRID], &mut bins[v * GRID..][..GRID]);
            let (left, right) = (
                &grid[(v + 1) * n..][..GRID],
                &grid[(v + 1) * n + 2..][..GRID],
            );
            let (up, down) = (&grid[v * n + 1..][..GRID], &grid[(v + 2) * n + 1..][..GRID]);
            for u in 0..GRID {
                let (gx, gy) = (right[u] - left[u], down[u] - up[u]);
                mag[u] = (gx * gx + gy * gy).sqrt();
                let p = fast_atan2(gy, gx) * (BINS as f32 / std::f32::consts::TAU);
                pos[u] = if p < 0.0 { p + BINS as f32 } else { p };
            }
        }
        let d = &mut out[i * DESC..(i + 1) * DESC];
        d.fill(0.0);
        for (k, (&mag, &pos)) in mags.iter().zip(&bins).enumerate() {
            if mag < 1e-6 {
                continue;
            }
            // Split linearly between the two nearest bins.
            let b0 = (pos as usize).min(BINS - 1);
            let b1 = (b0 + 1) % BINS;
            let w1 = pos - b0 as f32;
            let (v, u) = (k / GRID, k % GRID);
            let cell = (v / (GRID / 2)) * 2 + u / (GRID / 2);
            d[cell * BINS + b0] += mag * (1.0 - w1);
            d[cell * BINS + b1] += mag * w1;
        }
        // Normalise, clip and renormalise (as in SIFT) so lighting and contrast matter little.
        for _ in 0..2 {
            let norm = d.iter().map(|v| v * v).sum::<f32>().sqrt() + 1e-3;
            for v in d.iter_mut() {
                *v = (*v / norm).min(0.25);
            }
        }
    }
    out[FEATURES - 1] = 1.0;
}

/// atan2 to within about 0.3°, several times faster than the libm one; the histogram bins are
/// 45° wide, so the difference does not matter.
#[inline]
fn fast_atan2(y: f32, x: f32) -> f32 {
    use std::f32::consts::{FRAC_PI_2, PI};
    let (ax, ay) = (x.abs(), y.abs());
    let a = ax.min(ay) / ax.max(ay).max(1e-20);
    let s = a * a;
    let mut r = ((-0.046_496_475 * s + 0.159_314_22) * s - 0.327_622_76) * s * a + a;
    if ay > ax {
        r = FRAC_PI_2 - r;
    }
    if x < 0.0 {
        r = PI - r;
    }
    if y < 0.0 {
        r = -r;
    }
    r
}

/// The shape update of one stage for features `phi`, in frame coordinates (interleaved).
pub fn predict(stage: &Stage, phi: &[f32], delta: &mut [f32; 2 * N_POINTS]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        return unsafe { predict_avx2(stage, phi, delta) };
    }
    predict_with(stage, phi, delta)
}

/// [`predict`] compiled for AVX2: the 136 columns of each row in 8-lane steps, the same
/// additions in the same order (no fused multiply-add), so the result is the same.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn predict_avx2(stage: &Stage, phi: &[f32], delta: &mut [f32; 2 * N_POINTS]) {
    predict_with(stage, phi, delta)
}

#[inline(always)]
fn predict_with(stage: &Stage, phi: &[f32], delta: &mut [f32; 2 * N_POINTS]) {
    let mut acc = [0.0f32; 2 * N_POINTS];
    for (r, &x) in phi[..DESCRIPTOR_ROWS].iter().enumerate() {
        if x == 0.0 {
            continue;
        }
        let row = &stage.weights[r * 2 * N_POINTS..(r + 1) * 2 * N_POINTS];
        for (a, &w) in acc.iter_mut().zip(row) {
            *a += x * w as f32;
        }
    }
    let constant = phi[DESCRIPTOR_ROWS];
    for c in 0..2 * N_POINTS {
        delta[c] = acc[c] * stage.scales[c] + constant * stage.bias[c];
    }
}

/// Moves `shape` (image pixels) by a frame-coordinate update.
pub fn apply(shape: &mut Shape, to_frame: &Similarity, delta: &[f32; 2 * N_POINTS]) {
    let inv = to_frame.inverse();
    for i in 0..N_POINTS {
        let d = Vec2::new(delta[2 * i], delta[2 * i + 1]);
        shape[i] += inv.a.rotate(d);
    }
}

impl Cascade {
    /// Runs every stage from `init`; returns the refined shape in image pixels.
    pub fn run(&self, img: &GrayImage, init: &Shape) -> Shape {
        self.run_with(&Pyramid::new(img), init, &mut |_, _, _| {})
    }

    /// [`Cascade::run`] on a prepared pyramid, calling `on_stage(stage, before, after)` after
    /// each stage.
    pub fn run_with(
        &self,
        pyr: &Pyramid,
        init: &Shape,
        on_stage: &mut dyn FnMut(usize, &Shape, &Shape),
    ) -> Shape {
        let mut shape = *init;
        let mut phi = vec![0.0f32; FEATURES];
        let mut delta = [0.0f32; 2 * N_POINTS];
        for (k, stage) in self.stages.iter().enumerate() {
            let before = shape;
            let to_frame = frame_of(&shape, &self.reference);
            features(pyr, &shape, &to_frame, stage.spacing, &mut phi);
            predict(stage, &phi, &mut delta);
            apply(&mut shape, &to_frame, &delta);
            on_stage(k, &before, &shape);
        }
        shape
    }
}

/// One training example: an image, the true shape and the current estimate.
pub struct Sample<'a> {
    pub pyramid: &'a Pyramid<'a>,
    pub truth: Shape,
    pub current: Shape,
}

/// Learns the cascade stage by stage by ridge regression, updating every sample's estimate
/// with each learned stage before the next (supervised descent). `ridge` scales the penalty
/// relative to the mean feature energy. Returns the cascade and the mean error (frame pixels)
/// before and after each stage.
pub fn train(
    reference: Shape,
    samples: &mut [Sample],
    spacings: &[f32],
    ridge: f32,
    progress: &mut dyn FnMut(usize, usize),
) -> (Cascade, Vec<f32>) {
    let n = samples.len();
    let mut stages = Vec::new();
    let mut errors = Vec::new();
    let mut x = nalgebra::DMatrix::<f32>::zeros(n, FEATURES);
    let mut y = nalgebra::DMatrix::<f32>::zeros(n, 2 * N_POINTS);
    let mut phi = vec![0.0f32; FEATURES];
    for (si, &spacing) in spacings.iter().enumerate() {
        let mut err = 0.0;
        for (r, s) in samples.iter().enumerate() {
            let to_frame = frame_of(&s.current, &reference);
            features(s.pyramid, &s.current, &to_frame, spacing, &mut phi);
            for (c, &v) in phi.iter().enumerate() {
                x[(r, c)] = v;
            }
            let cur = to_frame.apply_shape(&s.current);
            let tru = to_frame.apply_shape(&s.truth);
            for i in 0..N_POINTS {
                let d = tru[i] - cur[i];
                y[(r, 2 * i)] = d.x;
                y[(r, 2 * i + 1)] = d.y;
                err += d.length();
            }
        }
        errors.push(err / (n * N_POINTS) as f32);
        // An explicit transpose so the products go through the blocked matrix multiply
        // (`tr_mul` takes one dot product per entry: 10x slower here).
        let xt = x.transpose();
        let mut gram: nalgebra::DMatrix<f64> = (&xt * &x).cast();
        let rhs: nalgebra::DMatrix<f64> = (&xt * &y).cast();
        let penalty = ridge as f64 * gram.trace() / FEATURES as f64;
        for d in 0..FEATURES - 1 {
            gram[(d, d)] += penalty;
        }
        gram[(FEATURES - 1, FEATURES - 1)] += 1e-6 * penalty;
        let weights = match gram.cholesky() {
            Some(ch) => ch.solve(&rhs),
            None => nalgebra::DMatrix::zeros(FEATURES, 2 * N_POINTS),
        };
        // Row-major FEATURES x 136.
        let mut w = vec![0.0f32; FEATURES * 2 * N_POINTS];
        for r in 0..FEATURES {
            for c in 0..2 * N_POINTS {
                w[r * 2 * N_POINTS + c] = weights[(r, c)] as f32;
            }
        }
        let stage = Stage::from_f32(spacing, &w);
        let mut delta = [0.0f32; 2 * N_POINTS];
        for (r, s) in samples.iter_mut().enumerate() {
            let to_frame = frame_of(&s.current, &reference);
            for (c, v) in phi.iter_mut().enumerate() {
                *v = x[(r, c)];
            }
            predict(&stage, &phi, &mut delta);
            apply(&mut s.current, &to_frame, &delta);
        }
        stages.push(stage);
        progress(si + 1, spacings.len());
    }
    errors.push(mean_error(samples, &reference));
    (Cascade { reference, stages }, errors)
}

/// The mean landmark error of the samples' estimates, in frame pixels.
pub fn mean_error(samples: &[Sample], reference: &Shape) -> f32 {
    let mut err = 0.0;
    for s in samples {
        let to_frame = frame_of(&s.current, reference);
        err += to_frame
            .apply_shape(&s.current)
            .mean_distance(&to_frame.apply_shape(&s.truth));
    }
    err / samples.len().max(1) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_descriptors_are_the_same_on_every_cpu() {
        // A textured image, and a face whose windows lie inside it, across its edge and outside.
        let mut img = GrayImage::new(160, 120);
        for (k, v) in img.data.iter_mut().enumerate() {
            *v = ((k * 7919) % 251) as f32 + (k % 160) as f32 * 0.37;
        }
        let pyr = Pyramid::new(&img);
        let mut reference = Shape::default();
        for i in 0..N_POINTS {
            let a = i as f32 * 0.61;
            reference[i] = Vec2::new(a.cos(), a.sin()) * (10.0 + i as f32 * 0.6);
        }
        for (shift, scale) in [(Vec2::new(80.0, 60.0), 1.0), (Vec2::new(5.0, 60.0), 2.3)] {
            let mut shape = reference;
            for p in shape.0.iter_mut() {
                *p = *p * scale + shift;
            }
            let to_frame = frame_of(&shape, &reference);
            for spacing in [1.5, 4.0, 8.0] {
                let (mut fast, mut plain) = (vec![0.0; FEATURES], vec![0.0; FEATURES]);
                features(&pyr, &shape, &to_frame, spacing, &mut fast);
                features_with(
                    &pyr,
                    &shape,
                    &to_frame,
                    spacing,
                    &mut plain,
                    |i, s, d, c| sample_row_inside(i, s, d, 0, c),
                );
                assert_eq!(fast, plain, "spacing {spacing}, scale {scale}");
                let stage = Stage {
                    spacing,
                    weights: (0..DESCRIPTOR_ROWS * 2 * N_POINTS)
                        .map(|k| (k % 255) as i8)
                        .collect(),
                    scales: vec![1e-3; 2 * N_POINTS],
                    bias: vec![0.5; 2 * N_POINTS],
                };
                let (mut a, mut b) = ([0.0; 2 * N_POINTS], [0.0; 2 * N_POINTS]);
                predict(&stage, &fast, &mut a);
                predict_with(&stage, &fast, &mut b);
                assert_eq!(a, b);
            }
        }
    }

    #[test]
    fn fast_atan2_matches_atan2() {
        for k in 0..720 {
            let a = (k as f32 * 0.5).to_radians();
            let (y, x) = (a.sin() * 3.0, a.cos() * 3.0);
            let d = fast_atan2(y, x) - y.atan2(x);
            let d =
                (d + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU) - std::f32::consts::PI;
            assert!(d.abs() < 0.006, "{a}: {d}");
        }
    }
}
