//! The Levenberg–Marquardt solver over a [`Problem`]'s normal equations, with fixed-size
//! matrices (nothing is allocated per iteration).

// `!(x > y)` is used on purpose throughout: it is also true for NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use super::problem::Problem;
use super::{FitOptions, MAX_P};
use crate::error::{Error, Result};

/// Cholesky solve of `(H + μ D) x = −g` with H given by its upper triangle and D the damping
/// diagonal; false when the damped matrix is not positive definite.
fn damped_solve(
    h: &[[f64; MAX_P]; MAX_P],
    d: &[f64; MAX_P],
    mu: f64,
    g: &[f64; MAX_P],
    n: usize,
    x: &mut [f64; MAX_P],
) -> bool {
    // l holds the lower Cholesky factor row by row.
    let mut l = [[0.0f64; MAX_P]; MAX_P];
    for i in 0..n {
        for j in 0..=i {
            // (H + μD)ᵢⱼ from the upper triangle.
            let mut s = if i == j { h[i][i] + mu * d[i] } else { h[j][i] };
            s -= l[i][..j]
                .iter()
                .zip(&l[j][..j])
                .map(|(a, b)| a * b)
                .sum::<f64>();
            if i == j {
                if !(s > 0.0) {
                    return false;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
    }
    for i in 0..n {
        let s = -g[i]
            - l[i][..i]
                .iter()
                .zip(&x[..i])
                .map(|(a, b)| a * b)
                .sum::<f64>();
        x[i] = s / l[i][i];
    }
    for i in (0..n).rev() {
        let mut s = x[i];
        for q in i + 1..n {
            s -= l[q][i] * x[q];
        }
        x[i] = s / l[i][i];
    }
    x[..n].iter().all(|v| v.is_finite())
}

pub(super) struct Solved {
    pub(super) theta: [f64; MAX_P],
    pub(super) iterations: u32,
    pub(super) converged: bool,
}

/// Levenberg–Marquardt from `theta`, with Marquardt's diagonal scaling.
pub(super) fn levenberg_marquardt(
    problem: &Problem,
    mut theta: [f64; MAX_P],
    opts: &FitOptions,
) -> Result<Solved> {
    let n = problem.n_params();
    let mut h = [[0.0f64; MAX_P]; MAX_P];
    let mut g = [0.0f64; MAX_P];
    let mut d = [0.0f64; MAX_P];
    let mut step = [0.0f64; MAX_P];
    let mut trial = theta;
    let mut mu = 1e-3;
    let mut iterations = 0;
    let mut converged = false;
    // A residual below 1e-9 px per coordinate is exact for our purposes.
    let floor = 1e-18 * (2 * problem.n_pts) as f64;
    while iterations < opts.max_iters {
        let Some(cost) = problem.normal_equations(&theta, &mut h, &mut g) else {
            return Err(Error::Numeric {
                stage: "fit",
                msg: "the start puts the face behind the camera or is not finite".into(),
            });
        };
        iterations += 1;
        if cost <= floor {
            converged = true;
            break;
        }
        let hmax = (0..n).map(|a| h[a][a]).fold(0.0, f64::max);
        for a in 0..n {
            // A floor keeps the damping positive for a parameter the data do not see.
            d[a] = h[a][a].max(1e-9 * hmax).max(1e-12);
        }
        let mut accepted = false;
        for _ in 0..12 {
            if damped_solve(&h, &d, mu, &g, n, &mut step) {
                for a in 0..n {
                    trial[a] = theta[a] + step[a];
                }
                if let Some(c) = problem.cost(&trial) {
                    if c < cost {
                        theta = trial;
                        mu = (mu / 3.0).max(1e-12);
                        accepted = true;
                        let small_step =
                            (0..n).all(|a| step[a].abs() <= 1e-10 * (1.0 + theta[a].abs()));
                        if cost - c <= opts.tol * cost || small_step || c <= floor {
                            converged = true;
                        }
                        break;
                    }
                }
            }
            mu *= 4.0;
        }
        if !accepted {
            // No step lowers the cost: a minimum to working precision.
            converged = true;
        }
        if converged {
            break;
        }
    }
    if theta[..n].iter().all(|v| v.is_finite()) {
        Ok(Solved {
            theta,
            iterations,
            converged,
        })
    } else {
        Err(Error::Numeric {
            stage: "fit",
            msg: "the solve diverged to non-finite parameters".into(),
        })
    }
}
