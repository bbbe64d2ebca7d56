//! The rigid start (Tomasi & Kanade 1992): the rank-3 factorisation of W and its metric upgrade
//! Q = G Gᵀ from the orthonormality of each frame's two camera rows, solved linearly. Also the
//! small per-frame helpers both methods share: the nearest scaled rotation to a 2 x 3 block and
//! the normalised orthonormality residual.

use crate::error::{Error, Result};
use glam::{DMat3, DVec3};
use nalgebra::{DMatrix, Matrix3, Matrix6, SymmetricEigen, Vector6};

/// The metric upgrade of a 2F x 3 motion matrix: G (3 x 3) with each frame's rows of `m · G`
/// as close as least squares allows to orthogonal rows of equal length.
pub(crate) struct Upgrade {
    pub g: Matrix3<f64>,
    /// Q had non-positive eigenvalues (noise or non-rigidity) that were clipped.
    pub clipped: bool,
}

/// The six coefficients of `xᵀ Q y` in the unknowns (q00, q01, q02, q11, q12, q22).
fn sym_coeffs(x: &[f64; 3], y: &[f64; 3]) -> Vector6<f64> {
    Vector6::new(
        x[0] * y[0],
        x[0] * y[1] + x[1] * y[0],
        x[0] * y[2] + x[2] * y[0],
        x[1] * y[1],
        x[1] * y[2] + x[2] * y[1],
        x[2] * y[2],
    )
}

/// Solves Q = G Gᵀ from `|i|² = |j|²`, `i·j = 0` over the frames of `m` (2F x 3), as the unit
/// vector of least residual (the overall scale is the reconstruction's gauge).
pub(crate) fn metric_upgrade(m: &DMatrix<f64>) -> Result<Upgrade> {
    let frames = m.nrows() / 2;
    let mut ata = Matrix6::<f64>::zeros();
    for f in 0..frames {
        let a = [m[(2 * f, 0)], m[(2 * f, 1)], m[(2 * f, 2)]];
        let b = [m[(2 * f + 1, 0)], m[(2 * f + 1, 1)], m[(2 * f + 1, 2)]];
        let r1 = sym_coeffs(&a, &a) - sym_coeffs(&b, &b);
        let r2 = sym_coeffs(&a, &b);
        ata += r1 * r1.transpose() + r2 * r2.transpose();
    }
    if !ata.iter().all(|v| v.is_finite()) {
        return Err(Error::Numeric {
            stage: "nrsfm rigid start",
            msg: "non-finite numbers in the orthonormality system".into(),
        });
    }
    let eig = SymmetricEigen::new(ata);
    let mut order: Vec<usize> = (0..6).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let largest = eig.eigenvalues[order[5]].max(f64::MIN_POSITIVE);
    // A second (near-)null direction: the views do not constrain depth (e.g. one pose only).
    if eig.eigenvalues[order[1]] < 1e-10 * largest {
        return Err(Error::Numeric {
            stage: "nrsfm rigid start",
            msg: "the frames do not show enough different head rotations to recover depth \
                  (the orthonormality constraints leave Q undetermined)"
                .into(),
        });
    }
    let q = eig.eigenvectors.column(order[0]);
    let mut qm = Matrix3::new(q[0], q[1], q[2], q[1], q[3], q[4], q[2], q[4], q[5]);
    if qm.trace() < 0.0 {
        qm = -qm;
    }
    let qe = SymmetricEigen::new(qm);
    let top = qe.eigenvalues.max();
    if top.is_nan() || top <= 0.0 {
        return Err(Error::Numeric {
            stage: "nrsfm rigid start",
            msg: "the metric upgrade Q has no positive eigenvalue".into(),
        });
    }
    let mut clipped = false;
    let mut g = Matrix3::<f64>::zeros();
    for k in 0..3 {
        let mut l = qe.eigenvalues[k];
        if l < 1e-6 * top {
            l = 1e-6 * top;
            clipped = true;
        }
        g.set_column(k, &(qe.eigenvectors.column(k) * l.sqrt()));
    }
    Ok(Upgrade { g, clipped })
}

/// Each frame's rotation and scale from the motion matrix `p` (2F x 3, two rows per frame), and
/// the RMS over frames of how far each 2 x 3 block was from a scaled orthonormal pair (the
/// residual of the corrective fit).
pub(crate) fn frame_motions<C, S>(
    p: &nalgebra::Matrix<f64, nalgebra::Dyn, C, S>,
    frames: usize,
) -> (Vec<DMat3>, Vec<f64>, f64)
where
    C: nalgebra::Dim,
    S: nalgebra::storage::Storage<f64, nalgebra::Dyn, C>,
{
    let mut rotations = Vec::with_capacity(frames);
    let mut scales = Vec::with_capacity(frames);
    let mut res2 = 0.0;
    for f in 0..frames {
        let a = DVec3::new(p[(2 * f, 0)], p[(2 * f, 1)], p[(2 * f, 2)]);
        let b = DVec3::new(p[(2 * f + 1, 0)], p[(2 * f + 1, 1)], p[(2 * f + 1, 2)]);
        res2 += orthonormality_residual2(a, b);
        let (r, s) = nearest_scaled_rotation(a, b);
        rotations.push(r);
        scales.push(s);
    }
    (rotations, scales, (res2 / frames.max(1) as f64).sqrt())
}

/// The scaled rotation nearest (in the Frobenius norm, polar decomposition) to the 2 x 3 block
/// with rows `p`, `q`: returns the full proper rotation (rows i, j, i × j) and the scale.
pub(crate) fn nearest_scaled_rotation(p: DVec3, q: DVec3) -> (DMat3, f64) {
    let (a, b, c) = (p.dot(p), p.dot(q), q.dot(q));
    let det = (a * c - b * b).max(0.0);
    let s = det.sqrt();
    let t = (a + c + 2.0 * s).sqrt();
    let (r1, r2, scale) = if s > 1e-12 * (a + c) && t > 0.0 {
        // (P Pᵀ)^(-1/2) = [[c + s, −b], [−b, a + s]] / (t s) in closed form for 2 x 2.
        let k = 1.0 / (t * s);
        let r1 = ((c + s) * p - b * q) * k;
        let r2 = (-b * p + (a + s) * q) * k;
        (r1, r2, 0.5 * t)
    } else {
        // Rank-deficient block: keep the longer row's direction, complete orthonormally.
        let (long, other) = if a >= c { (p, q) } else { (q, p) };
        let r1 = long.try_normalize().unwrap_or(DVec3::X);
        let r2 = (other - other.dot(r1) * r1)
            .try_normalize()
            .unwrap_or_else(|| r1.any_orthonormal_vector());
        let (r1, r2) = if a >= c { (r1, r2) } else { (r2, r1) };
        (r1, r2, 0.5 * (a.sqrt() + c.sqrt()))
    };
    (rotation_from_rows(r1, r2), scale)
}

/// The proper rotation with first rows `r1`, `r2` (orthonormal) and third row `r1 × r2`.
pub(crate) fn rotation_from_rows(r1: DVec3, r2: DVec3) -> DMat3 {
    DMat3::from_cols(r1, r2, r1.cross(r2)).transpose()
}

/// The squared orthonormality residual of one frame's rows, normalised by their mean squared
/// length: `((|p|² − |q|²)² + (2 p·q)²) / (|p|² + |q|²)²` (0 for a scaled rotation).
pub(crate) fn orthonormality_residual2(p: DVec3, q: DVec3) -> f64 {
    let (pp, qq, pq) = (p.dot(p), q.dot(q), p.dot(q));
    let n = pp + qq;
    if n <= 0.0 {
        return 1.0;
    }
    ((pp - qq).powi(2) + 4.0 * pq * pq) / (n * n)
}
