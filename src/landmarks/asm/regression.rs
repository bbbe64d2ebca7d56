//! A learned refinement of the ASM fit, beyond the paper: a cascade of linear regressors from
//! local gradient-orientation descriptors to shape updates (supervised descent, Xiong & De la
//! Torre 2013). Each stage looks at the image around the current landmarks in a frame normalised
//! for the current similarity, and predicts the step toward the true shape.

use super::local::{self, LocalOptions, LocalStage};
use super::shape_model::{align, Similarity};
use crate::gray::GrayImage;
use crate::shape::{Shape, N_POINTS};
use glam::Vec2;

/// Orientation bins of the gradient histogram (signed, over 360°).
const BINS: usize = 8;
/// Samples per side of the largest descriptor window ([`Descriptor::grid`]).
const MAX_GRID: usize = 9;
/// Descriptor rows of the largest layout (4 x 4 cells).
const MAX_ROWS: usize = N_POINTS * Descriptor::CELLS.end().pow(2) * BINS;
/// RMS radius of the shape in the normalised frame, pixels.
pub const FRAME_RADIUS: f32 = 50.0;

/// How a landmark's descriptor is laid out: a window of about 8 x 8 samples cut into
/// `cells` x `cells` cells, each a histogram of BINS gradient orientations.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Descriptor {
    pub cells: usize,
}

impl Descriptor {
    /// 2 x 2 cells: the cascade's first descriptor (models of format version 3).
    pub const QUARTERS: Descriptor = Descriptor { cells: 2 };
    /// 3 x 3 cells of 3 x 3 samples: more of the window's layout kept, the default since issue
    /// 18's step to it (with the regressions reduced to rank 40, HELEN 3.93 → 3.78 %, franck's
    /// agreement with dlib and the demo's pose better; the search 0.46 → 0.62 ms).
    pub const NINTHS: Descriptor = Descriptor { cells: 3 };
    /// The cell counts a model may have.
    pub const CELLS: std::ops::RangeInclusive<usize> = 2..=4;

    /// Samples per side of the window: a whole number per cell, at least 8 in all.
    fn grid(self) -> usize {
        self.cells * 8usize.div_ceil(self.cells)
    }

    /// Values per landmark.
    pub fn per_landmark(self) -> usize {
        self.cells * self.cells * BINS
    }

    /// Feature length: every landmark's descriptor plus a constant for the bias.
    pub fn features(self) -> usize {
        N_POINTS * self.per_landmark() + 1
    }

    /// Descriptor rows of a stage's regression matrix (all but the bias row).
    pub fn rows(self) -> usize {
        N_POINTS * self.per_landmark()
    }
}

/// One stage: `Δshape = (Σ_r φ_r W_r) B + bias`. W is stored as 8-bit integers with one scale
/// per column: a quarter of the f32 size, so the stages stay in cache between searches; the
/// rounding moves the result by far less than a pixel. B, where there is one, maps W's `rank`
/// columns to the 136 coordinates: the regression reduced to the directions its updates take
/// (without it, W has the 136 columns itself).
#[derive(Clone, Debug, PartialEq)]
pub struct Stage {
    /// Distance between descriptor samples, in frame pixels.
    pub spacing: f32,
    /// W by columns, each column's descriptor rows padded with zeros to whole blocks of
    /// [`ROW_BLOCK`] (the product reads a column at a time); weight = q · scales[column].
    columns: Vec<i8>,
    /// Descriptor rows of W.
    rows: usize,
    /// One per column of W (its rank).
    pub scales: Vec<f32>,
    /// Row-major rank x 136, orthonormal rows; None: W's columns are the coordinates.
    pub basis: Option<Vec<f32>>,
    /// The constant row (136).
    pub bias: Vec<f32>,
}

/// The product reads descriptor rows in blocks of this many.
const ROW_BLOCK: usize = 32;
/// A descriptor value `v` (0 to 0.25, [`features`]) enters the product as the integer
/// `round(v · PHI_STEPS)`, 0 to 127, so that two products of it and a weight sum within 16
/// bits (127 · 127 · 2 < 2¹⁵). On HELEN's test faces the shipped model's NME moves by under
/// 0.001 points.
const PHI_STEPS: f32 = 127.0 / 0.25;

/// `rows` rounded up to whole blocks of [`ROW_BLOCK`]: the length of a stored column.
fn padded(rows: usize) -> usize {
    rows.div_ceil(ROW_BLOCK) * ROW_BLOCK
}

impl Stage {
    /// A stage from its weights W as 8-bit integers, row-major (descriptor rows) x rank, the
    /// rank being the number of scales.
    pub fn new(
        spacing: f32,
        weights: &[i8],
        scales: Vec<f32>,
        basis: Option<Vec<f32>>,
        bias: Vec<f32>,
    ) -> Stage {
        let cols = scales.len();
        let rows = weights.len() / cols.max(1);
        let stride = padded(rows);
        let mut columns = vec![0i8; cols * stride];
        for (r, row) in weights.chunks_exact(cols.max(1)).enumerate() {
            for (c, &w) in row.iter().enumerate() {
                columns[c * stride + r] = w;
            }
        }
        Stage {
            spacing,
            columns,
            rows,
            scales,
            basis,
            bias,
        }
    }

    /// Quantises a row-major (descriptor rows) x rank f32 matrix, rank being 136 without a
    /// basis and the basis's rows with one.
    pub fn quantised(spacing: f32, w: &[f32], basis: Option<Vec<f32>>, bias: Vec<f32>) -> Stage {
        let cols = basis
            .as_ref()
            .map_or(2 * N_POINTS, |b| b.len() / (2 * N_POINTS));
        let rows = w.len() / cols;
        let mut scales = vec![0.0f32; cols];
        for r in 0..rows {
            for c in 0..cols {
                scales[c] = scales[c].max(w[r * cols + c].abs() / 127.0);
            }
        }
        let mut weights = vec![0i8; rows * cols];
        for r in 0..rows {
            for c in 0..cols {
                let s = scales[c];
                weights[r * cols + c] = if s > 0.0 {
                    (w[r * cols + c] / s).round().clamp(-127.0, 127.0) as i8
                } else {
                    0
                };
            }
        }
        Stage::new(spacing, &weights, scales, basis, bias)
    }

    /// Columns of W.
    pub fn rank(&self) -> usize {
        self.scales.len()
    }

    /// W row-major, as [`Stage::new`] takes it (and the model file keeps it).
    pub fn weights(&self) -> Vec<i8> {
        let (cols, stride) = (self.rank(), self.stride());
        let mut w = vec![0i8; self.rows * cols];
        for (r, row) in w.chunks_exact_mut(cols.max(1)).enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = self.columns[c * stride + r];
            }
        }
        w
    }

    /// Length of a stored column.
    fn stride(&self) -> usize {
        padded(self.rows)
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Cascade {
    /// The frame's reference: the shape model's mean scaled to RMS radius FRAME_RADIUS.
    pub reference: Shape,
    pub descriptor: Descriptor,
    pub stages: Vec<Stage>,
    /// The last step, landmark by landmark (absent in models before it).
    pub local: Option<LocalStage>,
}

/// The image and its 2x pyramid, so descriptors sample at about one source pixel per sample.
pub struct Pyramid<'a> {
    /// The image itself: borrowed for a search, owned by a training set.
    image: std::borrow::Cow<'a, GrayImage>,
    /// Half, quarter and eighth size (while at least 32 px).
    halves: Vec<GrayImage>,
    /// The level `image` is (0: the source image itself; see [`Pyramid::mirrored_level`]).
    first: usize,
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
        Pyramid {
            image,
            halves,
            first: 0,
        }
    }

    /// The level whose pixels are closest to (not larger than) `px_per_sample` source pixels
    /// (of those this pyramid holds), and its downscaling factor.
    pub fn level_for(&self, px_per_sample: f32) -> (&GrayImage, f32) {
        let mut level = 0;
        while level < self.halves.len()
            && (1u32 << (self.first + level + 1)) as f32 <= px_per_sample
        {
            level += 1;
        }
        let img = match level {
            0 => &*self.image,
            k => &self.halves[k - 1],
        };
        (img, (1u32 << (self.first + level)) as f32)
    }

    /// The mirror image of the level [`Pyramid::level_for`] picks for `px_per_sample`, as a
    /// pyramid of that level alone, and the axis (source pixels) it mirrors the source about:
    /// descriptors at that spacing, read from it, are those of the mirrored source at its
    /// level, without mirroring the whole source. The level's width in source pixels is a
    /// whole number of its pixels, which can fall short of the source's by under one of them,
    /// hence the axis.
    pub fn mirrored_level(&self, px_per_sample: f32) -> (Pyramid<'static>, f32) {
        let (img, f) = self.level_for(px_per_sample);
        let level = f.log2().round() as usize;
        let axis = 0.5 * (img.width as f32 * f - 1.0);
        let mirrored = Pyramid {
            image: std::borrow::Cow::Owned(img.mirrored()),
            halves: Vec::new(),
            first: level,
        };
        (mirrored, axis)
    }
}

/// The similarity from image pixels to the normalised frame of `shape`.
pub fn frame_of(shape: &Shape, reference: &Shape) -> Similarity {
    align(shape, reference, None)
}

/// Writes the descriptors of every landmark of `shape` into `out` (length
/// [`Descriptor::features`]).
pub fn features(
    pyr: &Pyramid,
    shape: &Shape,
    to_frame: &Similarity,
    spacing: f32,
    desc: Descriptor,
    out: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        return unsafe { features_avx2(pyr, shape, to_frame, spacing, desc, out) };
    }
    features_with(pyr, shape, to_frame, spacing, desc, out, window_inside)
}

/// [`features`] compiled for AVX2, reading the window eight samples at once
/// ([`window_inside_avx2`]); the same arithmetic, so the same descriptors.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn features_avx2(
    pyr: &Pyramid,
    shape: &Shape,
    to_frame: &Similarity,
    spacing: f32,
    desc: Descriptor,
    out: &mut [f32],
) {
    features_with(
        pyr,
        shape,
        to_frame,
        spacing,
        desc,
        out,
        |img, grid, window| {
            // The gathers index with 32-bit offsets.
            if img.data.len() > i32::MAX as usize {
                return window_inside(img, grid, window);
            }
            // SAFETY: AVX2 is enabled here, the caller's window lies inside the image, and every
            // offset into it fits in 32 bits.
            unsafe { window_inside_avx2(img, grid, window) }
        },
    )
}

/// Samples per side of the largest window: the descriptor's grid and a sample around it for
/// the gradients.
const MAX_SIDE: usize = MAX_GRID + 2;
/// A window's samples, laid out row by row, rounded up to whole blocks of eight.
const WINDOW: usize = (MAX_SIDE * MAX_SIDE).div_ceil(8) * 8;

/// Where a landmark's window samples lie: sample `(u, v)` of an `n` x `n` window at
/// `(start + ay·v) + ax·u` (level pixels), kept at index `v·n + u` of the window.
struct WindowGrid {
    start: Vec2,
    ax: Vec2,
    ay: Vec2,
    /// Per index, u and v (0 for the indices past the window's `n²`, which read its start).
    u: [f32; WINDOW],
    v: [f32; WINDOW],
}

impl WindowGrid {
    fn point(&self, j: usize) -> Vec2 {
        self.start + self.ay * self.v[j] + self.ax * self.u[j]
    }
}

/// Bilinear samples of the whole window, every one inside the image (where
/// [`GrayImage::sample_inside`] is valid).
fn window_inside(img: &GrayImage, grid: &WindowGrid, window: &mut [f32; WINDOW]) {
    for (j, w) in window.iter_mut().enumerate() {
        *w = img.sample_inside(grid.point(j));
    }
}

/// [`window_inside`] eight samples at a time by AVX2 gathers. The same operations in the same
/// order (no fused multiply-add), so the same values.
///
/// # Safety
/// The CPU must have AVX2, every point of the grid must lie in `[0, width−1) x [0, height−1)`,
/// and the image must hold at most `i32::MAX` pixels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn window_inside_avx2(img: &GrayImage, grid: &WindowGrid, window: &mut [f32; WINDOW]) {
    use std::arch::x86_64::*;
    let w = img.width;
    let p = img.data.as_ptr();
    let (sx, sy) = (_mm256_set1_ps(grid.start.x), _mm256_set1_ps(grid.start.y));
    let (ax, ay) = (grid.ax, grid.ay);
    for j in (0..WINDOW).step_by(8) {
        // SAFETY: j + 8 <= WINDOW, the length of the tables and of the window.
        unsafe {
            let u = _mm256_loadu_ps(grid.u.as_ptr().add(j));
            let v = _mm256_loadu_ps(grid.v.as_ptr().add(j));
            let row_x = _mm256_add_ps(sx, _mm256_mul_ps(_mm256_set1_ps(ay.x), v));
            let row_y = _mm256_add_ps(sy, _mm256_mul_ps(_mm256_set1_ps(ay.y), v));
            let x = _mm256_add_ps(row_x, _mm256_mul_ps(_mm256_set1_ps(ax.x), u));
            let y = _mm256_add_ps(row_y, _mm256_mul_ps(_mm256_set1_ps(ax.y), u));
            // Truncation is the floor: the points are at non-negative coordinates.
            let (x0, y0) = (_mm256_cvttps_epi32(x), _mm256_cvttps_epi32(y));
            let fx = _mm256_sub_ps(x, _mm256_cvtepi32_ps(x0));
            let fy = _mm256_sub_ps(y, _mm256_cvtepi32_ps(y0));
            let i = _mm256_add_epi32(_mm256_mullo_epi32(y0, _mm256_set1_epi32(w as i32)), x0);
            // Each point's 2x2 neighbourhood lies inside the image (the caller's promise), so
            // every index gathered from p, p + 1, p + w and p + w + 1 is within the data.
            let (a, b) = gather_pairs(p, i);
            let (c, d) = gather_pairs(p.add(w), i);
            let top = _mm256_add_ps(a, _mm256_mul_ps(_mm256_sub_ps(b, a), fx));
            let bottom = _mm256_add_ps(c, _mm256_mul_ps(_mm256_sub_ps(d, c), fx));
            let s = _mm256_add_ps(top, _mm256_mul_ps(_mm256_sub_ps(bottom, top), fy));
            _mm256_storeu_ps(window.as_mut_ptr().add(j), s);
        }
    }
}

/// `(p[i], p[i + 1])` for eight indices: each pair by one 64-bit gather (half the gathered
/// elements of two 32-bit gathers), then the pairs split into two vectors in index order.
///
/// # Safety
/// The CPU must have AVX2, and every `p + i` and `p + i + 1` must be readable.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn gather_pairs(
    p: *const f32,
    i: std::arch::x86_64::__m256i,
) -> (std::arch::x86_64::__m256, std::arch::x86_64::__m256) {
    use std::arch::x86_64::*;
    // SAFETY: the caller's promise.
    let (low, high) = unsafe {
        (
            _mm256_i32gather_pd::<4>(p.cast(), _mm256_castsi256_si128(i)),
            _mm256_i32gather_pd::<4>(p.cast(), _mm256_extracti128_si256::<1>(i)),
        )
    };
    let (low, high) = (_mm256_castpd_ps(low), _mm256_castpd_ps(high));
    // Within each 128-bit lane: firsts 0 1 4 5 | 2 3 6 7, seconds likewise; then the 64-bit
    // quarters reordered to 0 1 2 3 | 4 5 6 7.
    let order =
        |v: __m256| _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(v)));
    (
        order(_mm256_shuffle_ps::<0b10_00_10_00>(low, high)),
        order(_mm256_shuffle_ps::<0b11_01_11_01>(low, high)),
    )
}

#[inline(always)]
fn features_with(
    pyr: &Pyramid,
    shape: &Shape,
    to_frame: &Similarity,
    spacing: f32,
    desc: Descriptor,
    out: &mut [f32],
    window_inside: impl Fn(&GrayImage, &WindowGrid, &mut [f32; WINDOW]),
) {
    debug_assert_eq!(out.len(), desc.features());
    let (cells, len) = (desc.cells, desc.per_landmark());
    let per_cell = desc.grid() / cells;
    let to_image = to_frame.inverse();
    let (img, f) = pyr.level_for(spacing / to_frame.scale());
    let offset = Vec2::splat(0.5 * (f - 1.0));
    // Frame axes in level pixels: one grid step along frame x and frame y.
    let ax = to_image.a.rotate(Vec2::X) * spacing / f;
    let ay = to_image.a.rotate(Vec2::Y) * spacing / f;
    let n = desc.grid() + 2;
    let mut grid = WindowGrid {
        start: Vec2::ZERO,
        ax,
        ay,
        u: [0.0; WINDOW],
        v: [0.0; WINDOW],
    };
    for j in 0..n * n {
        (grid.u[j], grid.v[j]) = ((j % n) as f32, (j / n) as f32);
    }
    // The gradients are taken at every sample of the window's inner rows, n·(n − 2) of them
    // from index n on, in whole blocks of eight (the few past the last row's end, and the
    // columns at the window's sides, are worked out and never read).
    let gradients = (n * (n - 2)).div_ceil(8) * 8;
    debug_assert!(2 * n + gradients <= WINDOW);
    let span = (n - 1) as f32;
    let mut window = [0.0f32; WINDOW];
    let mut mags = [0.0f32; WINDOW];
    let mut bins = [0.0f32; WINDOW];
    for i in 0..N_POINTS {
        let centre = (shape[i] - offset) / f;
        grid.start = centre - ax * (0.5 * span) - ay * (0.5 * span);
        if img.contains_parallelogram(grid.start, ax * span, ay * span) {
            window_inside(img, &grid, &mut window);
        } else {
            for (j, w) in window.iter_mut().enumerate() {
                *w = img.sample(grid.point(j));
            }
        }
        // Each gradient's magnitude and signed orientation in bins, eight at a time
        // (straight-line arithmetic over whole blocks, so it runs in vector lanes), then the
        // votes.
        for b in (n..n + gradients).step_by(8) {
            let (mag, pos) = (&mut mags[b..b + 8], &mut bins[b..b + 8]);
            let (left, right) = (&window[b - 1..b + 7], &window[b + 1..b + 9]);
            let (up, down) = (&window[b - n..b - n + 8], &window[b + n..b + n + 8]);
            for u in 0..8 {
                let (gx, gy) = (right[u] - left[u], down[u] - up[u]);
                let m = (gx * gx + gy * gy).sqrt();
                mag[u] = if m < 1e-6 { 0.0 } else { m };
                let p = fast_atan2(gy, gx) * (BINS as f32 / std::f32::consts::TAU);
                pos[u] = if p < 0.0 { p + BINS as f32 } else { p };
            }
        }
        let d = &mut out[i * len..(i + 1) * len];
        for (c, hist) in d.chunks_exact_mut(BINS).enumerate() {
            let (rows, cols) = (c / cells * per_cell, c % cells * per_cell);
            // Each sample votes into the two bins nearest its orientation, split linearly: as
            // one 8-lane step over all the bins (weight 1 − circular distance, floored at 0)
            // rather than two scattered additions, which waited on each other in memory.
            let mut h = [0.0f32; BINS];
            for v in rows + 1..rows + 1 + per_cell {
                for k in v * n + cols + 1..v * n + cols + 1 + per_cell {
                    let (mag, pos) = (mags[k], bins[k]);
                    for (b, hb) in h.iter_mut().enumerate() {
                        let dist = (pos - b as f32).abs();
                        *hb += mag * (1.0 - dist.min(BINS as f32 - dist)).max(0.0);
                    }
                }
            }
            hist.copy_from_slice(&h);
        }
        // Normalise, clip and renormalise (as in SIFT) so lighting and contrast matter little.
        for _ in 0..2 {
            let norm = sum_of_squares(d).sqrt() + 1e-3;
            for v in d.iter_mut() {
                *v = (*v / norm).min(0.25);
            }
        }
    }
    out[len * N_POINTS] = 1.0;
}

/// Σ v² in eight running sums (one vector lane each) instead of one long chain of additions;
/// `values` is whole histograms, so a multiple of eight long.
#[inline(always)]
fn sum_of_squares(values: &[f32]) -> f32 {
    debug_assert_eq!(values.len() % BINS, 0);
    let mut lanes = [0.0f32; BINS];
    for chunk in values.chunks_exact(BINS) {
        for (l, &v) in lanes.iter_mut().zip(chunk) {
            *l += v * v;
        }
    }
    lanes.iter().sum()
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
    predict_with(stage, phi, delta, steps, column_dots)
}

/// [`predict`] compiled for AVX2, the descriptor's steps by [`steps_avx2`] and the columns'
/// products by [`column_dots_avx2`]: the same integers, so the same result.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn predict_avx2(stage: &Stage, phi: &[f32], delta: &mut [f32; 2 * N_POINTS]) {
    predict_with(
        stage,
        phi,
        delta,
        // SAFETY (both): AVX2 is enabled here.
        |phi, q| unsafe { steps_avx2(phi, q) },
        |q, w, sums| unsafe { column_dots_avx2(q, w, sums) },
    )
}

#[inline(always)]
fn predict_with(
    stage: &Stage,
    phi: &[f32],
    delta: &mut [f32; 2 * N_POINTS],
    steps: impl Fn(&[f32], &mut [u8]),
    dots: impl Fn(&[u8], &[i8], &mut [i32]),
) {
    let rows = phi.len() - 1;
    assert_eq!(rows, stage.rows, "descriptor and stage differ in length");
    debug_assert!(rows <= MAX_ROWS);
    // The descriptor as 7-bit integers, its padding zero.
    let mut q = [0u8; MAX_ROWS];
    let q = &mut q[..stage.stride()];
    steps(&phi[..rows], &mut q[..rows]);
    let mut sums = [0i32; 2 * N_POINTS];
    dots(q, &stage.columns, &mut sums[..stage.rank()]);
    let mut acc = [0.0f32; 2 * N_POINTS];
    let acc = &mut acc[..stage.rank()];
    for ((a, &sum), s) in acc.iter_mut().zip(&sums).zip(&stage.scales) {
        *a = sum as f32 * (s / PHI_STEPS);
    }
    let constant = phi[rows];
    for (d, b) in delta.iter_mut().zip(&stage.bias) {
        *d = constant * b;
    }
    match &stage.basis {
        None => {
            for (d, a) in delta.iter_mut().zip(acc.iter()) {
                *d += a;
            }
        }
        Some(basis) => {
            for (&a, b) in acc.iter().zip(basis.chunks_exact(2 * N_POINTS)) {
                for (d, &v) in delta.iter_mut().zip(b) {
                    *d += a * v;
                }
            }
        }
    }
}

/// `q[r] = round(phi[r] · PHI_STEPS)`, `phi[r]` clamped to the descriptor's range first.
fn steps(phi: &[f32], q: &mut [u8]) {
    for (q, &v) in q.iter_mut().zip(phi) {
        *q = (v.clamp(0.0, 0.25) * PHI_STEPS + 0.5) as u8;
    }
}

/// [`steps`] 32 values at a time: the same arithmetic, so the same integers.
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn steps_avx2(phi: &[f32], q: &mut [u8]) {
    use std::arch::x86_64::*;
    assert_eq!(phi.len(), q.len());
    let blocks = phi.len() / ROW_BLOCK;
    let (low, high, scale, half) = (
        _mm256_setzero_ps(),
        _mm256_set1_ps(0.25),
        _mm256_set1_ps(PHI_STEPS),
        _mm256_set1_ps(0.5),
    );
    // packs and packus interleave their inputs' 128-bit lanes: put the 4-byte groups back.
    let order = _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7);
    for k in 0..blocks {
        // SAFETY: 32 values from 32·k lie in both (k < blocks).
        unsafe {
            let p = phi.as_ptr().add(ROW_BLOCK * k);
            // Clamped as f32::clamp does (and a NaN to 0, as `as u8` makes it), then
            // truncated: the values are not negative.
            let step = |i: usize| {
                let v = _mm256_min_ps(_mm256_max_ps(_mm256_loadu_ps(p.add(i)), low), high);
                _mm256_cvttps_epi32(_mm256_add_ps(_mm256_mul_ps(v, scale), half))
            };
            let words = (
                _mm256_packs_epi32(step(0), step(8)),
                _mm256_packs_epi32(step(16), step(24)),
            );
            let bytes = _mm256_packus_epi16(words.0, words.1);
            _mm256_storeu_si256(
                q.as_mut_ptr().add(ROW_BLOCK * k).cast(),
                _mm256_permutevar8x32_epi32(bytes, order),
            );
        }
    }
    let done = ROW_BLOCK * blocks;
    steps(&phi[done..], &mut q[done..]);
}

/// `sums[c] = Σ_r q[r] · columns[c · q.len() + r]`.
fn column_dots(q: &[u8], columns: &[i8], sums: &mut [i32]) {
    for (sum, w) in sums.iter_mut().zip(columns.chunks_exact(q.len())) {
        *sum = q.iter().zip(w).map(|(&q, &w)| q as i32 * w as i32).sum();
    }
}

/// [`column_dots`] four columns and 32 rows at a time (`q` a whole number of [`ROW_BLOCK`]s
/// long): the products summed in pairs to 16 bits (`q` under 128, so no pair saturates), then
/// in fours to 32 bits.
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn column_dots_avx2(q: &[u8], columns: &[i8], sums: &mut [i32]) {
    use std::arch::x86_64::*;
    let n = q.len();
    assert!(n.is_multiple_of(ROW_BLOCK) && columns.len() >= sums.len() * n);
    let ones = _mm256_set1_epi16(1);
    let total = |v: __m256i| {
        let half = _mm_add_epi32(_mm256_castsi256_si128(v), _mm256_extracti128_si256::<1>(v));
        let half = _mm_add_epi32(half, _mm_shuffle_epi32::<0b01_00_11_10>(half));
        _mm_cvtsi128_si32(_mm_add_epi32(
            half,
            _mm_shuffle_epi32::<0b00_00_00_01>(half),
        ))
    };
    let dot = |acc: __m256i, a: __m256i, w: *const i8| {
        // SAFETY: the callers read 32 bytes that lie in a column.
        let w = unsafe { _mm256_loadu_si256(w.cast()) };
        _mm256_add_epi32(acc, _mm256_madd_epi16(_mm256_maddubs_epi16(a, w), ones))
    };
    let base = columns.as_ptr();
    let mut c = 0;
    while c < sums.len() {
        // Four columns at once where four are left (each row block of q read once for them).
        let width = if c + 4 <= sums.len() { 4 } else { 1 };
        let mut acc = [_mm256_setzero_si256(); 4];
        for k in (0..n).step_by(ROW_BLOCK) {
            // SAFETY: 32 bytes from k lie in q, and in each of the columns c .. c + width
            // (the assertion).
            unsafe {
                let a = _mm256_loadu_si256(q.as_ptr().add(k).cast());
                let w = base.add(c * n + k);
                acc[0] = dot(acc[0], a, w);
                if width == 4 {
                    acc[1] = dot(acc[1], a, w.add(n));
                    acc[2] = dot(acc[2], a, w.add(2 * n));
                    acc[3] = dot(acc[3], a, w.add(3 * n));
                }
            }
        }
        for (o, &acc) in sums[c..c + width].iter_mut().zip(&acc) {
            *o = total(acc);
        }
        c += width;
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
        self.run_stages(pyr, init, .., on_stage)
    }

    /// Its steps: the stages, then the local step where there is one (step `stages.len()`).
    pub fn steps(&self) -> usize {
        self.stages.len() + usize::from(self.local.is_some())
    }

    /// [`Cascade::run_with`] for the steps in `stages` alone ([`Cascade::steps`]).
    pub fn run_stages(
        &self,
        pyr: &Pyramid,
        init: &Shape,
        stages: impl std::ops::RangeBounds<usize>,
        on_stage: &mut dyn FnMut(usize, &Shape, &Shape),
    ) -> Shape {
        let mut shape = *init;
        let mut phi = vec![0.0f32; self.descriptor.features()];
        let mut delta = [0.0f32; 2 * N_POINTS];
        for (k, stage) in self.stages.iter().enumerate() {
            if !stages.contains(&k) {
                continue;
            }
            let before = shape;
            let to_frame = frame_of(&shape, &self.reference);
            features(
                pyr,
                &shape,
                &to_frame,
                stage.spacing,
                self.descriptor,
                &mut phi,
            );
            predict(stage, &phi, &mut delta);
            apply(&mut shape, &to_frame, &delta);
            on_stage(k, &before, &shape);
        }
        let last = self.stages.len();
        if let Some(local) = self.local.as_ref().filter(|_| stages.contains(&last)) {
            let before = shape;
            local.refine(pyr, &self.reference, self.descriptor, &mut shape);
            on_stage(last, &before, &shape);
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

/// How a cascade is learnt.
#[derive(Clone, Debug, PartialEq)]
pub struct CascadeOptions {
    /// Descriptor spacing of each stage (frame pixels).
    pub spacings: Vec<f32>,
    /// Ridge penalty relative to the mean feature energy.
    pub ridge: f32,
    pub descriptor: Descriptor,
    /// Directions each stage's regression is reduced to (136: none left out).
    pub rank: usize,
    /// The last step, landmark by landmark; None: none.
    pub local: Option<LocalOptions>,
}

/// Learns the cascade stage by stage by ridge regression, updating every sample's estimate
/// with each learned stage before the next (supervised descent); a rank under 136 reduces each
/// stage's regression to that many directions ([`reduced_rank`]); then the local step from the
/// stages' results (`normal` draws its random moves). Returns the cascade and the mean error
/// (frame pixels) before and after each step.
pub fn train(
    reference: Shape,
    opts: &CascadeOptions,
    samples: &mut [Sample],
    normal: &mut dyn FnMut() -> f32,
    progress: &mut dyn FnMut(usize, usize),
) -> (Cascade, Vec<f32>) {
    let (descriptor, rank, ridge) = (opts.descriptor, opts.rank, opts.ridge);
    let spacings = &opts.spacings;
    let n = samples.len();
    let features_len = descriptor.features();
    let mut stages = Vec::new();
    let mut errors = Vec::new();
    let mut x = nalgebra::DMatrix::<f32>::zeros(n, features_len);
    let mut y = nalgebra::DMatrix::<f32>::zeros(n, 2 * N_POINTS);
    let mut phi = vec![0.0f32; features_len];
    for (si, &spacing) in spacings.iter().enumerate() {
        let mut err = 0.0;
        for (r, s) in samples.iter().enumerate() {
            let to_frame = frame_of(&s.current, &reference);
            features(
                s.pyramid, &s.current, &to_frame, spacing, descriptor, &mut phi,
            );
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
        let mut gram = gram_matrix(&xt, &x);
        let rhs: nalgebra::DMatrix<f64> = (&xt * &y).cast();
        let penalty = ridge as f64 * gram.trace() / features_len as f64;
        for d in 0..features_len - 1 {
            gram[(d, d)] += penalty;
        }
        gram[(features_len - 1, features_len - 1)] += 1e-6 * penalty;
        let weights = solve_positive_definite(gram, rhs)
            .unwrap_or_else(|| nalgebra::DMatrix::zeros(features_len, 2 * N_POINTS));
        let stage = if rank < 2 * N_POINTS {
            reduced_rank(spacing, &x, &weights, rank)
        } else {
            let rows = weights.rows(0, features_len - 1);
            Stage::quantised(spacing, &row_major(&rows), None, bias_row(&weights))
        };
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
    let local = opts.local.as_ref().map(|lo| {
        errors.push(mean_error(samples, &reference));
        let stage = local::train(&reference, descriptor, samples, lo, normal);
        for s in samples.iter_mut() {
            stage.refine(s.pyramid, &reference, descriptor, &mut s.current);
        }
        stage
    });
    errors.push(mean_error(samples, &reference));
    (
        Cascade {
            reference,
            descriptor,
            stages,
            local,
        },
        errors,
    )
}

/// A row-major copy of `m` in f32.
fn row_major<S: nalgebra::storage::Storage<f64, nalgebra::Dyn, nalgebra::Dyn>>(
    m: &nalgebra::Matrix<f64, nalgebra::Dyn, nalgebra::Dyn, S>,
) -> Vec<f32> {
    let mut out = Vec::with_capacity(m.nrows() * m.ncols());
    for r in 0..m.nrows() {
        out.extend(m.row(r).iter().map(|&v| v as f32));
    }
    out
}

/// The regression's last (constant) row.
fn bias_row(weights: &nalgebra::DMatrix<f64>) -> Vec<f32> {
    weights
        .row(weights.nrows() - 1)
        .iter()
        .map(|&v| v as f32)
        .collect()
}

/// The stage `weights` (features x 136) reduced to the `rank` directions that carry most of
/// its updates on the training features `x` (reduced-rank regression: the leading
/// eigenvectors of the fitted updates' scatter). The shape's updates move it mostly in a few
/// ways (its pose and main modes), so a low rank loses little, and the search reads a matrix
/// that much narrower. The bias keeps all 136 coordinates.
fn reduced_rank(
    spacing: f32,
    x: &nalgebra::DMatrix<f32>,
    weights: &nalgebra::DMatrix<f64>,
    rank: usize,
) -> Stage {
    let fitted = x * weights.map(|v| v as f32);
    let scatter: nalgebra::DMatrix<f64> = (fitted.transpose() * &fitted).cast();
    let eig = nalgebra::SymmetricEigen::new(scatter);
    let mut order: Vec<usize> = (0..eig.eigenvalues.len()).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let directions =
        nalgebra::DMatrix::from_fn(2 * N_POINTS, rank, |r, c| eig.eigenvectors[(r, order[c])]);
    let reduced = weights.rows(0, weights.nrows() - 1) * &directions;
    let basis = row_major(&directions.transpose());
    Stage::quantised(
        spacing,
        &row_major(&reduced),
        Some(basis),
        bias_row(weights),
    )
}

/// `xt * x` in f64, its column blocks computed on every core: the product is nearly all of
/// the training's time (2 n F^2 operations a stage, 9 minutes on one core for the shipped model).
fn gram_matrix(xt: &nalgebra::DMatrix<f32>, x: &nalgebra::DMatrix<f32>) -> nalgebra::DMatrix<f64> {
    let cols = x.ncols();
    let threads = std::thread::available_parallelism().map_or(1, |t| t.get());
    let block = cols.div_ceil(threads.clamp(1, cols.max(1)));
    let parts: Vec<(usize, nalgebra::DMatrix<f32>)> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..cols)
            .step_by(block.max(1))
            .map(|start| {
                let width = block.min(cols - start);
                scope.spawn(move || (start, xt * x.columns(start, width)))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("a gram block's thread panicked"))
            .collect()
    });
    let mut gram = nalgebra::DMatrix::<f64>::zeros(xt.nrows(), cols);
    for (start, part) in parts {
        gram.columns_mut(start, part.ncols())
            .copy_from(&part.cast::<f64>());
    }
    gram
}

/// Solves `a x = b` for a symmetric positive definite `a` by a Cholesky factorisation done in
/// blocks, so that nearly all of its work is matrix products (nalgebra's own factorisation goes
/// an entry at a time: 21 s for the 4,897 features of 3 x 3 cells on this project's 2-core
/// machines, 1.6 s this way).
/// None if `a` is not positive definite. Reads only `a`'s lower triangle.
fn solve_positive_definite(
    mut a: nalgebra::DMatrix<f64>,
    mut b: nalgebra::DMatrix<f64>,
) -> Option<nalgebra::DMatrix<f64>> {
    const BLOCK: usize = 96;
    let n = a.nrows();
    let starts: Vec<usize> = (0..n).step_by(BLOCK).collect();
    let width = |k: usize| BLOCK.min(n - k);
    // Right-looking: factor a diagonal block, solve the panel below it, update the lower
    // triangle of what remains.
    let mut diagonal = Vec::with_capacity(starts.len());
    for &k in &starts {
        let kb = width(k);
        let l = a.view((k, k), (kb, kb)).into_owned().cholesky()?.unpack();
        let below = n - k - kb;
        if below > 0 {
            // The panel P becomes P L^-T: solve L X = P^T.
            let mut panel_t = a.view((k + kb, k), (below, kb)).transpose();
            if !l.solve_lower_triangular_mut(&mut panel_t) {
                return None;
            }
            let panel = panel_t.transpose();
            for j in (0..below).step_by(BLOCK) {
                let jb = BLOCK.min(below - j);
                let rows = below - j;
                a.view_mut((k + kb + j, k + kb + j), (rows, jb)).gemm(
                    -1.0,
                    &panel.rows(j, rows),
                    &panel_t.columns(j, jb),
                    1.0,
                );
            }
            a.view_mut((k + kb, k), (below, kb)).copy_from(&panel);
        }
        diagonal.push(l);
    }
    // L y = b, then L^T x = y, a block row at a time.
    for (&k, l) in starts.iter().zip(&diagonal) {
        let kb = width(k);
        if k > 0 {
            let done = b.rows(0, k).into_owned();
            b.rows_mut(k, kb)
                .gemm(-1.0, &a.view((k, 0), (kb, k)), &done, 1.0);
        }
        let mut part = b.rows(k, kb).into_owned();
        l.solve_lower_triangular_mut(&mut part);
        b.rows_mut(k, kb).copy_from(&part);
    }
    for (&k, l) in starts.iter().zip(&diagonal).rev() {
        let kb = width(k);
        let below = n - k - kb;
        if below > 0 {
            let done = b.rows(k + kb, below).into_owned();
            b.rows_mut(k, kb)
                .gemm_tr(-1.0, &a.view((k + kb, k), (below, kb)), &done, 1.0);
        }
        let mut part = b.rows(k, kb).into_owned();
        l.tr_solve_lower_triangular_mut(&mut part);
        b.rows_mut(k, kb).copy_from(&part);
    }
    Some(b)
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

    /// An image textured at every scale (a hash of the pixel's index plus a ramp along x).
    fn textured(width: usize, height: usize) -> GrayImage {
        let mut img = GrayImage::new(width, height);
        for (k, v) in img.data.iter_mut().enumerate() {
            *v = ((k * 7919) % 251) as f32 + (k % width) as f32 * 0.37;
        }
        img
    }

    /// A stand-in shape: the 68 points on a spiral about `centre`, 10 to 50 px out.
    fn spiral(centre: Vec2) -> Shape {
        let mut s = Shape::default();
        for i in 0..N_POINTS {
            let a = i as f32 * 0.61;
            s[i] = centre + Vec2::new(a.cos(), a.sin()) * (10.0 + i as f32 * 0.6);
        }
        s
    }

    #[test]
    fn the_descriptors_are_the_same_on_every_cpu() {
        // A textured image, and a face whose windows lie inside it, across its edge and outside.
        let img = textured(160, 120);
        let pyr = Pyramid::new(&img);
        let reference = spiral(Vec2::ZERO);
        for (shift, scale) in [(Vec2::new(80.0, 60.0), 1.0), (Vec2::new(5.0, 60.0), 2.3)] {
            let mut shape = reference;
            for p in shape.0.iter_mut() {
                *p = *p * scale + shift;
            }
            let to_frame = frame_of(&shape, &reference);
            let layouts = Descriptor::CELLS.map(|cells| Descriptor { cells });
            for (spacing, desc) in [1.5, 4.0, 8.0]
                .into_iter()
                .flat_map(|s| layouts.clone().map(move |d| (s, d)))
            {
                let len = desc.features();
                let (mut fast, mut plain) = (vec![0.0; len], vec![0.0; len]);
                features(&pyr, &shape, &to_frame, spacing, desc, &mut fast);
                features_with(
                    &pyr,
                    &shape,
                    &to_frame,
                    spacing,
                    desc,
                    &mut plain,
                    window_inside,
                );
                assert_eq!(fast, plain, "spacing {spacing}, scale {scale}, {desc:?}");
                assert!(fast.iter().all(|v| v.is_finite()) && fast[len - 1] == 1.0);
                let weights: Vec<i8> = (0..desc.rows() * 2 * N_POINTS)
                    .map(|k| (k % 255) as i8)
                    .collect();
                let stage = Stage::new(
                    spacing,
                    &weights,
                    vec![1e-3; 2 * N_POINTS],
                    None,
                    vec![0.5; 2 * N_POINTS],
                );
                assert_eq!(stage.weights(), weights);
                let (mut a, mut b) = ([0.0; 2 * N_POINTS], [0.0; 2 * N_POINTS]);
                predict(&stage, &fast, &mut a);
                predict_with(&stage, &fast, &mut b, steps, column_dots);
                assert_eq!(a, b);
                // Through a basis: the identity's gives the same; a low rank's the same on
                // every CPU.
                let identity = Stage {
                    basis: Some(
                        (0..4 * N_POINTS * N_POINTS)
                            .map(|k| {
                                if k % (2 * N_POINTS + 1) == 0 {
                                    1.0
                                } else {
                                    0.0
                                }
                            })
                            .collect(),
                    ),
                    ..stage.clone()
                };
                predict(&identity, &fast, &mut b);
                assert_eq!(a, b);
                // W's first `rank` columns, row-major.
                let first_columns = |rank: usize| -> Vec<i8> {
                    weights
                        .chunks_exact(2 * N_POINTS)
                        .flat_map(|row| row[..rank].to_vec())
                        .collect()
                };
                let rank = 40;
                let basis = (0..rank * 2 * N_POINTS)
                    .map(|k| (k as f32 * 0.37).sin())
                    .collect();
                let low = Stage::new(
                    spacing,
                    &first_columns(rank),
                    vec![1e-3; rank],
                    Some(basis),
                    vec![0.5; 2 * N_POINTS],
                );
                predict(&low, &fast, &mut a);
                predict_with(&low, &fast, &mut b, steps, column_dots);
                assert_eq!(a, b);
                assert!(a.iter().all(|v| v.is_finite()));
                // Each column is the plain product of the descriptor in steps of 1 / PHI_STEPS
                // and the column; at full rank the update is it plus the bias.
                for rank in [136, 40, 27, 3] {
                    let w = first_columns(rank);
                    let s =
                        Stage::new(spacing, &w, vec![1e-3; rank], None, vec![0.5; 2 * N_POINTS]);
                    predict(&s, &fast, &mut a);
                    for (c, &got) in a[..rank].iter().enumerate() {
                        let mut sum = 0i64;
                        for (r, &x) in fast[..desc.rows()].iter().enumerate() {
                            sum += (x * PHI_STEPS).round() as i64 * w[r * rank + c] as i64;
                        }
                        let want = sum as f32 * (1e-3 / PHI_STEPS) + 0.5;
                        assert_eq!(got, want, "rank {rank}, column {c}");
                    }
                }
            }
        }
    }

    /// One landmark's descriptor worked out plainly: every window sample by
    /// [`GrayImage::sample`], each gradient's orientation by the library's atan2, its vote split
    /// between the two nearest bins of its own cell by scattered additions, then normalised,
    /// clipped and renormalised.
    fn plain_descriptor(
        img: &GrayImage,
        centre: Vec2,
        ax: Vec2,
        ay: Vec2,
        desc: Descriptor,
    ) -> Vec<f32> {
        let grid = desc.grid();
        let per_cell = grid / desc.cells;
        let n = grid + 2;
        let start = centre - (ax + ay) * (0.5 * (n - 1) as f32);
        let at = |u: usize, v: usize| img.sample(start + ax * u as f32 + ay * v as f32);
        let mut d = vec![0.0f32; desc.per_landmark()];
        for v in 0..grid {
            for u in 0..grid {
                let gx = at(u + 2, v + 1) - at(u, v + 1);
                let gy = at(u + 1, v + 2) - at(u + 1, v);
                let mag = (gx * gx + gy * gy).sqrt();
                let pos = gy.atan2(gx).rem_euclid(std::f32::consts::TAU) / std::f32::consts::TAU
                    * BINS as f32;
                let b0 = (pos as usize).min(BINS - 1);
                let w1 = pos - b0 as f32;
                let cell = (v / per_cell) * desc.cells + u / per_cell;
                d[cell * BINS + b0] += mag * (1.0 - w1);
                d[cell * BINS + (b0 + 1) % BINS] += mag * w1;
            }
        }
        for _ in 0..2 {
            let norm = d.iter().map(|v| v * v).sum::<f32>().sqrt() + 1e-3;
            for v in d.iter_mut() {
                *v = (*v / norm).min(0.25);
            }
        }
        d
    }

    #[test]
    fn the_descriptors_are_the_plainly_worked_out_ones() {
        let mut img = GrayImage::new(200, 160);
        for (k, v) in img.data.iter_mut().enumerate() {
            let (x, y) = ((k % 200) as f32, (k / 200) as f32);
            *v = 100.0
                + 60.0 * (0.21 * x + 0.05 * y).sin() * (0.13 * y - 0.02 * x).cos()
                + ((k * 7919) % 13) as f32;
        }
        let pyr = Pyramid::new(&img);
        let reference = spiral(Vec2::ZERO);
        // Turned by 0.4 rad, so the windows cut across the pixel grid.
        let turn = glam::Mat2::from_angle(0.4);
        let mut shape = reference;
        for p in shape.0.iter_mut() {
            *p = turn * *p * 0.8 + Vec2::new(100.0, 80.0);
        }
        let to_frame = frame_of(&shape, &reference);
        let to_image = to_frame.inverse();
        for desc in Descriptor::CELLS.map(|cells| Descriptor { cells }) {
            // A spacing under one source pixel per sample, so the search reads the image itself.
            let spacing = 0.9 * to_frame.scale();
            let mut fast = vec![0.0; desc.features()];
            features(&pyr, &shape, &to_frame, spacing, desc, &mut fast);
            let (ax, ay) = (
                to_image.a.rotate(Vec2::X) * spacing,
                to_image.a.rotate(Vec2::Y) * spacing,
            );
            let len = desc.per_landmark();
            for i in 0..N_POINTS {
                let plain = plain_descriptor(&img, shape[i], ax, ay, desc);
                let got = &fast[i * len..(i + 1) * len];
                let worst = got
                    .iter()
                    .zip(&plain)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0f32, f32::max);
                // fast_atan2 is within 0.3° of atan2: a vote's split moves by under 1 % of it.
                assert!(worst < 0.01, "{desc:?}, landmark {i}: off by {worst}");
            }
        }
    }

    #[test]
    fn descriptor_steps_are_the_same_by_blocks_and_one_by_one() {
        // 70 values (two blocks of 32 and six left over), in range, outside it and NaN.
        let mut phi: Vec<f32> = (0..70).map(|k| (k as f32 * 0.91).sin() * 0.3).collect();
        phi[3] = f32::NAN;
        phi[40] = -0.0;
        phi[41] = 0.25;
        let mut want = vec![0u8; 70];
        steps(&phi, &mut want);
        assert_eq!(want[3], 0);
        assert_eq!(want[41], 127);
        assert!(want.iter().all(|&q| q <= 127));
        for (q, &v) in want.iter().zip(&phi) {
            if v.is_finite() {
                assert_eq!(*q as f32, (v.clamp(0.0, 0.25) * PHI_STEPS).round(), "{v}");
            }
        }
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            let mut got = vec![0u8; 70];
            // SAFETY: the CPU has AVX2, checked just above.
            unsafe { steps_avx2(&phi, &mut got) };
            assert_eq!(got, want);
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

    #[test]
    fn the_gram_matrix_in_blocks_is_the_product() {
        // Odd sizes, so the last column block is narrower than the others.
        let x =
            nalgebra::DMatrix::<f32>::from_fn(37, 13, |r, c| ((r * 31 + c * 17) % 11) as f32 - 5.0);
        let xt = x.transpose();
        let whole: nalgebra::DMatrix<f64> = (&xt * &x).cast();
        assert_eq!(gram_matrix(&xt, &x), whole);
    }

    #[test]
    fn the_blocked_solve_matches_nalgebras_cholesky() {
        // Not a multiple of the block, so the last blocks are narrower.
        let m = nalgebra::DMatrix::<f64>::from_fn(260, 250, |r, c| {
            ((r * 7 + c * 13) % 17) as f64 - 8.0 + (r == c) as u8 as f64
        });
        let a = m.transpose() * &m + nalgebra::DMatrix::identity(250, 250);
        let b = nalgebra::DMatrix::<f64>::from_fn(250, 3, |r, c| (r + c) as f64 * 0.1);
        let x = solve_positive_definite(a.clone(), b.clone()).unwrap();
        let expected = a.clone().cholesky().unwrap().solve(&b);
        assert!(
            (&x - &expected).amax() < 1e-9 * expected.amax(),
            "{}",
            (&x - &expected).amax()
        );
        assert!((&a * &x - &b).amax() < 1e-8);
        // Not positive definite: no solution.
        assert!(solve_positive_definite(-a, b).is_none());
    }

    #[test]
    fn a_mirrored_level_reads_as_the_mirror_images_pyramid() {
        // Widths that halve evenly (160) and that do not (163): either way the level's own
        // mirror image, about the axis it reports, gives the mirror image's descriptors.
        for width in [160, 163] {
            let img = textured(width, 120);
            let shape = spiral(Vec2::new(70.0, 60.0));
            let pyr = Pyramid::new(&img);
            // Spacing 6 reads the quarter-size level, away from the boundary between levels.
            let (spacing, desc) = (6.0, Descriptor::NINTHS);
            let px = spacing / frame_of(&shape, &shape).scale();
            let (level, axis) = pyr.mirrored_level(px);
            let (_, f) = pyr.level_for(px);
            assert!(f > 1.0, "{f}");
            let mirrored_shape = shape.mirrored(axis);
            let to_frame = frame_of(&mirrored_shape, &shape);
            let mut from_level = vec![0.0; desc.features()];
            features(
                &level,
                &mirrored_shape,
                &to_frame,
                spacing,
                desc,
                &mut from_level,
            );
            // The level of the source's mirror image, made as the pyramid makes it, cut to the
            // width of whole level pixels so the two mirror about the same axis.
            let whole = ((2.0 * axis + 1.0) as usize).min(width);
            let mut cut = GrayImage::new(whole, img.height);
            for y in 0..img.height {
                cut.data[y * whole..(y + 1) * whole]
                    .copy_from_slice(&img.data[y * width..y * width + whole]);
            }
            let flipped = cut.mirrored();
            let full = Pyramid::new(&flipped);
            let mut from_full = vec![0.0; desc.features()];
            features(
                &full,
                &mirrored_shape,
                &to_frame,
                spacing,
                desc,
                &mut from_full,
            );
            // The same but for rounding: a 2 x 2 block's mean adds its pixels in another order.
            let most = from_level
                .iter()
                .zip(&from_full)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(most < 1e-4, "width {width}: values up to {most} apart");
        }
    }
}
