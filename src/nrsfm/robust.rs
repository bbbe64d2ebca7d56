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

use super::measurement::{right_singular, Measurements};
use super::rigid::{metric_upgrade, nearest_scaled_rotation, orthonormality_residual2};
use super::{Diagnostics, Options, Progress, RawFit};
use crate::error::{Error, Result};
use crate::shape::N_POINTS;
use glam::{DMat3, DQuat, DVec2, DVec3};
use nalgebra::{DMatrix, DVector, Matrix3, SymmetricEigen};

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
    /// Posterior means of the coefficients, per frame.
    mu: Vec<DVector<f64>>,
    /// Posterior covariances, per frame.
    cov: Vec<DMatrix<f64>>,
    sigma2: f64,
    /// Floor of σ² (noise-free data would drive it to 0).
    sigma2_floor: f64,
}

/// Second moments of the shape model: for components a, b (0 = S₀, k = basis k),
/// `C_ab = Σ_j X_a[j] X_b[j]ᵀ`.
struct Moments {
    /// For bases k ≤ l (m x m, upper triangle): `C_kl + C_lk`, or `C_kk` on the diagonal, so
    /// that `Σ_kl Σ_kl C_kl = Σ_{k≤l} Σ_kl sym_kl` for a symmetric Σ.
    sym: Vec<DMat3>,
    /// `[tr C, S00, S11, S22, 2 S01, 2 S02, 2 S12]` with S the symmetric part of C, so that
    /// `tr(C (I − n nᵀ)) = tr C − nᵀ S n` costs seven products.
    packed: Vec<[f64; 7]>,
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
        Moments { packed, sym }
    }

    /// `tr(C_ab (I − n nᵀ))`: the inner product of components a and b seen through a camera
    /// whose viewing direction is n.
    #[inline]
    fn projected(&self, a: usize, b: usize, nn: &[f64; 6]) -> f64 {
        let p = &self.packed[a * self.size + b];
        p[0] - (p[1] * nn[0]
            + p[2] * nn[1]
            + p[3] * nn[2]
            + p[4] * nn[3]
            + p[5] * nn[4]
            + p[6] * nn[5])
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
) -> Result<RawFit> {
    let frames = w.num_frames();
    let obs: Vec<[DVec2; N]> = (0..frames).map(|f| w.frame(f)).collect();
    let mut st = rigid_start(w, obs, diag)?;
    progress(Progress {
        stage: format!(
            "robust: rigid start, orthonormality residual {:.2e}",
            diag.g_fit_residual
        ),
        fraction: 0.05,
    });
    for _ in 0..RIGID_ITERATIONS {
        iterate(&mut st)?;
    }
    diag.rank = 3;
    if m > 0 {
        init_bases(&mut st, m);
    }
    let mut iterations = 0;
    let mut prev = st.sigma2;
    let max_iter = std::env::var("FT_MAXIT").ok().and_then(|v| v.parse().ok()).unwrap_or(opts.max_iterations).max(1);
    if m > 0 {
        for it in 0..max_iter {
            iterations = it + 1;
            iterate(&mut st)?;
            let rel = (prev - st.sigma2).abs() / prev.max(f64::MIN_POSITIVE);
            if std::env::var_os("FT_TRACE").is_some() { eprintln!("it {it} sigma {:.5} rel {:.2e}", st.sigma2.sqrt(), rel); }
            prev = st.sigma2;
            progress(Progress {
                stage: format!(
                    "robust: EM iteration {}, noise {:.3} px",
                    it + 1,
                    st.sigma2.sqrt()
                ),
                fraction: 0.1 + 0.85 * (it + 1) as f64 / max_iter as f64,
            });
            if it >= 2 && (rel < opts.tolerance || st.sigma2 <= st.sigma2_floor * 1.0001) {
                break;
            }
        }
    }
    diag.iterations = iterations + RIGID_ITERATIONS;
    diag.noise_px = st.sigma2.sqrt();
    let mut mean_cov = DMatrix::<f64>::zeros(m, m);
    for c in &st.cov {
        mean_cov += c / frames as f64;
    }
    Ok(RawFit {
        rotations: st.rot,
        scales: st.scale,
        mean: st.mean,
        bases: st.bases,
        coeffs: st.mu.iter().map(|v| v.iter().copied().collect()).collect(),
        coeff_cov: Some(mean_cov),
    })
}

/// Tomasi–Kanade on the leading three singular vectors: rotations, scales and a rigid S₀.
fn rigid_start(w: &Measurements, obs: Vec<[DVec2; N]>, diag: &mut Diagnostics) -> Result<State> {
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
    let mut rot = Vec::with_capacity(frames);
    let mut scale = Vec::with_capacity(frames);
    let mut res2 = 0.0;
    for f in 0..frames {
        let a = DVec3::new(p[(2 * f, 0)], p[(2 * f, 1)], p[(2 * f, 2)]);
        let b = DVec3::new(p[(2 * f + 1, 0)], p[(2 * f + 1, 1)], p[(2 * f + 1, 2)]);
        res2 += orthonormality_residual2(a, b);
        let (r, s) = nearest_scaled_rotation(a, b);
        rot.push(r);
        scale.push(s);
    }
    diag.g_fit_residual = (res2 / frames as f64).sqrt();
    let ginv = up.g.try_inverse().ok_or_else(|| Error::Numeric {
        stage: "nrsfm robust method",
        msg: "the rigid metric upgrade is singular".into(),
    })?;
    let s0 = ginv * v3.transpose(); // 3 x n
    let mut mean = [DVec3::ZERO; N];
    for (j, p) in mean.iter_mut().enumerate() {
        *p = DVec3::new(s0[(0, j)], s0[(1, j)], s0[(2, j)]);
    }
    let total: f64 = obs
        .iter()
        .flat_map(|o| o.iter())
        .map(|p| p.length_squared())
        .sum();
    let mut st = State {
        obs,
        rot,
        scale,
        mean,
        bases: Vec::new(),
        mu: vec![DVector::zeros(0); frames],
        cov: vec![DMatrix::zeros(0, 0); frames],
        sigma2: total / (2 * N * frames) as f64,
        sigma2_floor: 1e-14 * total / (2 * N * frames) as f64,
    };
    normalise_scale(&mut st);
    Ok(st)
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
    let gram = lifted.tr_mul(&lifted) / frames as f64;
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
    st.mu = vec![DVector::zeros(m); frames];
    st.cov = vec![DMatrix::zeros(m, m); frames];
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
fn iterate(st: &mut State) -> Result<()> {
    let frames = st.obs.len();
    let m = st.bases.len();
    let size = m + 1;
    let mom = Moments::new(&st.mean, &st.bases);
    // Accumulators of the shape M-step: Σ_f s² E_f (size²), Σ_f s² E_f[a,b] n nᵀ (size² x 6),
    // and the right-hand sides Σ_f s z̃_a Rᵀ w_j (size x N).
    let mut ebar = DMatrix::<f64>::zeros(size, size);
    let mut enn = vec![[0.0f64; 6]; size * size];
    let mut rhs = vec![DVec3::ZERO; size * N];
    let mut e = [DVec3::ZERO; N];
    let mut sq = 0.0;
    for f in 0..frames {
        // E-step for the frame, then its motion M-step (ECM order: each uses the latest
        // values of the other).
        if m > 0 {
            posterior(st, &mom, f)?;
        }
        sq += motion_step(st, &mom, f);
        let r = st.rot[f];
        let (r1, r2, n) = (r.row(0), r.row(1), r.row(2));
        let nn = nn_of(n);
        let s = st.scale[f];
        for (ej, o) in e.iter_mut().zip(st.obs[f].iter()) {
            *ej = o.x * r1 + o.y * r2;
        }
        // Shape M-step accumulators with z̃ = (1, μ) and E[z̃ z̃ᵀ] = z̃ z̃ᵀ + diag(0, Σ).
        let z = |a: usize| if a == 0 { 1.0 } else { st.mu[f][a - 1] };
        for a in 0..size {
            let za = z(a);
            for b in a..size {
                let mut eab = za * z(b);
                if a > 0 {
                    eab += st.cov[f][(a - 1, b - 1)];
                }
                let wgt = s * s * eab;
                ebar[(a, b)] += wgt;
                let acc = &mut enn[a * size + b];
                for (t, v) in acc.iter_mut().zip(nn.iter()) {
                    *t += wgt * v;
                }
            }
            let c = s * za;
            let row = &mut rhs[a * N..(a + 1) * N];
            for j in 0..N {
                row[j] += c * e[j];
            }
        }
    }
    st.sigma2 = (sq / (2 * N * frames) as f64).max(st.sigma2_floor);
    if !st.sigma2.is_finite() {
        return Err(Error::Numeric {
            stage: "nrsfm robust method",
            msg: "EM diverged (non-finite noise variance)".into(),
        });
    }
    // Shape M-step: (Σ_f s² E_f ⊗ (I − n nᵀ)) x_j = Σ_f s z̃ ⊗ Rᵀ w_j, the same matrix for all j.
    let dim = 3 * size;
    let mut big = DMatrix::<f64>::zeros(dim, dim);
    for a in 0..size {
        for b in a..size {
            let p = &enn[a * size + b];
            let nnt = [[p[0], p[3], p[4]], [p[3], p[1], p[5]], [p[4], p[5], p[2]]];
            for c in 0..3 {
                for d in 0..3 {
                    let v = if c == d { ebar[(a, b)] } else { 0.0 } - nnt[c][d];
                    big[(3 * a + c, 3 * b + d)] = v;
                    big[(3 * b + d, 3 * a + c)] = v;
                }
            }
        }
    }
    let ridge = 1e-10 * big.trace() / dim as f64;
    let kappa: f64 = std::env::var("FT_KAPPA").ok().and_then(|v| v.parse().ok()).unwrap_or(0.0);
    let bridge = kappa * big.trace() / dim as f64;
    for d in 0..dim {
        big[(d, d)] += ridge + if d >= 3 { bridge } else { 0.0 };
    }
    let ch = big.cholesky().ok_or_else(|| Error::Numeric {
        stage: "nrsfm robust method",
        msg: "the shape update is singular (too few distinct views?)".into(),
    })?;
    let mut b = DMatrix::<f64>::zeros(dim, N);
    for a in 0..size {
        for j in 0..N {
            let v = rhs[a * N + j];
            b[(3 * a, j)] = v.x;
            b[(3 * a + 1, j)] = v.y;
            b[(3 * a + 2, j)] = v.z;
        }
    }
    let x = ch.solve(&b);
    st.mean = component(&x, 0);
    st.bases = (1..size).map(|a| component(&x, a)).collect();
    if std::env::var_os("FT_NO_RIGID_GAUGE").is_none() { remove_rigid_rotation(&st.mean, &mut st.bases); }
    normalise_scale(st);
    Ok(())
}

/// The points whose shape defines the head's rotation: brows, nose and eyes (17-47). The
/// deformations are kept free of any rotation of these points, so that an expression (a jaw
/// opening, a smile) does not turn the head: a basis `ω × S₀` and a small turn of the camera
/// give the same images, and the likelihood cannot tell them apart.
const RIGID_POINTS: std::ops::Range<usize> = 17..48;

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

/// E-step for frame f: the Gaussian posterior of its coefficients given shape and motion.
fn posterior(st: &mut State, mom: &Moments, f: usize) -> Result<()> {
    let m = st.bases.len();
    let r = st.rot[f];
    let (r1, r2, n) = (r.row(0), r.row(1), r.row(2));
    let nn = nn_of(n);
    let s = st.scale[f];
    let mut a = DMatrix::<f64>::zeros(m, m);
    let mut y = DVector::<f64>::zeros(m);
    let mut e = [DVec3::ZERO; N];
    for (ej, o) in e.iter_mut().zip(st.obs[f].iter()) {
        *ej = o.x * r1 + o.y * r2;
    }
    for k in 0..m {
        let b = &st.bases[k];
        let mut dot = 0.0;
        for j in 0..N {
            dot += b[j].dot(e[j]);
        }
        y[k] = s * dot - s * s * mom.projected(0, k + 1, &nn);
        for l in k..m {
            let g = s * s * mom.projected(k + 1, l + 1, &nn);
            a[(k, l)] = g;
            a[(l, k)] = g;
        }
        a[(k, k)] += st.sigma2;
    }
    // (G + σ² I) μ = y and Σ = σ² (G + σ² I)⁻¹: stable as σ² → 0.
    if !solve_spd(&mut a, &mut y, &mut st.mu[f], &mut st.cov[f], st.sigma2) {
        return Err(Error::Numeric {
            stage: "nrsfm robust method",
            msg: format!("frame {f}: the coefficient posterior is not positive definite"),
        });
    }
    Ok(())
}

/// With `A = L Lᵀ` (Cholesky, in place in `a`, lower triangle): `x = A⁻¹ y` and
/// `inv = c A⁻¹`, from `L⁻¹` (`A⁻¹ = L⁻ᵀ L⁻¹`). Uses `y` as scratch. False if A is not
/// positive definite.
fn solve_spd(
    a: &mut DMatrix<f64>,
    y: &mut DVector<f64>,
    x: &mut DVector<f64>,
    inv: &mut DMatrix<f64>,
    c: f64,
) -> bool {
    let m = a.nrows();
    for j in 0..m {
        let mut d = a[(j, j)];
        for k in 0..j {
            d -= a[(j, k)] * a[(j, k)];
        }
        if !(d > 0.0) {
            return false;
        }
        let d = d.sqrt();
        a[(j, j)] = d;
        for i in j + 1..m {
            let mut v = a[(i, j)];
            for k in 0..j {
                v -= a[(i, k)] * a[(j, k)];
            }
            a[(i, j)] = v / d;
        }
    }
    // L⁻¹ into the upper triangle of `inv` transposed: li(i, j) = inv[(j, i)] for i ≥ j.
    for j in 0..m {
        inv[(j, j)] = 1.0 / a[(j, j)];
        for i in j + 1..m {
            let mut v = 0.0;
            for k in j..i {
                v += a[(i, k)] * inv[(j, k)];
            }
            inv[(j, i)] = -v / a[(i, i)];
        }
    }
    // x = L⁻ᵀ (L⁻¹ y).
    for i in (0..m).rev() {
        let mut v = 0.0;
        for k in 0..=i {
            v += inv[(k, i)] * y[k];
        }
        y[i] = v;
    }
    for k in 0..m {
        let mut v = 0.0;
        for i in k..m {
            v += inv[(k, i)] * y[i];
        }
        x[k] = v;
    }
    // (A⁻¹)_kl = Σ_{i ≥ max(k, l)} li(i, k) li(i, l), into `a` (L is no longer needed), then
    // mirrored into `inv`.
    for k in 0..m {
        for l in 0..=k {
            let mut v = 0.0;
            for i in k..m {
                v += inv[(l, i)] * inv[(k, i)];
            }
            a[(k, l)] = c * v;
        }
    }
    for k in 0..m {
        for l in 0..=k {
            let v = a[(k, l)];
            inv[(k, l)] = v;
            inv[(l, k)] = v;
        }
    }
    true
}

/// The motion M-step for frame f: its rotation and scale minimising the expected squared
/// residual under the coefficients' posterior; returns that residual.
fn motion_step(st: &mut State, mom: &Moments, f: usize) -> f64 {
    let m = st.bases.len();
    let mut sh = st.mean;
    for (k, bk) in st.bases.iter().enumerate() {
        let zk = st.mu[f][k];
        for j in 0..N {
            sh[j] += zk * bk[j];
        }
    }
    let (mut au, mut av) = (DVec3::ZERO, DVec3::ZERO);
    let mut phi = DMat3::ZERO;
    let mut ww = 0.0;
    for (o, p) in st.obs[f].iter().zip(sh.iter()) {
        au += o.x * *p;
        av += o.y * *p;
        phi += outer(*p, *p);
        ww += o.length_squared();
    }
    let cov = &st.cov[f];
    for k in 0..m {
        for l in k..m {
            phi += mom.sym[k * m + l] * cov[(k, l)];
        }
    }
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
