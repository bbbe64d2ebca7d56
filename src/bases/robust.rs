//! The robust method: a rigid Tomasi–Kanade start, then EM on a probabilistic PCA shape model
//! (after Torresani, Hertzmann & Bregler, "Nonrigid structure-from-motion: estimating shape and
//! motion with hierarchical priors", PAMI 2008):
//!
//! `w_f = s_f R_f (S₀ + Σₖ zₖᶠ Sₖ) + noise`, `z_f ~ N(0, I)`, `noise ~ N(0, σ² I)`,
//!
//! with R_f the first two rows of a rotation, kept exactly orthonormal. Each iteration:
//! - E-step: the Gaussian posterior of each frame's coefficients (mean and covariance);
//! - M-step for the shape: S₀ and the bases in closed form (one 3(m+1) linear system shared
//!   by all 68 points);
//! - M-step for the motion: each frame's rotation and scale by Gauss–Newton on the expected
//!   residual, then the noise variance.
//!
//! The Gaussian prior is what keeps the bases from fitting noise and makes the problem well
//! posed where the paper's closed form is not. The bases start from a PCA of the rigid fit's
//! residuals lifted to 3D through each frame's rotation.
//!
//! Two additions to the plain EM, both measured on ICT sequences (`eval-nrsfm`):
//! - a zero-mean Gaussian prior on the bases' entries (`Options::basis_prior`, a ridge in the
//!   shape M-step): without it the EM's fixed point overfits depth, and more iterations lower
//!   the reprojection error while raising e3D and the pose error;
//! - a gauge for the trade between pose and deformation: a basis that is an infinitesimal
//!   turn of S₀ (`ω × S₀`) gives the same images as turning the camera, so after each shape
//!   M-step each basis loses its turn of the upper face ([`RIGID_POINTS`], brows, nose and
//!   eyes), and the rotations take it up. The head's rotation is then that of its most rigid
//!   part rather than of the whole face with its jaw.
//!
//! The iterations are accelerated by SQUAREM ([`extrapolate`]) and stop when one turns the
//! frames by less than `Options::tolerance` degrees on average. Cost per iteration: the frames
//! go through in cache-sized blocks ([`BLOCK`]), the O(F·m·N) parts as matrix products, the
//! per-frame m x m posteriors solved four frames at a time in SIMD lanes; nothing is allocated
//! per frame.

use super::measurement::{right_singular, Measurements};
use super::rigid::{frame_motions, metric_upgrade};
use super::{Diagnostics, Options, Progress, RawFit};
use crate::error::{Error, Result};
use crate::shape::N_POINTS;
use glam::{DMat3, DQuat, DVec2, DVec3};
use nalgebra::{DMatrix, Matrix3, SymmetricEigen};

const N: usize = N_POINTS;
/// Rigid alternations before the bases are added.
const RIGID_ITERATIONS: usize = 8;
/// Gauss–Newton steps per frame in each motion update.
const MOTION_STEPS: usize = 2;

type Shape = [DVec3; N];

struct State {
    obs: Vec<[DVec2; N]>,
    rot: Vec<DMat3>,
    scale: Vec<f64>,
    mean: Shape,
    bases: Vec<Shape>,
    /// m x F: column f is frame f's posterior mean of the coefficients.
    mu: DMatrix<f64>,
    sigma2: f64,
    /// Floor of σ² (noise-free data would drive it to 0).
    sigma2_floor: f64,
    /// Weight of the Gaussian prior on the bases' entries, relative to the mean diagonal of
    /// the shape M-step's system.
    basis_prior: f64,
}

/// Frames processed together: one block's work space (about 0.5 MB at m = 20) stays in cache
/// from its E-step through its motion step to its share of the shape M-step's sums, rather
/// than streaming F-wide matrices through memory several times per iteration.
const BLOCK: usize = 64;

/// Work space reused by every iteration, so that an iteration allocates nothing per frame.
/// Block-wide matrices have `BLOCK` columns (or rows) of which the block's first `b` are used.
#[derive(Default)]
struct Work {
    /// m x 3N and 3N x m: the bases, one per row and one per column.
    bases_rows: DMatrix<f64>,
    bases_cols: DMatrix<f64>,
    /// 3N x BLOCK: column i is the block's frame i observation lifted to 3D, `Rᵀ₂ w_f`,
    /// point-major.
    lifted: DMatrix<f64>,
    /// 7 x BLOCK: column i is `(1, −n nᵀ packed)` of the frame's viewing direction n.
    nnx: DMatrix<f64>,
    /// m x BLOCK: column i is `B e_f`.
    proj: DMatrix<f64>,
    /// P x BLOCK (P = (m+1)(m+2)/2 pairs a ≤ b): column i is `tr(C_ab (I − n nᵀ))`.
    gproj: DMatrix<f64>,
    /// m(m+1)/2 x BLOCK: column i is the frame's posterior covariance, pairs k ≤ l.
    covp: DMatrix<f64>,
    /// 3N x BLOCK: column i is the frame's expected deformation `Σₖ μₖ Sₖ`.
    deform: DMatrix<f64>,
    /// 9 x BLOCK: column i is `Σ_kl Σ_kl C_kl` (the covariance's share of `E[S Sᵀ]`), by
    /// columns.
    phicov: DMatrix<f64>,
    /// BLOCK x (m + 1): row i is `s_f (1, μ_f)`.
    zs: DMatrix<f64>,
    /// P x BLOCK: column i is `s² E[z̃_a z̃_b]`.
    eab: DMatrix<f64>,
    /// BLOCK x 7: row i is `(n nᵀ packed, 1)`.
    nnf: DMatrix<f64>,
    /// The shape M-step's sums over all frames: 3N x (m + 1) `Σ_f s_f z̃_f ⊗ e_f` and P x 7
    /// `Σ_f s² E[z̃_a z̃_b] (n nᵀ packed, 1)`.
    rhs: DMatrix<f64>,
    enn: DMatrix<f64>,
    /// m(m+1)/2: the sum over frames of the posterior covariances, pairs k ≤ l.
    cov_sum: Vec<f64>,
    /// Scratch of the lane-parallel posterior (m x m and m, per lane).
    a4: Vec<Lanes>,
    u4: Vec<Lanes>,
    y4: Vec<Lanes>,
    x4: Vec<Lanes>,
    cov4: Vec<Lanes>,
}

impl Work {
    /// Sizes the work space for m bases and loads the shape; zeroes the sums.
    fn prepare(&mut self, st: &State) {
        let m = st.bases.len();
        let size = m + 1;
        let dn = 3 * N;
        let pairs = size * (size + 1) / 2;
        let mpairs = m * (m + 1) / 2;
        ensure(&mut self.lifted, dn, BLOCK);
        ensure(&mut self.deform, dn, BLOCK);
        ensure(&mut self.zs, BLOCK, size);
        ensure(&mut self.eab, pairs, BLOCK);
        ensure(&mut self.nnf, BLOCK, 7);
        ensure(&mut self.covp, mpairs, BLOCK);
        ensure(&mut self.rhs, dn, size);
        ensure(&mut self.enn, pairs, 7);
        self.rhs.fill(0.0);
        self.enn.fill(0.0);
        self.cov_sum.clear();
        self.cov_sum.resize(mpairs, 0.0);
        if m == 0 {
            self.deform.fill(0.0);
            return;
        }
        ensure(&mut self.bases_rows, m, dn);
        ensure(&mut self.bases_cols, dn, m);
        ensure(&mut self.nnx, 7, BLOCK);
        ensure(&mut self.proj, m, BLOCK);
        ensure(&mut self.gproj, pairs, BLOCK);
        ensure(&mut self.phicov, 9, BLOCK);
        for (k, b) in st.bases.iter().enumerate() {
            for (j, p) in b.iter().enumerate() {
                for c in 0..3 {
                    self.bases_rows[(k, 3 * j + c)] = p[c];
                    self.bases_cols[(3 * j + c, k)] = p[c];
                }
            }
        }
    }
}

/// Column c of a (column-major) matrix as a slice.
fn col_mut(mat: &mut DMatrix<f64>, c: usize) -> &mut [f64] {
    let r = mat.nrows();
    &mut mat.as_mut_slice()[c * r..(c + 1) * r]
}

/// Index of the pair a ≤ b among the pairs of `size` components, row by row.
#[inline]
fn pair(size: usize, a: usize, b: usize) -> usize {
    a * size - a * (a + 1) / 2 + b
}

/// Resizes `mat` to `r` x `c` (contents unspecified) without reallocating when it fits.
fn ensure(mat: &mut DMatrix<f64>, r: usize, c: usize) {
    if mat.nrows() != r || mat.ncols() != c {
        *mat = DMatrix::zeros(r, c);
    }
}

/// Second moments of the shape model: for components a, b (0 = S₀, k = basis k),
/// `C_ab = Σ_j X_a[j] X_b[j]ᵀ`.
struct Moments {
    /// Row `pair(a, b)`: `[tr C, S00, S11, S22, 2 S01, 2 S02, 2 S12]` with S the symmetric
    /// part of `C_ab`, so that `pmat · (1, −n nᵀ packed)` is `tr(C_ab (I − n nᵀ)) =
    /// tr C − nᵀ S n` (the components' inner product seen through a camera looking along n)
    /// for every pair at once.
    pmat: DMatrix<f64>,
    /// Column `pair(k, l)` of the bases (k ≤ l): `C_kl + C_lk`, or `C_kk` on the diagonal
    /// (by columns), so that `Σ_kl Σ_kl C_kl = Σ_{k≤l} Σ_kl sym_kl` for a symmetric Σ.
    symmat: DMatrix<f64>,
}

impl Moments {
    fn new(mean: &Shape, bases: &[Shape]) -> Moments {
        let comps: Vec<&Shape> = std::iter::once(mean).chain(bases.iter()).collect();
        let size = comps.len();
        let mut full = vec![DMat3::ZERO; size * size];
        let mut packed = vec![[0.0; 7]; size * size];
        for a in 0..size {
            for b in a..size {
                let mut c = DMat3::ZERO;
                for (pa, pb) in comps[a].iter().zip(comps[b].iter()) {
                    c += outer(*pa, *pb);
                }
                let s = 0.5 * (c + c.transpose());
                let p = [
                    c.x_axis.x + c.y_axis.y + c.z_axis.z,
                    s.x_axis.x,
                    s.y_axis.y,
                    s.z_axis.z,
                    2.0 * s.y_axis.x,
                    2.0 * s.z_axis.x,
                    2.0 * s.z_axis.y,
                ];
                full[a * size + b] = c;
                full[b * size + a] = c.transpose();
                packed[a * size + b] = p;
                packed[b * size + a] = p;
            }
        }
        let m = size - 1;
        let mut sym = vec![DMat3::ZERO; m * m];
        for k in 0..m {
            for l in k..m {
                let c = full[(k + 1) * size + l + 1];
                sym[k * m + l] = if k == l { c } else { c + c.transpose() };
            }
        }
        let pairs = size * (size + 1) / 2;
        let mut pmat = DMatrix::<f64>::zeros(pairs, 7);
        for a in 0..size {
            for b in a..size {
                let p = &packed[a * size + b];
                for (c, v) in p.iter().enumerate() {
                    pmat[(pair(size, a, b), c)] = *v;
                }
            }
        }
        let mut symmat = DMatrix::<f64>::zeros(9, m * (m + 1) / 2);
        for k in 0..m {
            for l in k..m {
                let c = sym[k * m + l].to_cols_array();
                for (r, v) in c.iter().enumerate() {
                    symmat[(r, pair(m, k, l))] = *v;
                }
            }
        }
        Moments { pmat, symmat }
    }
}

fn outer(a: DVec3, b: DVec3) -> DMat3 {
    DMat3::from_cols(a * b.x, a * b.y, a * b.z)
}

/// `[n0², n1², n2², n0 n1, n0 n2, n1 n2]`.
fn nn_of(n: DVec3) -> [f64; 6] {
    [
        n.x * n.x,
        n.y * n.y,
        n.z * n.z,
        n.x * n.y,
        n.x * n.z,
        n.y * n.z,
    ]
}

pub(super) fn factorize(
    w: &Measurements,
    m: usize,
    opts: &Options,
    diag: &mut Diagnostics,
    progress: &mut dyn FnMut(Progress),
    start: Option<&RawFit>,
) -> Result<RawFit> {
    let frames = w.num_frames();
    let obs: Vec<[DVec2; N]> = (0..frames).map(|f| w.frame(f)).collect();
    let mut work = Work::default();
    let basis_prior = opts.basis_prior.max(0.0);
    let (mut st, rigid_iterations) = match start.filter(|s| s.bases.len() == m) {
        Some(s) => (warm_start(obs, s, basis_prior), 0),
        None => {
            let mut st = rigid_start(w, obs, basis_prior, diag)?;
            progress(Progress {
                stage: format!(
                    "robust: rigid start, orthonormality residual {:.2e}",
                    diag.g_fit_residual
                ),
                fraction: 0.05,
            });
            for _ in 0..RIGID_ITERATIONS {
                opts.cancel.check()?;
                iterate(&mut st, &mut work)?;
            }
            if m > 0 {
                init_bases(&mut st, m);
            }
            (st, RIGID_ITERATIONS)
        }
    };
    diag.rank = 3;
    let max_iter = opts.max_iterations.max(1);
    let mut iterations = 0;
    // One EM iteration with its report; returns the frames' mean turn and whether it is the
    // last.
    let mut em = |st: &mut State, work: &mut Work, iterations: &mut usize| -> Result<(f64, bool)> {
        opts.cancel.check()?;
        let before = st.rot.clone();
        iterate(st, work)?;
        *iterations += 1;
        let turn = mean_turn_deg(&before, &st.rot);
        progress(Progress {
            stage: format!(
                "robust: EM iteration {iterations}, noise {:.3} px, frames turned {turn:.3}°",
                st.sigma2.sqrt(),
            ),
            fraction: 0.1 + 0.85 * *iterations as f64 / max_iter as f64,
        });
        let converged =
            *iterations >= 3 && (turn < opts.tolerance || st.sigma2 <= st.sigma2_floor * 1.0001);
        Ok((turn, converged || *iterations >= max_iter))
    };
    // SQUAREM (Varadhan & Roland 2008): two EM iterations, a step along their squared
    // extrapolation, and one more EM iteration from there. EM alone creeps along the depth
    // ambiguity (out-of-plane turns traded against the bases' depth) at a few percent per
    // iteration. The extrapolated point is kept only if the iteration from it turns the
    // frames less than the second plain one did (the turn is the EM's residual); the longest
    // step doubles after each success at that length and halves after each failure.
    let mut step_max = INITIAL_STEP;
    if m > 0 {
        loop {
            let p0 = Params::of(&st);
            let (_, last) = em(&mut st, &mut work, &mut iterations)?;
            if last {
                break;
            }
            let p1 = Params::of(&st);
            let (t1, last) = em(&mut st, &mut work, &mut iterations)?;
            if last {
                break;
            }
            let p2 = Params::of(&st);
            let alpha = extrapolate(&mut st, &p0, &p1, &p2, step_max);
            if alpha <= 1.0 {
                continue;
            }
            let (t2, last) = em(&mut st, &mut work, &mut iterations)?;
            if last {
                break;
            }
            if t2 > t1 {
                p2.restore(&mut st);
                step_max = (step_max / 2.0).max(1.0);
            } else if alpha >= step_max {
                step_max *= 2.0;
            }
        }
    }
    diag.iterations = iterations + rigid_iterations;
    diag.noise_px = st.sigma2.sqrt();
    let mut mean_cov = DMatrix::<f64>::zeros(m, m);
    let mut p = 0;
    for k in 0..m {
        for l in k..m {
            mean_cov[(k, l)] = work.cov_sum[p] / frames as f64;
            mean_cov[(l, k)] = mean_cov[(k, l)];
            p += 1;
        }
    }
    Ok(RawFit {
        rotations: st.rot,
        scales: st.scale,
        mean: st.mean,
        bases: st.bases,
        coeffs: st
            .mu
            .column_iter()
            .map(|v| v.iter().copied().collect())
            .collect(),
        coeff_cov: Some(mean_cov),
    })
}

/// The first longest SQUAREM step (in units of the EM step).
const INITIAL_STEP: f64 = 2.0;

/// What one EM iteration maps to the next: the motion, the shape and the noise.
struct Params {
    rot: Vec<DMat3>,
    scale: Vec<f64>,
    mean: Shape,
    bases: Vec<Shape>,
    sigma2: f64,
}

impl Params {
    fn of(st: &State) -> Params {
        Params {
            rot: st.rot.clone(),
            scale: st.scale.clone(),
            mean: st.mean,
            bases: st.bases.clone(),
            sigma2: st.sigma2,
        }
    }

    fn restore(self, st: &mut State) {
        st.rot = self.rot;
        st.scale = self.scale;
        st.mean = self.mean;
        st.bases = self.bases;
        st.sigma2 = self.sigma2;
    }
}

/// Sets the state to the SQUAREM point `θ₀ − 2α r + α² v` from three successive EM points,
/// `r = θ₁ − θ₀`, `v = θ₂ − 2θ₁ + θ₀`, with the step `α = −‖r‖ / ‖v‖` clamped to
/// `[−step_max, −1]`; returns |α|. At α = −1 that point is θ₂, the state as it stands, which
/// is left alone. Rotations move in each frame's tangent space
/// at θ₀ (axis-angle of `R₀ᵀ R`). The norm weighs a change by how far it moves the image
/// points: a frame's turn or relative scale change δ by `N ρ² δ²` (ρ the RMS radius of S₀),
/// a shape entry by F (it moves a point in every frame). σ² is θ₂'s.
fn extrapolate(st: &mut State, p0: &Params, p1: &Params, p2: &Params, step_max: f64) -> f64 {
    let frames = p0.rot.len();
    let rho2 = p2.mean.iter().map(|p| p.length_squared()).sum::<f64>() / N as f64;
    let w_frame = N as f64 * rho2;
    let w_shape = frames as f64;
    let (mut rr, mut vv) = (0.0, 0.0);
    let tangents: Vec<(DVec3, DVec3)> = (0..frames)
        .map(|f| {
            let t1 = log_rotation(p0.rot[f].transpose() * p1.rot[f]);
            let t2 = log_rotation(p0.rot[f].transpose() * p2.rot[f]);
            let (ds, dv) = (
                p1.scale[f] - p0.scale[f],
                p2.scale[f] - 2.0 * p1.scale[f] + p0.scale[f],
            );
            rr += w_frame * (t1.length_squared() + ds * ds);
            vv += w_frame * ((t2 - 2.0 * t1).length_squared() + dv * dv);
            (t1, t2)
        })
        .collect();
    let shapes = |p: &Params| -> Vec<DVec3> {
        std::iter::once(&p.mean)
            .chain(&p.bases)
            .flat_map(|s| s.iter().copied())
            .collect()
    };
    let (s0, s1, s2) = (shapes(p0), shapes(p1), shapes(p2));
    for ((a, b), c) in s0.iter().zip(&s1).zip(&s2) {
        rr += w_shape * (*b - *a).length_squared();
        vv += w_shape * (*c - 2.0 * *b + *a).length_squared();
    }
    let alpha = if vv > 0.0 {
        (rr / vv).sqrt().clamp(1.0, step_max)
    } else {
        1.0
    };
    if alpha <= 1.0 {
        return 1.0;
    }
    let (c1, c2) = (2.0 * alpha, alpha * alpha);
    for (f, (t1, t2)) in tangents.into_iter().enumerate() {
        let t = c1 * t1 + c2 * (t2 - 2.0 * t1);
        st.rot[f] = p0.rot[f] * DMat3::from_quat(DQuat::from_scaled_axis(t));
        let s = p0.scale[f]
            + c1 * (p1.scale[f] - p0.scale[f])
            + c2 * (p2.scale[f] - 2.0 * p1.scale[f] + p0.scale[f]);
        st.scale[f] = s.max(f64::MIN_POSITIVE);
    }
    let mut x = s0
        .iter()
        .zip(&s1)
        .zip(&s2)
        .map(|((a, b), c)| *a + c1 * (*b - *a) + c2 * (*c - 2.0 * *b + *a));
    for shape in std::iter::once(&mut st.mean).chain(st.bases.iter_mut()) {
        for p in shape.iter_mut() {
            *p = x.next().expect("one point per point");
        }
    }
    alpha
}

/// The rotation vector (axis times angle, at most π) of a rotation.
fn log_rotation(r: DMat3) -> DVec3 {
    let q = DQuat::from_mat3(&r).normalize();
    // q and −q are the same rotation; w ≥ 0 is the one of angle ≤ π.
    if q.w < 0.0 { -q } else { q }.to_scaled_axis()
}

/// Mean over the frames of the angle between two rotations of each, degrees.
fn mean_turn_deg(a: &[DMat3], b: &[DMat3]) -> f64 {
    let mut acc = DMat3::ZERO;
    for (p, q) in a.iter().zip(b) {
        acc += p.transpose() * *q;
    }
    let g = crate::eval::metrics::polar_rotation(&acc);
    let mut sum = 0.0;
    for (p, q) in a.iter().zip(b) {
        let d = *p * g - *q;
        let chord =
            (d.x_axis.length_squared() + d.y_axis.length_squared() + d.z_axis.length_squared())
                .sqrt();
        sum += 2.0
            * (chord / (2.0 * std::f64::consts::SQRT_2))
                .clamp(0.0, 1.0)
                .asin();
    }
    (sum / a.len().max(1) as f64).to_degrees()
}

/// Tomasi–Kanade on the leading three singular vectors: rotations, scales and a rigid S₀.
fn rigid_start(
    w: &Measurements,
    obs: Vec<[DVec2; N]>,
    basis_prior: f64,
    diag: &mut Diagnostics,
) -> Result<State> {
    let frames = obs.len();
    let (sigma, v) = right_singular(&w.w);
    if !(sigma.len() >= 3 && sigma[2] > 1e-9 * sigma[0]) {
        return Err(Error::Numeric {
            stage: "nrsfm robust method",
            msg: "W has rank below 3: the shapes are flat or do not change view".into(),
        });
    }
    let v3 = v.columns(0, 3).into_owned();
    let mt = &w.w * &v3; // U Σ, 2F x 3
    let up = metric_upgrade(&mt)?;
    diag.q_clipped = up.clipped;
    let p = &mt * up.g;
    let (rot, scale, residual) = frame_motions(&p, frames);
    diag.g_fit_residual = residual;
    let ginv = up.g.try_inverse().ok_or_else(|| Error::Numeric {
        stage: "nrsfm robust method",
        msg: "the rigid metric upgrade is singular".into(),
    })?;
    let s0 = ginv * v3.transpose(); // 3 x n
    let mut mean = [DVec3::ZERO; N];
    for (j, p) in mean.iter_mut().enumerate() {
        *p = DVec3::new(s0[(0, j)], s0[(1, j)], s0[(2, j)]);
    }
    let spread = mean_square(&obs);
    let mut st = State {
        obs,
        rot,
        scale,
        mean,
        bases: Vec::new(),
        mu: DMatrix::zeros(0, frames),
        sigma2: spread,
        sigma2_floor: 1e-14 * spread,
        basis_prior,
    };
    normalise_scale(&mut st);
    Ok(st)
}

/// The mean square of the centred image coordinates, px².
fn mean_square(obs: &[[DVec2; N]]) -> f64 {
    let total: f64 = obs
        .iter()
        .flat_map(|o| o.iter())
        .map(|p| p.length_squared())
        .sum();
    total / (2 * N * obs.len().max(1)) as f64
}

/// The state of an earlier factorisation of nearly the same W (the previous pass of the
/// perspective correction), for `obs`: EM goes on from there instead of from a rigid start.
/// σ² is the mean square residual of that state on `obs`.
fn warm_start(obs: Vec<[DVec2; N]>, start: &RawFit, basis_prior: f64) -> State {
    let m = start.bases.len();
    let frames = obs.len();
    let mut sq = 0.0;
    for (f, o) in obs.iter().enumerate() {
        let r = start.rotations[f];
        let (r1, r2) = (r.row(0), r.row(1));
        for (j, p) in o.iter().enumerate() {
            let mut x = start.mean[j];
            for (b, z) in start.bases.iter().zip(&start.coeffs[f]) {
                x += *z * b[j];
            }
            sq += (*p - start.scales[f] * DVec2::new(r1.dot(x), r2.dot(x))).length_squared();
        }
    }
    let spread = mean_square(&obs);
    let floor = 1e-14 * spread;
    State {
        rot: start.rotations.clone(),
        scale: start.scales.clone(),
        mean: start.mean,
        bases: start.bases.clone(),
        mu: DMatrix::from_fn(m, frames, |k, f| start.coeffs[f][k]),
        sigma2: (sq / (2 * N * frames.max(1)) as f64).max(floor),
        sigma2_floor: floor,
        basis_prior,
        obs,
    }
}

/// The bases' start: PCA of each frame's rigid residual, lifted to 3D by the transpose of its
/// camera rows (the depth it cannot see is left at zero; EM fills it in from other views).
fn init_bases(st: &mut State, m: usize) {
    let frames = st.obs.len();
    let mut lifted = DMatrix::<f64>::zeros(frames, 3 * N);
    for f in 0..frames {
        let r = st.rot[f];
        let (r1, r2) = (r.row(0), r.row(1));
        let s = st.scale[f];
        for j in 0..N {
            let p = st.mean[j];
            let d = st.obs[f][j] - s * DVec2::new(r1.dot(p), r2.dot(p));
            let l = (d.x * r1 + d.y * r2) / s;
            lifted[(f, 3 * j)] = l.x;
            lifted[(f, 3 * j + 1)] = l.y;
            lifted[(f, 3 * j + 2)] = l.z;
        }
    }
    // Gram matrix by one (cache-blocked) product rather than column dot products.
    let mut gram = DMatrix::<f64>::zeros(3 * N, 3 * N);
    gram.gemm(1.0 / frames as f64, &lifted.transpose(), &lifted, 0.0);
    let eig = SymmetricEigen::new(gram);
    let mut order: Vec<usize> = (0..3 * N).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    st.bases = (0..m)
        .map(|k| {
            let i = order[k];
            let sd = eig.eigenvalues[i].max(0.0).sqrt();
            let mut b = [DVec3::ZERO; N];
            for (j, p) in b.iter_mut().enumerate() {
                let e = eig.eigenvectors.column(i);
                *p = DVec3::new(e[3 * j], e[3 * j + 1], e[3 * j + 2]) * sd;
            }
            b
        })
        .collect();
    let rest: f64 = order[m..]
        .iter()
        .map(|&i| eig.eigenvalues[i].max(0.0))
        .sum();
    let s2 = st.scale.iter().map(|s| s * s).sum::<f64>() / frames as f64;
    st.sigma2 = (s2 * rest / (2 * N) as f64).max(st.sigma2_floor);
    st.mu = DMatrix::zeros(m, frames);
}

/// Mean scale to 1 (the scale shared by the cameras and the shape is a gauge).
fn normalise_scale(st: &mut State) {
    let a = st.scale.iter().sum::<f64>() / st.scale.len() as f64;
    if a > 0.0 && a.is_finite() {
        st.scale.iter_mut().for_each(|s| *s /= a);
        st.mean.iter_mut().for_each(|p| *p *= a);
        for b in st.bases.iter_mut() {
            b.iter_mut().for_each(|p| *p *= a);
        }
    }
}

/// One EM iteration: for each frame (the shape fixed) the coefficients' posterior and then the
/// frame's motion; then the shape M-step for S₀ and the bases, and the noise variance.
///
/// The frames are independent given the shape, so the E-step and motion step of one block of
/// frames after another gives exactly the frame-by-frame order; within a block the O(m·N)
/// parts are matrix products (`B E`, `Bᵀ μ`, `E Z`).
fn iterate(st: &mut State, work: &mut Work) -> Result<()> {
    let frames = st.obs.len();
    let size = st.bases.len() + 1;
    let mom = Moments::new(&st.mean, &st.bases);
    work.prepare(st);
    let mut sq = 0.0;
    for f0 in (0..frames).step_by(BLOCK) {
        sq += block(st, &mom, work, f0, BLOCK.min(frames - f0))?;
    }
    st.sigma2 = (sq / (2 * N * frames) as f64).max(st.sigma2_floor);
    if !st.sigma2.is_finite() {
        return Err(Error::Numeric {
            stage: "nrsfm robust method",
            msg: "EM diverged (non-finite noise variance)".into(),
        });
    }
    // Shape M-step: (Σ_f s² E_f ⊗ (I − n nᵀ) + λ) x_j = Σ_f s z̃ ⊗ Rᵀ w_j, the same matrix
    // for all j; λ is the Gaussian prior on the bases' entries (none on S₀).
    let dim = 3 * size;
    let mut big = DMatrix::<f64>::zeros(dim, dim);
    for a in 0..size {
        for b in a..size {
            let r = pair(size, a, b);
            let p: [f64; 7] = std::array::from_fn(|c| work.enn[(r, c)]);
            let nnt = [[p[0], p[3], p[4]], [p[3], p[1], p[5]], [p[4], p[5], p[2]]];
            for c in 0..3 {
                for d in 0..3 {
                    let v = if c == d { p[6] } else { 0.0 } - nnt[c][d];
                    big[(3 * a + c, 3 * b + d)] = v;
                    big[(3 * b + d, 3 * a + c)] = v;
                }
            }
        }
    }
    let scale = big.trace() / dim as f64;
    let ridge = 1e-10 * scale;
    let prior = st.basis_prior * scale;
    for d in 0..dim {
        big[(d, d)] += ridge + if d >= 3 { prior } else { 0.0 };
    }
    let Some(ch) = big.cholesky() else {
        return Err(Error::Numeric {
            stage: "nrsfm robust method",
            msg: "the shape update is singular (too few distinct views?)".into(),
        });
    };
    let mut b = DMatrix::<f64>::zeros(dim, N);
    for a in 0..size {
        for j in 0..N {
            for c in 0..3 {
                b[(3 * a + c, j)] = work.rhs[(3 * j + c, a)];
            }
        }
    }
    let x = ch.solve(&b);
    st.mean = component(&x, 0);
    st.bases = (1..size).map(|a| component(&x, a)).collect();
    remove_rigid_rotation(&st.mean, &mut st.bases);
    normalise_scale(st);
    Ok(())
}

/// The E-step and the motion M-step of frames `f0..f0 + b`, and their share of the shape
/// M-step's sums (`work.rhs`, `work.enn`, `work.cov_sum`): Σ_f s² E[z̃_a z̃_b] (n nᵀ, 1) and
/// Σ_f s z̃_a Rᵀ w_j, with z̃ = (1, μ) and E[z̃ z̃ᵀ] = z̃ z̃ᵀ + diag(0, Σ). Returns the
/// frames' expected squared residual.
fn block(st: &mut State, mom: &Moments, work: &mut Work, f0: usize, b: usize) -> Result<f64> {
    let m = st.bases.len();
    let size = m + 1;
    let mpairs = m * (m + 1) / 2;
    let frames = f0..f0 + b;
    for (i, f) in frames.clone().enumerate() {
        lift(st.rot[f], &st.obs[f], col_mut(&mut work.lifted, i));
    }
    if m > 0 {
        for (i, f) in frames.clone().enumerate() {
            let nn = nn_of(st.rot[f].row(2));
            let col = col_mut(&mut work.nnx, i);
            col[0] = 1.0;
            for (c, v) in col[1..].iter_mut().zip(nn) {
                *c = -v;
            }
        }
        work.proj
            .columns_mut(0, b)
            .gemm(1.0, &work.bases_rows, &work.lifted.columns(0, b), 0.0);
        work.gproj
            .columns_mut(0, b)
            .gemm(1.0, &mom.pmat, &work.nnx.columns(0, b), 0.0);
        for i0 in (0..b).step_by(LANES) {
            posterior(st, work, f0, i0, b)?;
        }
        work.deform
            .columns_mut(0, b)
            .gemm(1.0, &work.bases_cols, &st.mu.columns(f0, b), 0.0);
        work.phicov
            .columns_mut(0, b)
            .gemm(1.0, &mom.symmat, &work.covp.columns(0, b), 0.0);
        for col in work.covp.as_slice().chunks_exact(work.covp.nrows()).take(b) {
            for (acc, v) in work.cov_sum.iter_mut().zip(col) {
                *acc += v;
            }
        }
    }
    let mut sq = 0.0;
    for (i, f) in frames.enumerate() {
        let phi_cov = if m > 0 {
            DMat3::from_cols_slice(work.phicov.column(i).as_slice())
        } else {
            DMat3::ZERO
        };
        sq += motion_step(st, f, work.deform.column(i).as_slice(), phi_cov);
        lift(st.rot[f], &st.obs[f], col_mut(&mut work.lifted, i));
        let nn = nn_of(st.rot[f].row(2));
        for (c, v) in nn.iter().enumerate() {
            work.nnf[(i, c)] = *v;
        }
        work.nnf[(i, 6)] = 1.0;
        let s = st.scale[f];
        let s2 = s * s;
        let mu = st.mu.column(f);
        let mu = mu.as_slice();
        work.zs[(i, 0)] = s;
        for (a, &z) in mu.iter().enumerate() {
            work.zs[(i, a + 1)] = s * z;
        }
        // Pairs (0, b) first, then (a, b ≥ a) for a ≥ 1, in the order of `covp`.
        let col = col_mut(&mut work.eab, i);
        col[0] = s2;
        for (c, &z) in col[1..size].iter_mut().zip(mu) {
            *c = s2 * z;
        }
        let cov = &work.covp.as_slice()[i * mpairs..(i + 1) * mpairs];
        let mut p = 0;
        for k in 0..m {
            for l in k..m {
                col[size + p] = s2 * (mu[k] * mu[l] + cov[p]);
                p += 1;
            }
        }
    }
    work.rhs
        .gemm(1.0, &work.lifted.columns(0, b), &work.zs.rows(0, b), 1.0);
    work.enn
        .gemm(1.0, &work.eab.columns(0, b), &work.nnf.rows(0, b), 1.0);
    Ok(sq)
}

/// An observation lifted to 3D by its camera rows, `Rᵀ₂ w`, point-major.
fn lift(r: DMat3, obs: &[DVec2; N], out: &mut [f64]) {
    let (r1, r2) = (r.row(0), r.row(1));
    for (o, e) in obs.iter().zip(out.chunks_exact_mut(3)) {
        let v = o.x * r1 + o.y * r2;
        e.copy_from_slice(&[v.x, v.y, v.z]);
    }
}

/// The points whose shape defines the head's rotation: brows, nose and eyes (17-47). The
/// deformations are kept free of any rotation of these points, so that an expression (a jaw
/// opening, a smile) does not turn the head: a basis `ω × S₀` and a small turn of the camera
/// give the same images, and the likelihood cannot tell them apart.
pub(super) const RIGID_POINTS: std::ops::Range<usize> = 17..48;

/// Removes from each basis its infinitesimal rotation of the rigid points about S₀: the ω
/// minimising `Σ_{j rigid} ‖(Sₖ[j] − c̄ₖ) − ω × (S₀[j] − c̄₀)‖²` (c̄ the rigid points'
/// centroids), then `Sₖ ← Sₖ − ω × (S₀ − centroid of S₀)`, which leaves each basis' centroid
/// unchanged. The frames' rotations take the turn up in the next motion step.
fn remove_rigid_rotation(mean: &Shape, bases: &mut [Shape]) {
    let n = RIGID_POINTS.len() as f64;
    let c0 = RIGID_POINTS.map(|j| mean[j]).sum::<DVec3>() / n;
    let call = mean.iter().copied().sum::<DVec3>() / N as f64;
    let mut a_mat = DMat3::ZERO;
    for j in RIGID_POINTS {
        let a = mean[j] - c0;
        a_mat += DMat3::from_diagonal(DVec3::splat(a.length_squared())) - outer(a, a);
    }
    if a_mat.determinant().abs() <= f64::MIN_POSITIVE {
        return;
    }
    let a_inv = a_mat.inverse();
    for b in bases.iter_mut() {
        let ck = RIGID_POINTS.map(|j| b[j]).sum::<DVec3>() / n;
        let mut rhs = DVec3::ZERO;
        for j in RIGID_POINTS {
            rhs += (mean[j] - c0).cross(b[j] - ck);
        }
        let omega = a_inv * rhs;
        for (p, q) in b.iter_mut().zip(mean.iter()) {
            *p -= omega.cross(*q - call);
        }
    }
}

/// Component a (0 = S₀) of the shape solution, three rows per component.
fn component(x: &DMatrix<f64>, a: usize) -> Shape {
    let mut s = [DVec3::ZERO; N];
    for (j, p) in s.iter_mut().enumerate() {
        *p = DVec3::new(x[(3 * a, j)], x[(3 * a + 1, j)], x[(3 * a + 2, j)]);
    }
    s
}

/// Frames whose posteriors are computed together, one per SIMD lane.
const LANES: usize = 4;
type Lanes = [f64; LANES];

/// E-step for the block's frames `i0..i0 + LANES` (those below b; the block starts at frame
/// f0): the Gaussian posterior of each frame's coefficients given shape and motion,
/// `(G + σ² I) μ = y` and `Σ = σ² (G + σ² I)⁻¹` (stable as σ² → 0), with
/// `G_kl = s² tr(C_kl (I − n nᵀ))` and `y_k = s Sₖ · e − s² tr(C_0k (I − n nᵀ))`.
fn posterior(st: &mut State, work: &mut Work, f0: usize, i0: usize, b: usize) -> Result<()> {
    let m = st.bases.len();
    let size = m + 1;
    let lane_index: [usize; LANES] = std::array::from_fn(|l| (i0 + l).min(b - 1));
    work.a4.resize(m * m, [0.0; LANES]);
    work.u4.resize(m * m, [0.0; LANES]);
    work.y4.resize(m, [0.0; LANES]);
    work.x4.resize(m, [0.0; LANES]);
    work.cov4.resize(m * (m + 1) / 2, [0.0; LANES]);
    for (l, &i) in lane_index.iter().enumerate() {
        let s = st.scale[f0 + i];
        let s2 = s * s;
        let g = work.gproj.column(i);
        let g = g.as_slice();
        let proj = work.proj.column(i);
        for k in 0..m {
            work.y4[k][l] = s * proj[k] - s2 * g[k + 1];
            // Pairs (k + 1, l + 1), l ≥ k, are contiguous.
            let row = pair(size, k + 1, k + 1);
            for (q, gv) in (k..m).zip(&g[row..row + m - k]) {
                let v = s2 * gv;
                work.a4[k * m + q][l] = v;
                work.a4[q * m + k][l] = v;
            }
            work.a4[k * m + k][l] += st.sigma2;
        }
    }
    solve_spd(
        &mut work.a4,
        &mut work.u4,
        &work.y4,
        &mut work.x4,
        &mut work.cov4,
        st.sigma2,
    )
    .map_err(|l| Error::Numeric {
        stage: "nrsfm robust method",
        msg: format!(
            "frame {}: the coefficient posterior is not positive definite",
            f0 + lane_index[l]
        ),
    })?;
    for (l, i) in (i0..(i0 + LANES).min(b)).enumerate() {
        for (v, x) in col_mut(&mut st.mu, f0 + i).iter_mut().zip(&work.x4) {
            *v = x[l];
        }
        for (v, x) in col_mut(&mut work.covp, i).iter_mut().zip(&work.cov4) {
            *v = x[l];
        }
    }
    Ok(())
}

/// Lane by lane (one system per lane), with `A = L Lᵀ` (Cholesky, in place in `a`, row-major
/// lower triangle; A is symmetric so its layout does not matter): `x = A⁻¹ y` and the upper
/// triangle of `c A⁻¹` packed row by row in `cov`, from `U = L⁻ᵀ` (in `u`: `A⁻¹ = U Uᵀ`).
/// Every inner loop is a contiguous, lane-parallel dot product. Err: the first lane whose A
/// is not positive definite.
fn solve_spd(
    a: &mut [Lanes],
    u: &mut [Lanes],
    y: &[Lanes],
    x: &mut [Lanes],
    cov: &mut [Lanes],
    c: f64,
) -> std::result::Result<(), usize> {
    let m = y.len();
    #[inline(always)]
    fn dot(p: &[Lanes], q: &[Lanes]) -> Lanes {
        let mut acc = [0.0; LANES];
        for (s, t) in p.iter().zip(q) {
            for l in 0..LANES {
                acc[l] += s[l] * t[l];
            }
        }
        acc
    }
    for j in 0..m {
        let (head, tail) = a.split_at_mut((j + 1) * m);
        let rj = &mut head[j * m..];
        let dd = dot(&rj[..j], &rj[..j]);
        let mut dinv = [0.0; LANES];
        for l in 0..LANES {
            let v = rj[j][l] - dd[l];
            // Not positive, or NaN.
            if v.is_nan() || v <= 0.0 {
                return Err(l);
            }
            dinv[l] = 1.0 / v.sqrt();
        }
        // L's diagonal is kept inverted: every later use multiplies rather than divides.
        rj[j] = dinv;
        let rj = &head[j * m..j * m + j];
        for ri in tail.chunks_exact_mut(m) {
            let t = dot(&ri[..j], rj);
            for l in 0..LANES {
                ri[j][l] = (ri[j][l] - t[l]) * dinv[l];
            }
        }
    }
    // U = L⁻ᵀ, row j of U = column j of L⁻¹: u[j][i] = (L⁻¹)_ij for i ≥ j.
    for j in 0..m {
        let uj = &mut u[j * m..(j + 1) * m];
        uj[j] = a[j * m + j];
        for i in j + 1..m {
            let t = dot(&a[i * m + j..i * m + i], &uj[j..i]);
            let dinv = a[i * m + i];
            uj[i] = std::array::from_fn(|l| -t[l] * dinv[l]);
        }
    }
    // z = L⁻¹ y by forward substitution (in x), then x = L⁻ᵀ z = U z.
    for i in 0..m {
        let t = dot(&a[i * m..i * m + i], &x[..i]);
        let dinv = a[i * m + i];
        x[i] = std::array::from_fn(|l| (y[i][l] - t[l]) * dinv[l]);
    }
    for k in 0..m {
        x[k] = dot(&u[k * m + k..(k + 1) * m], &x[k..]);
    }
    // (A⁻¹)_kl = Σ_{i ≥ l} u[k][i] u[l][i] for k ≤ l.
    let mut p = 0;
    for k in 0..m {
        for q in k..m {
            let t = dot(&u[k * m + q..(k + 1) * m], &u[q * m + q..(q + 1) * m]);
            cov[p] = t.map(|t| c * t);
            p += 1;
        }
    }
    Ok(())
}

/// The motion M-step for frame f: its rotation and scale minimising the expected squared
/// residual under the coefficients' posterior; returns that residual.
/// `d` is the frame's expected deformation `Σₖ μₖ Sₖ`, point-major.
fn motion_step(st: &mut State, f: usize, d: &[f64], phi_cov: DMat3) -> f64 {
    let (mut au, mut av) = (DVec3::ZERO, DVec3::ZERO);
    let mut phi = DMat3::ZERO;
    let mut ww = 0.0;
    for (j, (o, q)) in st.obs[f].iter().zip(st.mean.iter()).enumerate() {
        let p = *q + DVec3::new(d[3 * j], d[3 * j + 1], d[3 * j + 2]);
        au += o.x * p;
        av += o.y * p;
        phi += outer(p, p);
        ww += o.length_squared();
    }
    phi += phi_cov;
    let (r, s) = update_motion(st.rot[f], st.scale[f], au, av, phi);
    st.rot[f] = r;
    st.scale[f] = s;
    let (r1, r2) = (r.row(0), r.row(1));
    ww - 2.0 * s * (r1.dot(au) + r2.dot(av)) + s * s * (r1.dot(phi * r1) + r2.dot(phi * r2))
}

/// Rotation and scale minimising the expected residual `‖w‖² − 2 s tr(R₂ A) + s² tr(R₂ Φ R₂ᵀ)`
/// with `A = (au, av)`, `Φ = E[S Sᵀ]`: with `Φ = L Lᵀ` this is `‖s R₂ L − Y‖²`,
/// `Y = Aᵀ L⁻ᵀ`, a 6-residual least squares in (rotation increment, scale), solved by
/// Gauss–Newton from the current values.
fn update_motion(r0: DMat3, s0: f64, au: DVec3, av: DVec3, phi: DMat3) -> (DMat3, f64) {
    let pm = Matrix3::from_fn(|i, j| phi.col(j)[i]);
    let pm = pm + Matrix3::identity() * (1e-12 * pm.trace().max(f64::MIN_POSITIVE));
    let Some(ch) = pm.cholesky() else {
        return (r0, s0);
    };
    let l = ch.l();
    let solve_l = |v: DVec3| -> nalgebra::Vector3<f64> {
        l.solve_lower_triangular(&nalgebra::Vector3::new(v.x, v.y, v.z))
            .unwrap_or_else(nalgebra::Vector3::zeros)
    };
    let y = [solve_l(au), solve_l(av)];
    let lt = l.transpose();
    let mut r = r0;
    let mut s = s0;
    for _ in 0..MOTION_STEPS {
        let rows = [r.row(0), r.row(1)];
        let mut jtj = nalgebra::Matrix4::<f64>::zeros();
        let mut jtr = nalgebra::Vector4::<f64>::zeros();
        for (row, yr) in rows.iter().zip(&y) {
            let rv = nalgebra::Vector3::new(row.x, row.y, row.z);
            let lr = lt * rv; // (R₂ L) row as a column
            let eps = lr * s - yr;
            // d(row)/dω = [row]×, so d(residual)/dω = s Lᵀ [row]×.
            let cross = Matrix3::new(0.0, -row.z, row.y, row.z, 0.0, -row.x, -row.y, row.x, 0.0);
            let jw = lt * cross * s;
            let mut jac = nalgebra::Matrix3x4::<f64>::zeros();
            jac.fixed_view_mut::<3, 3>(0, 0).copy_from(&jw);
            jac.set_column(3, &lr);
            jtj += jac.transpose() * jac;
            jtr += jac.transpose() * eps;
        }
        let Some(step) = jtj.cholesky().map(|c| c.solve(&(-jtr))) else {
            break;
        };
        let omega = DVec3::new(step[0], step[1], step[2]);
        if !omega.is_finite() || !step[3].is_finite() {
            break;
        }
        r *= DMat3::from_quat(DQuat::from_scaled_axis(omega));
        s += step[3];
    }
    // Re-orthonormalise against drift.
    let q = DQuat::from_mat3(&r).normalize();
    (DMat3::from_quat(q), s.abs().max(f64::MIN_POSITIVE))
}
