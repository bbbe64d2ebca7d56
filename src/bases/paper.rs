//! The paper's method (§1.2, after Bregler et al. 2000 and Brand 2001): rank-3(m+1) SVD of W,
//! then the corrective matrix G from the rotation constraints by least squares, then
//! `M = M̃ G`, `B = G⁻¹ B̃`.
//!
//! The paper leaves open how G is found from `|i|² = |j|²`, `i·j = 0` alone. Here, in two
//! least-squares steps that use only those constraints and the block structure of M (every
//! 2 x 3 block of a frame's row pair is a multiple of the same R_f, eq. 8):
//! 1. the rotation triple g (3(m+1) x 3) minimising the constraint residuals over all frames
//!    (Levenberg–Marquardt from a Tomasi–Kanade start on the leading three singular vectors),
//!    which gives each frame's R_f and scale;
//! 2. the other triples: the null space of "M̃_f h is a multiple of R_f for every f", whose
//!    dimension is m + 1 when G is determined (the eigenvalues are reported).
//!
//! Where it fails (the rank of W below 3(m + 1), a G-fit residual well above the noise, no
//! clear null space, a singular G), the numbers in [`super::Diagnostics`] say so.

use super::measurement::{right_singular, Measurements};
use super::rigid::{frame_motions, metric_upgrade};
use super::{CancelFlag, Diagnostics, Options, Progress, RawFit};
use crate::error::{Error, Result};
use crate::shape::N_POINTS;
use glam::DVec3;
use nalgebra::{DMatrix, DVector, SymmetricEigen};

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
    let (mut rotations, mut scales, residual) = frame_motions(&p, frames);
    diag.g_fit_residual = residual;
    progress(Progress {
        stage: format!("paper: G fit residual {:.2e}", diag.g_fit_residual),
        fraction: 0.6,
    });

    // 2. The other triples: h with M̃_f h ∝ R_f for all f. With X = M̃_f h (2 x 3), the residual
    //    X − R_f ⟨X, R_f⟩/2 is linear in h; its normal matrix is
    //    N = Σ_f (M̃_fᵀ M̃_f ⊗ I₃) − ½ Σ_f u_f u_fᵀ, u_f = vec(M̃_fᵀ R_f).
    let dim = 3 * k;
    let mtm = mt.tr_mul(&mt);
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
    let b = &ginv * &bt; // k x n: S₀ then the bases, three rows each
    let mfull = &mt * &gfull; // 2F x k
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
        let jtj = j.tr_mul(&j);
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
