//! The paper's method (§1.2, after Bregler et al. 2000 and Brand 2001): rank-3(m+1) SVD of W,
//! then the corrective matrix G from the rotation constraints by least squares, then
//! `M = M̃ G`, `B = G⁻¹ B̃`.
//!
//! The paper leaves open how G is found from `|i|² = |j|²`, `i·j = 0` alone. Both readings
//! here ([`PaperCompletion`]) begin with the rotation triple g, G's first three columns
//! (3(m+1) x 3), minimising the constraint residuals over all frames (Levenberg–Marquardt from a
//! Tomasi–Kanade start on the leading three singular vectors); it gives each frame's R_f and
//! scale s_f. G's other 3m columns carry the shapes, and the constraint on them is that every
//! 2 x 3 block of a frame's rows of M̃G is a multiple of R_f (eq. 8). The readings differ in
//! how that homogeneous least-squares problem is normalised:
//! - [`PaperCompletion::RotationsFirst`] (the default; rotations first, then the shapes given
//!   them, as in Akhter et al. 2009, "In defense of orthonormality constraints", and Dai, Li &
//!   He 2012, "A simple prior-free method"): it solves for what G determines, the per-frame
//!   coefficient series c (blocks `c_f R_f`) measured by their own size, then the shapes
//!   `B = G⁻¹ B̃` in W's row space by least squares ([`rotations_first`]);
//! - [`PaperCompletion::NullSpace`]: each triple h as a null vector of "M̃_f h is a multiple of
//!   R_f for every f" measured by h's length (m + 1 of them when G is determined). With noise
//!   the smallest residuals then belong to h along W's weakest singular directions, whose
//!   M̃ h is short whatever its direction: G scales noise up into the shapes (on franck's
//!   track a basis of 10⁵ cm², reprojection RMS 165 px).
//!
//! Where it cannot work (the rank of W below 3(m + 1), no triple near rotations, fewer head
//! poses than the rank) it says so in an error; where it works badly (a G-fit residual well
//! above the noise, no clear null space, a singular G, a degenerate S₀ or basis) the numbers
//! and notes in [`super::Diagnostics`] do.

use super::measurement::{right_singular, Measurements};
use super::rigid::{frame_motions, metric_upgrade};
use super::{CancelFlag, Diagnostics, Options, PaperCompletion, Progress, RawFit};
use crate::error::{Error, Result};
use crate::shape::N_POINTS;
use glam::{DMat3, DVec3};
use nalgebra::{DMatrix, DVector, Matrix3, SymmetricEigen};

pub(super) fn factorize(
    w: &Measurements,
    m: usize,
    opts: &Options,
    diag: &mut Diagnostics,
    progress: &mut dyn FnMut(Progress),
) -> Result<RawFit> {
    let frames = w.num_frames();
    let k = 3 * (m + 1);
    diag.rank = k;
    let (sigma, v) = right_singular(&w.w);
    let s1 = sigma[0];
    if !(sigma.len() >= k && sigma[k - 1] > 1e-7 * s1) {
        return Err(Error::Numeric {
            stage: "nrsfm paper method",
            msg: format!(
                "W has rank below 3(m+1) = {k}: singular value {k} is {:.3e} of the largest \
                 (the data holds fewer than {m} independent deformations; use fewer bases)",
                sigma.get(k - 1).copied().unwrap_or(0.0) / s1.max(f64::MIN_POSITIVE)
            ),
        });
    }
    // W ≈ M̃ B̃ with M̃ = U_k Σ_k^(1/2) = W V_k Σ_k^(-1/2) and B̃ = Σ_k^(1/2) V_kᵀ.
    let vk = v.columns(0, k).into_owned();
    let mut mt = &w.w * &vk;
    let mut bt = vk.transpose();
    for (c, sv) in sigma.iter().take(k).enumerate() {
        let sq = sv.sqrt();
        mt.column_mut(c).scale_mut(1.0 / sq);
        bt.row_mut(c).scale_mut(sq);
    }
    progress(Progress {
        stage: format!("paper: rank-{k} factorisation"),
        fraction: 0.1,
    });

    // 1. The rotation triple. Start: Tomasi–Kanade on the leading three columns, where the
    //    rigid part of a face lives.
    let up = metric_upgrade(&mt.columns(0, 3).into_owned())?;
    diag.q_clipped = up.clipped;
    let mut g = DMatrix::<f64>::zeros(k, 3);
    g.view_mut((0, 0), (3, 3)).copy_from(&up.g);
    let g = fit_rotation_triple(
        &mt,
        g,
        opts.max_iterations.max(20),
        &opts.cancel,
        diag,
        progress,
    )?;

    // Rotations and scales of the frames.
    let p = &mt * &g; // 2F x 3
    let (rotations, scales, residual) = frame_motions(&p, frames);
    diag.g_fit_residual = residual;
    progress(Progress {
        stage: format!("paper: G fit residual {:.2e}", diag.g_fit_residual),
        fraction: 0.3,
    });
    // No G makes the frames' rows rotations: the triple is not determined (too few different
    // head poses for the rank, or no face), and whatever it gave would be no face.
    if residual > ROTATION_RESIDUAL_LIMIT {
        return Err(Error::Numeric {
            stage: "nrsfm paper method",
            msg: format!(
                "the rotation constraints have no solution: the frames' camera rows are far \
                 from rotations (G-fit residual {residual:.2}, above {ROTATION_RESIDUAL_LIMIT}); \
                 the track shows too few different head poses for rank 3(m+1) = {k}"
            ),
        });
    }
    let poses = distinct_poses(&rotations);
    if poses < k {
        return Err(Error::Numeric {
            stage: "nrsfm paper method",
            msg: format!(
                "the frames show only {poses} different head poses (rotations {POSE_STEP_DEG}° \
                 apart), fewer than the rank 3(m+1) = {k}: too few different head poses to \
                 separate {m} bases (use fewer bases, or a track with more head motion)"
            ),
        });
    }
    let triple = Triple {
        g,
        rotations,
        scales,
    };
    match opts.paper_completion {
        PaperCompletion::RotationsFirst => {
            // M̃ Σ^(1/2) = W V_k: W in the row space's coordinates.
            let mut y = mt;
            for (c, sv) in sigma.iter().take(k).enumerate() {
                y.column_mut(c).scale_mut(sv.sqrt());
            }
            rotations_first(&y, &vk, &sigma[..k], triple, m, opts, diag, progress)
        }
        PaperCompletion::NullSpace => null_space(w, &mt, &bt, triple, m, diag),
    }
}

/// The G-fit residual above which the rotation triple is rejected: a real track's is about
/// 0.01 (franck: 0.013), frames showing two or three head poses with changing expressions
/// give 0.7–1.
const ROTATION_RESIDUAL_LIMIT: f64 = 0.3;

/// Two frames' rotations less than this apart count as one head pose: at σ = 0.5 px the triple's
/// rotations of repeated views mostly stay within it, while a real track holds many more poses
/// than any rank (franck's first 340 frames: 172).
const POSE_STEP_DEG: f64 = 1.0;

/// How many of `rotations` are at least [`POSE_STEP_DEG`] from every one counted before them.
fn distinct_poses(rotations: &[DMat3]) -> usize {
    // cos θ = (tr(QᵀR) − 1) / 2, and tr(QᵀR) is the entries' dot product.
    let limit = 1.0 + 2.0 * POSE_STEP_DEG.to_radians().cos();
    let mut poses: Vec<&DMat3> = Vec::new();
    for r in rotations {
        let trace = |q: &DMat3| (0..3).map(|c| q.col(c).dot(r.col(c))).sum::<f64>();
        if poses.iter().all(|q| trace(q) < limit) {
            poses.push(r);
        }
    }
    poses.len()
}

/// What the rotation triple gives: g (3(m+1) x 3), and per frame R_f and s_f.
struct Triple {
    g: DMatrix<f64>,
    rotations: Vec<DMat3>,
    scales: Vec<f64>,
}

/// [`PaperCompletion::NullSpace`]: the other triples of G from the null space of the block
/// constraints, then `B = G⁻¹ B̃`.
fn null_space(
    w: &Measurements,
    mt: &DMatrix<f64>,
    bt: &DMatrix<f64>,
    triple: Triple,
    m: usize,
    diag: &mut Diagnostics,
) -> Result<RawFit> {
    let Triple {
        g,
        mut rotations,
        mut scales,
    } = triple;
    let frames = w.num_frames();
    let k = 3 * (m + 1);
    // The other triples: h with M̃_f h ∝ R_f for all f. With X = M̃_f h (2 x 3), the residual
    // X − R_f ⟨X, R_f⟩/2 is linear in h; its normal matrix is
    // N = Σ_f (M̃_fᵀ M̃_f ⊗ I₃) − ½ Σ_f u_f u_fᵀ, u_f = vec(M̃_fᵀ R_f).
    let dim = 3 * k;
    let mtm = mt.tr_mul(mt);
    let mut n = DMatrix::<f64>::zeros(dim, dim);
    for i in 0..k {
        for j in 0..k {
            for c in 0..3 {
                n[(3 * i + c, 3 * j + c)] = mtm[(i, j)];
            }
        }
    }
    let mut u = DMatrix::<f64>::zeros(frames, dim);
    for f in 0..frames {
        let (r1, r2) = (rotations[f].row(0), rotations[f].row(1));
        for i in 0..k {
            let (a, b) = (mt[(2 * f, i)], mt[(2 * f + 1, i)]);
            for c in 0..3 {
                u[(f, 3 * i + c)] = a * r1[c] + b * r2[c];
            }
        }
    }
    n -= u.tr_mul(&u) * 0.5;
    let eig = SymmetricEigen::new(n);
    let mut order: Vec<usize> = (0..dim).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let largest = eig.eigenvalues[order[dim - 1]].abs().max(f64::MIN_POSITIVE);
    diag.completion_eigenvalues = order
        .iter()
        .take((m + 2).min(dim))
        .map(|&i| eig.eigenvalues[i] / largest)
        .collect();
    // The null space (m + 1 vectors), with g's direction first.
    let mut e = DMatrix::<f64>::zeros(dim, m + 1);
    for (c, &i) in order.iter().take(m + 1).enumerate() {
        e.set_column(c, &eig.eigenvectors.column(i));
    }
    let gvec = DVector::from_iterator(
        dim,
        (0..k)
            .flat_map(|i| (0..3).map(move |c| (i, c)))
            .map(|(i, c)| g[(i, c)]),
    );
    let coef = e.tr_mul(&gvec);
    let in_span = coef.norm() / gvec.norm().max(f64::MIN_POSITIVE);
    if in_span < 0.9 {
        diag.notes.push(format!(
            "paper: the rotation triple lies only {:.0}% in the completion null space",
            100.0 * in_span
        ));
    }
    let chat = coef.normalize();
    let proj = DMatrix::<f64>::identity(m + 1, m + 1) - &chat * chat.transpose();
    let pe = SymmetricEigen::new(proj);
    let mut porder: Vec<usize> = (0..m + 1).collect();
    porder.sort_by(|&a, &b| pe.eigenvalues[b].total_cmp(&pe.eigenvalues[a]));
    let mut gfull = DMatrix::<f64>::zeros(k, k);
    for i in 0..k {
        for c in 0..3 {
            gfull[(i, c)] = g[(i, c)];
        }
    }
    for t in 0..m {
        let h = &e * pe.eigenvectors.column(porder[t]);
        for i in 0..k {
            for c in 0..3 {
                gfull[(i, 3 * (t + 1) + c)] = h[3 * i + c];
            }
        }
    }
    let sv = gfull.clone().singular_values();
    let cond = sv.max() / sv.min().max(f64::MIN_POSITIVE);
    diag.g_condition = cond;
    if cond.is_nan() || cond >= 1e12 {
        return Err(Error::Numeric {
            stage: "nrsfm paper method",
            msg: format!("the corrective matrix G is singular (condition number {cond:.2e})"),
        });
    }
    let ginv = gfull.clone().try_inverse().ok_or_else(|| Error::Numeric {
        stage: "nrsfm paper method",
        msg: "the corrective matrix G is not invertible".into(),
    })?;
    let b = &ginv * bt; // k x n: S₀ then the bases, three rows each
    let mfull = mt * &gfull; // 2F x k
    let triple = |t: usize| -> [DVec3; N_POINTS] {
        let mut s = [DVec3::ZERO; N_POINTS];
        for (j, p) in s.iter_mut().enumerate() {
            *p = DVec3::new(b[(3 * t, j)], b[(3 * t + 1, j)], b[(3 * t + 2, j)]);
        }
        s
    };
    let mean = triple(0);
    let bases: Vec<_> = (1..=m).map(triple).collect();
    // c_tf = ⟨M̃_f h_t, R_f⟩ / 2; the coefficient of basis t is c_tf / c_0f (c_0f = s_f).
    let mut coeffs = Vec::with_capacity(frames);
    for f in 0..frames {
        let (r1, r2) = (rotations[f].row(0), rotations[f].row(1));
        let c = |t: usize| -> f64 {
            let a = DVec3::new(
                mfull[(2 * f, 3 * t)],
                mfull[(2 * f, 3 * t + 1)],
                mfull[(2 * f, 3 * t + 2)],
            );
            let bb = DVec3::new(
                mfull[(2 * f + 1, 3 * t)],
                mfull[(2 * f + 1, 3 * t + 1)],
                mfull[(2 * f + 1, 3 * t + 2)],
            );
            0.5 * (a.dot(r1) + bb.dot(r2))
        };
        let c0 = c(0);
        scales[f] = c0;
        coeffs.push((1..=m).map(|t| c(t) / c0).collect::<Vec<f64>>());
    }
    if let Some(f) = scales.iter().position(|s| s.is_nan() || s.abs() <= 1e-12) {
        return Err(Error::Numeric {
            stage: "nrsfm paper method",
            msg: format!("frame {}: the recovered scale is zero", w.frames[f]),
        });
    }
    // A negative c0 means the triple's rotation was the opposite one; fold the sign into R.
    for f in 0..frames {
        if scales[f] < 0.0 {
            scales[f] = -scales[f];
            let r = rotations[f];
            rotations[f] = super::rigid::rotation_from_rows(-r.row(0), -r.row(1));
        }
    }
    Ok(RawFit {
        rotations,
        scales,
        mean,
        bases,
        coeffs,
        coeff_cov: None,
    })
}

/// [`PaperCompletion::RotationsFirst`]: with the frames' rotations from the triple, the
/// coefficient series from the block structure of M, then the shapes by least squares in W's
/// row space. `y` is W in the row space's coordinates (2F x K, K = 3(m+1)), `vk` their axes
/// (68 x K) and `sigma` the K singular values.
///
/// Frame f's shape there is `X_f = Σₜ cₜᶠ Pₜ` (each Pₜ 3 x K; c₀ᶠ = s_f, so P₀ is S₀), seen as
/// `Y_f = R_f X_f`. Each step is a linear least-squares problem with one answer:
/// 1. the m + 1 series c (one number per frame) whose blocks `[c_f R_f]` lie closest to W's
///    column space, relative to their own size: the eigenvectors of largest eigenvalue of the
///    3K x 3K matrix `Σ_f vec(U_fᵀ R_f) vec(U_fᵀ R_f)ᵀ` (U_f frame f's rows of W's left
///    singular vectors). This is the null-space reading's constraint measured by the blocks'
///    size rather than by h's, and the eigenvalues are reported the same way;
/// 2. the shapes for the span of those series;
/// 3. each frame's coefficients for those shapes, from the frame's own points (step 1's
///    series carry the column space's noise in every frame), and the shapes again for them.
///
/// Alternating further is not done: the joint least squares has no optimum that is a face.
/// The fit keeps improving by ever smaller amounts as a basis turns into pure depth along the
/// mean viewing direction with a vanishing coefficient (it mimics turns the fixed rotations
/// miss): franck's frames 1,000–4,997 at m = 20, S1 grows from 3 to 68 cm² (rank 1 in 3D)
/// over 900 alternations while the RMS falls from 0.450 to 0.445 px; ICT (F = 300, m = 10,
/// σ = 0.5 px), e3D rises from 0.05 to 0.17.
#[allow(clippy::too_many_arguments)]
fn rotations_first(
    y: &DMatrix<f64>,
    vk: &DMatrix<f64>,
    sigma: &[f64],
    triple: Triple,
    m: usize,
    opts: &Options,
    diag: &mut Diagnostics,
    progress: &mut dyn FnMut(Progress),
) -> Result<RawFit> {
    let Triple {
        rotations, scales, ..
    } = triple;
    let frames = rotations.len();
    let k = y.ncols();
    // Row f: L_f = R_fᵀ Y_f by rows (axis a, coordinate j at a·K + j).
    let mut lifted = DMatrix::<f64>::zeros(frames, 3 * k);
    for (f, r) in rotations.iter().enumerate() {
        for j in 0..k {
            let l = y[(2 * f, j)] * r.row(0) + y[(2 * f + 1, j)] * r.row(1);
            for a in 0..3 {
                lifted[(f, a * k + j)] = l[a];
            }
        }
    }
    // 1. The series. Row f of `unit` is vec(U_fᵀ R_f) (U = Y Σ⁻¹); ‖[c_f R_f]‖² = 2 ‖c‖².
    let mut unit = lifted.clone();
    for a in 0..3 {
        for (j, sv) in sigma.iter().enumerate() {
            unit.column_mut(a * k + j).unscale_mut(*sv);
        }
    }
    let (values, vectors) = descending(unit.tr_mul(&unit));
    diag.completion_eigenvalues = values
        .iter()
        .take((m + 2).min(3 * k))
        .map(|v| 1.0 - v / 2.0)
        .collect();
    let series = &unit * vectors.columns(0, m + 1);
    // S₀'s coefficient is the frame's scale: s first, then the m directions of the series'
    // span farthest from it.
    let s = DVector::from_column_slice(&scales);
    let s_hat = s.normalize();
    let across = &series - &s_hat * (s_hat.transpose() * &series);
    let (_, turn) = descending(across.tr_mul(&across));
    let mut c = DMatrix::<f64>::zeros(frames, m + 1);
    c.set_column(0, &s);
    for t in 0..m {
        let v = &across * turn.column(t);
        let norm = v.norm().max(f64::MIN_POSITIVE);
        c.set_column(t + 1, &(v * (s.norm() / norm)));
    }
    let sys = Lifted {
        views: rotations.iter().map(|r| r.row(2)).collect(),
        data: y.norm_squared(),
        lifted,
        k,
    };
    let report = |stage: &str, cost: f64, fraction: f64| Progress {
        stage: format!(
            "paper: {stage}, row-space RMS {:.3} px",
            (cost.max(0.0) / (frames * N_POINTS) as f64).sqrt()
        ),
        fraction,
    };
    // 2.
    let (mut shapes, cost) = sys.shapes(&c)?;
    progress(report("shapes for the coefficient series", cost, 0.6));
    // 3.
    if m > 0 {
        opts.cancel.check()?;
        let cost;
        (shapes, cost) = sys.shapes(&sys.coefficients(&shapes, &scales))?;
        progress(report("shapes for the frames' coefficients", cost, 0.9));
    }
    // G = Σ^(1/2) X⁻¹ for the shapes X (K x K, rows: shape t's axis a), as B = X V_kᵀ = G⁻¹ B̃.
    let mut ginv = DMatrix::<f64>::zeros(k, k);
    for t in 0..=m {
        for a in 0..3 {
            for j in 0..k {
                ginv[(3 * t + a, j)] = shapes[(t, a * k + j)] / sigma[j].sqrt();
            }
        }
    }
    let sv = ginv.singular_values();
    diag.g_condition = sv.max() / sv.min().max(f64::MIN_POSITIVE);
    let c = sys.coefficients(&shapes, &scales);
    let shape = |t: usize| -> [DVec3; N_POINTS] {
        let mut s = [DVec3::ZERO; N_POINTS];
        for (j, p) in s.iter_mut().enumerate() {
            for i in 0..k {
                let v = vk[(j, i)];
                *p += v * DVec3::new(shapes[(t, i)], shapes[(t, k + i)], shapes[(t, 2 * k + i)]);
            }
        }
        s
    };
    Ok(RawFit {
        mean: shape(0),
        bases: (1..=m).map(shape).collect(),
        coeffs: (0..frames)
            .map(|f| (1..=m).map(|t| c[(f, t)] / scales[f]).collect())
            .collect(),
        rotations,
        scales,
        coeff_cov: None,
    })
}

/// The eigenvalues of a symmetric matrix, largest first, and their eigenvectors (columns).
fn descending(a: DMatrix<f64>) -> (Vec<f64>, DMatrix<f64>) {
    let eig = SymmetricEigen::new(a);
    let mut order: Vec<usize> = (0..eig.eigenvalues.len()).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let mut vectors = DMatrix::<f64>::zeros(order.len(), order.len());
    for (c, &i) in order.iter().enumerate() {
        vectors.set_column(c, &eig.eigenvectors.column(i));
    }
    (order.iter().map(|&i| eig.eigenvalues[i]).collect(), vectors)
}

/// The data of [`rotations_first`], the rotations fixed.
struct Lifted {
    /// F x 3K: row f is L_f.
    lifted: DMatrix<f64>,
    /// Each frame's viewing direction n_f (its rotation's third row).
    views: Vec<DVec3>,
    /// ‖Y‖².
    data: f64,
    k: usize,
}

impl Lifted {
    /// The shapes (rows P₀..P_m, each 3K) of least error for the per-frame coefficients
    /// `c` (F x (m+1), row f `s_f (1, p_f)`), and that error. All K columns of the shapes share
    /// one normal matrix, `Σ_f c_f c_fᵀ ⊗ (I − n_f n_fᵀ)`.
    fn shapes(&self, c: &DMatrix<f64>) -> Result<(DMatrix<f64>, f64)> {
        let (frames, size, k) = (c.nrows(), c.ncols(), self.k);
        let dim = 3 * size;
        let ctc = c.tr_mul(c);
        let mut u = DMatrix::<f64>::zeros(frames, dim);
        for f in 0..frames {
            let n = self.views[f];
            for t in 0..size {
                for a in 0..3 {
                    u[(f, 3 * t + a)] = c[(f, t)] * n[a];
                }
            }
        }
        let mut normal = -u.tr_mul(&u);
        for t in 0..size {
            for q in 0..size {
                for a in 0..3 {
                    normal[(3 * t + a, 3 * q + a)] += ctc[(t, q)];
                }
            }
        }
        let rhs_flat = c.tr_mul(&self.lifted); // size x 3K
        let mut rhs = DMatrix::<f64>::zeros(dim, k);
        for t in 0..size {
            for a in 0..3 {
                for j in 0..k {
                    rhs[(3 * t + a, j)] = rhs_flat[(t, a * k + j)];
                }
            }
        }
        let eig = SymmetricEigen::new(normal.clone());
        let (lo, hi) = (eig.eigenvalues.min(), eig.eigenvalues.max());
        if lo.is_nan() || lo <= 1e-10 * hi {
            return Err(Error::Numeric {
                stage: "nrsfm paper method",
                msg: format!(
                    "the frames' rotations do not fix the depth of the shapes (condition \
                     number {:.1e}): the track shows too few different head poses",
                    hi / lo.max(f64::MIN_POSITIVE)
                ),
            });
        }
        let x = normal
            .cholesky()
            .map(|ch| ch.solve(&rhs))
            .ok_or_else(|| Error::Numeric {
                stage: "nrsfm paper method",
                msg: "the shapes' normal matrix is not positive definite".into(),
            })?;
        let cost = self.data - x.dot(&rhs);
        let mut shapes = DMatrix::<f64>::zeros(size, 3 * k);
        for t in 0..size {
            for a in 0..3 {
                for j in 0..k {
                    shapes[(t, a * k + j)] = x[(3 * t + a, j)];
                }
            }
        }
        Ok((shapes, cost))
    }

    /// Each frame's coefficients of least error for the shapes (rows P₀..P_m), S₀'s held at
    /// the frame's scale: F x (m+1), row f `s_f (1, p_f)`.
    fn coefficients(&self, shapes: &DMatrix<f64>, scales: &[f64]) -> DMatrix<f64> {
        let (size, k) = (shapes.nrows(), self.k);
        let m = size - 1;
        // Moments `Pₜ Pᵤᵀ`: ⟨R Pₜ, R Pᵤ⟩ = tr(Pₜ Pᵤᵀ) − nᵀ Pₜ Pᵤᵀ n.
        let mut moments = vec![Matrix3::<f64>::zeros(); size * size];
        for t in 0..size {
            for q in t..size {
                let mut mom = Matrix3::<f64>::zeros();
                for a in 0..3 {
                    for b in 0..3 {
                        mom[(a, b)] = (0..k)
                            .map(|j| shapes[(t, a * k + j)] * shapes[(q, b * k + j)])
                            .sum();
                    }
                }
                moments[t * size + q] = mom;
                moments[q * size + t] = mom.transpose();
            }
        }
        let seen = shapes.transpose();
        let lp = &self.lifted * &seen; // F x size: ⟨L_f, Pₜ⟩
        let mut c = DMatrix::<f64>::zeros(lp.nrows(), size);
        let mut g = DMatrix::<f64>::zeros(m, m);
        let mut b = DVector::<f64>::zeros(m);
        for (f, &s) in scales.iter().enumerate() {
            let n = self.views[f];
            let n = nalgebra::Vector3::new(n.x, n.y, n.z);
            let inner = |t: usize, q: usize| {
                let mom = &moments[t * size + q];
                mom.trace() - n.dot(&(mom * n))
            };
            for t in 0..m {
                for q in t..m {
                    let v = s * s * inner(t + 1, q + 1);
                    g[(t, q)] = v;
                    g[(q, t)] = v;
                }
                b[t] = s * lp[(f, t + 1)] - s * s * inner(t + 1, 0);
            }
            // A basis the frame's camera cannot see (all depth) gets no coefficient.
            let ridge = 1e-12 * g.trace().max(f64::MIN_POSITIVE);
            for t in 0..m {
                g[(t, t)] += ridge;
            }
            c[(f, 0)] = s;
            if let Some(ch) = g.clone().cholesky() {
                let p = ch.solve(&b);
                for t in 0..m {
                    c[(f, t + 1)] = s * p[t];
                }
            }
        }
        c
    }
}

/// Levenberg–Marquardt on the rotation triple g (k x 3): residuals `|a g|² − |b g|²` and
/// `2 (a g)·(b g)` for each frame's rows a, b of M̃, plus one that holds the mean squared row
/// length at 1 (the constraints are homogeneous).
fn fit_rotation_triple(
    mt: &DMatrix<f64>,
    g0: DMatrix<f64>,
    max_iter: usize,
    cancel: &CancelFlag,
    diag: &mut Diagnostics,
    progress: &mut dyn FnMut(Progress),
) -> Result<DMatrix<f64>> {
    let frames = mt.nrows() / 2;
    let k = mt.ncols();
    let dim = 3 * k;
    let norm_weight = (frames as f64).sqrt();
    // Scale the start so that the mean squared row length is 1.
    let mean_len = |g: &DMatrix<f64>| -> f64 {
        let p = mt * g;
        p.norm_squared() / (2 * frames) as f64
    };
    let mut g = g0;
    let l0 = mean_len(&g);
    if !(l0 > 0.0 && l0.is_finite()) {
        return Err(Error::Numeric {
            stage: "nrsfm paper method",
            msg: "the rigid start of G is degenerate".into(),
        });
    }
    g.scale_mut(1.0 / l0.sqrt());
    let eval = |g: &DMatrix<f64>, jac: bool| -> (DVector<f64>, Option<DMatrix<f64>>) {
        let p = mt * g;
        let mut r = DVector::<f64>::zeros(2 * frames + 1);
        let mut j = if jac {
            Some(DMatrix::<f64>::zeros(2 * frames + 1, dim))
        } else {
            None
        };
        let mut len = 0.0;
        for f in 0..frames {
            let a = DVec3::new(p[(2 * f, 0)], p[(2 * f, 1)], p[(2 * f, 2)]);
            let b = DVec3::new(p[(2 * f + 1, 0)], p[(2 * f + 1, 1)], p[(2 * f + 1, 2)]);
            r[2 * f] = a.dot(a) - b.dot(b);
            r[2 * f + 1] = 2.0 * a.dot(b);
            len += (a.dot(a) + b.dot(b)) / (2 * frames) as f64;
            if let Some(j) = j.as_mut() {
                for i in 0..k {
                    let (ai, bi) = (mt[(2 * f, i)], mt[(2 * f + 1, i)]);
                    for c in 0..3 {
                        j[(2 * f, 3 * i + c)] = 2.0 * (ai * a[c] - bi * b[c]);
                        j[(2 * f + 1, 3 * i + c)] = 2.0 * (ai * b[c] + bi * a[c]);
                        j[(2 * frames, 3 * i + c)] +=
                            norm_weight * (ai * a[c] + bi * b[c]) / frames as f64;
                    }
                }
            }
        }
        r[2 * frames] = norm_weight * (len - 1.0);
        (r, j)
    };
    let (mut r, _) = eval(&g, false);
    let mut cost = r.norm_squared();
    let mut lambda = 1e-3;
    let mut iterations = 0;
    for it in 0..max_iter {
        cancel.check()?;
        iterations = it + 1;
        let (_, j) = eval(&g, true);
        let j = j.expect("jacobian requested");
        // One blocked product rather than column dot products (the bulk of the fit's time).
        let mut jtj = DMatrix::<f64>::zeros(dim, dim);
        jtj.gemm(1.0, &j.transpose(), &j, 0.0);
        let jtr = j.tr_mul(&r);
        let scale = (jtj.trace() / dim as f64).max(f64::MIN_POSITIVE);
        let mut improved = false;
        for _ in 0..10 {
            let mut a = jtj.clone();
            for d in 0..dim {
                a[(d, d)] += lambda * (a[(d, d)] + 1e-9 * scale);
            }
            let Some(ch) = a.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let step = ch.solve(&(-&jtr));
            let mut gn = g.clone();
            for i in 0..k {
                for c in 0..3 {
                    gn[(i, c)] += step[3 * i + c];
                }
            }
            let (rn, _) = eval(&gn, false);
            let cn = rn.norm_squared();
            if cn.is_finite() && cn < cost {
                let rel = (cost - cn) / cost.max(f64::MIN_POSITIVE);
                g = gn;
                r = rn;
                cost = cn;
                lambda = (lambda / 3.0).max(1e-12);
                improved = rel > 1e-12;
                break;
            }
            lambda *= 4.0;
        }
        if it % 5 == 0 {
            progress(Progress {
                stage: format!("paper: G fit, iteration {it}, cost {cost:.3e}"),
                fraction: 0.1 + 0.5 * (it as f64 / max_iter as f64),
            });
        }
        if !improved || cost < 1e-24 * frames as f64 {
            break;
        }
    }
    diag.iterations = iterations;
    Ok(g)
}
