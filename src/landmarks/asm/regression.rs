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

/// One stage: `Δshape (frame coords, interleaved) = φᵀ R`, `R` of FEATURES x 136.
#[cfg(test)]
mod tests {
    #[test]
    fn fast_atan2_matches_atan2() {
        for k in 0..720 {
            let a = (k as f32 * 0.5).to_radians();
            let (y, x) = (a.sin() * 3.0, a.cos() * 3.0);
            let d = super::fast_atan2(y, x) - y.atan2(x);
            let d =
                (d + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU) - std::f32::consts::PI;
            assert!(d.abs() < 0.006, "{a}: {d}");
        }
    }
}

/// Descriptor rows of a stage's regression matrix (all but the bias row).
pub const DESCRIPTOR_ROWS: usize = FEATURES - 1;

/// One stage: `Δshape = Σ_r φ_r W_r + bias`. W is stored as 8-bit integers with one scale per
/// output column: a quarter of the f32 size, so the four stages (1.2 MB) stay in cache between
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
pub struct Pyramid {
    levels: Vec<GrayImage>,
}

impl Pyramid {
    pub fn new(img: &GrayImage) -> Pyramid {
        let mut levels = vec![img.clone()];
        while levels.len() < 4 {
            let last = levels.last().expect("non-empty");
            if last.width < 32 || last.height < 32 {
                break;
            }
            let next = last.half();
            levels.push(next);
        }
        Pyramid { levels }
    }

    /// The level whose pixels are closest to (not larger than) `px_per_sample` source pixels,
    /// and its downscaling factor.
    pub fn level_for(&self, px_per_sample: f32) -> (&GrayImage, f32) {
        let mut level = 0;
        while level + 1 < self.levels.len() && (1u32 << (level + 1)) as f32 <= px_per_sample {
            level += 1;
        }
        (&self.levels[level], (1u32 << level) as f32)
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
                for (u, g) in cells.iter_mut().enumerate() {
                    *g = img.sample_inside(row + ax * u as f32);
                }
            } else {
                for (u, g) in cells.iter_mut().enumerate() {
                    *g = img.sample(row + ax * u as f32);
                }
            }
        }
        let d = &mut out[i * DESC..(i + 1) * DESC];
        d.fill(0.0);
        for v in 0..GRID {
            for u in 0..GRID {
                let gx = grid[(v + 1) * n + u + 2] - grid[(v + 1) * n + u];
                let gy = grid[(v + 2) * n + u + 1] - grid[v * n + u + 1];
                let mag = (gx * gx + gy * gy).sqrt();
                if mag < 1e-6 {
                    continue;
                }
                // Signed orientation in bins, split linearly between the two nearest.
                let mut pos = fast_atan2(gy, gx) * (BINS as f32 / std::f32::consts::TAU);
                if pos < 0.0 {
                    pos += BINS as f32;
                }
                let b0 = (pos as usize).min(BINS - 1);
                let b1 = (b0 + 1) % BINS;
                let w1 = pos - b0 as f32;
                let cell = (v / (GRID / 2)) * 2 + u / (GRID / 2);
                d[cell * BINS + b0] += mag * (1.0 - w1);
                d[cell * BINS + b1] += mag * w1;
            }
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
    pub pyramid: &'a Pyramid,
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
