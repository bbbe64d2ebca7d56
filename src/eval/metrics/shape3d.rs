//! 3D metrics: e3D and pose (rotation) error (DESIGN.md §3).
//!
//! Computed in f64 whatever the input precision, so that an exact reconstruction scores at the
//! level of f32 rounding, not of the metric's own arithmetic.

use glam::{DMat3, DVec3, Mat3, Vec3};
use nalgebra::Matrix3;

/// e3D of one frame: both shapes scaled to unit RMS radius about their centroids, the estimate
/// rotated onto the truth by the best proper rotation (Procrustes, no reflection), then the mean
/// point-to-point distance. Scale-, rotation- and translation-free; 0 is perfect, about 1.4 is
/// the error of unrelated shapes. NaN if either shape has all its points at one place, or the
/// shapes differ in length or are empty.
pub fn e3d(truth: &[Vec3], estimate: &[Vec3]) -> f32 {
    let (Some(a), Some(b)) = (normalised(truth), normalised(estimate)) else {
        return f32::NAN;
    };
    if a.len() != b.len() {
        return f32::NAN;
    }
    let r = procrustes_d(&b, &a);
    let sum: f64 = a.iter().zip(&b).map(|(t, e)| (*t - r * *e).length()).sum();
    (sum / a.len() as f64) as f32
}

/// The mean of [`e3d`] over frames (pairs of truth and estimate). NaN if there are none or any
/// frame's e3D is NaN.
pub fn mean_e3d<'a, T, E>(pairs: impl IntoIterator<Item = (&'a T, &'a E)>) -> f32
where
    T: AsRef<[Vec3]> + 'a + ?Sized,
    E: AsRef<[Vec3]> + 'a + ?Sized,
{
    let mut sum = 0.0f64;
    let mut n = 0usize;
    for (t, e) in pairs {
        sum += e3d(t.as_ref(), e.as_ref()) as f64;
        n += 1;
    }
    if n == 0 {
        return f32::NAN;
    }
    (sum / n as f64) as f32
}

/// Pose error in degrees: the angle of `R_trueᵀ · R_est`, in [0, 180]. Computed from the
/// chordal distance (`‖R_true − R_est‖_F = 2√2 · sin(θ/2)`), which stays accurate for small
/// angles where `acos` of the trace does not. NaN if either matrix has a non-finite entry (there
/// is no angle to give).
pub fn rotation_error_deg(r_true: &Mat3, r_est: &Mat3) -> f32 {
    let d = r_true.as_dmat3() - r_est.as_dmat3();
    let chord =
        (d.x_axis.length_squared() + d.y_axis.length_squared() + d.z_axis.length_squared()).sqrt();
    let half = (chord / (2.0 * std::f64::consts::SQRT_2)).clamp(0.0, 1.0);
    (2.0 * half.asin()).to_degrees() as f32
}

/// The proper rotation R minimising `Σ ‖R·(a_i − ā) − (b_i − b̄)‖²` (Kabsch/Procrustes, no
/// reflection, no scale): the rotation that carries shape `a` onto shape `b`. Identity for
/// degenerate input.
pub fn procrustes_rotation(a: &[Vec3], b: &[Vec3]) -> Mat3 {
    let ca = centred(a);
    let cb = centred(b);
    procrustes_d(&ca, &cb).as_mat3()
}

/// The proper rotation nearest to `m` in the Frobenius norm (the rotation R maximising
/// `tr(Rᵀ m)`); identity for a zero or non-finite `m`.
pub fn polar_rotation(m: &DMat3) -> DMat3 {
    let h = Matrix3::from_fn(|r, c| m.col(c)[r]);
    if !h.iter().all(|v| v.is_finite()) || h.norm() == 0.0 {
        return DMat3::IDENTITY;
    }
    let svd = h.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return DMat3::IDENTITY;
    };
    let d = (u * vt).determinant().signum();
    let fix = Matrix3::from_diagonal(&nalgebra::Vector3::new(
        1.0,
        1.0,
        if d == 0.0 { 1.0 } else { d },
    ));
    let r = u * fix * vt;
    DMat3::from_cols(
        DVec3::new(r[(0, 0)], r[(1, 0)], r[(2, 0)]),
        DVec3::new(r[(0, 1)], r[(1, 1)], r[(2, 1)]),
        DVec3::new(r[(0, 2)], r[(1, 2)], r[(2, 2)]),
    )
}

/// Points centred on their centroid and scaled to unit RMS radius; None if degenerate.
fn normalised(pts: &[Vec3]) -> Option<Vec<DVec3>> {
    if pts.is_empty() || pts.iter().any(|p| !p.is_finite()) {
        return None;
    }
    let c = centred(pts);
    let rms = (c.iter().map(|p| p.length_squared()).sum::<f64>() / c.len() as f64).sqrt();
    if rms.is_nan() || rms <= 1e-12 {
        return None;
    }
    Some(c.into_iter().map(|p| p / rms).collect())
}

fn centred(pts: &[Vec3]) -> Vec<DVec3> {
    if pts.is_empty() {
        return Vec::new();
    }
    let c = pts.iter().map(|p| p.as_dvec3()).sum::<DVec3>() / pts.len() as f64;
    pts.iter().map(|p| p.as_dvec3() - c).collect()
}

/// Kabsch on centred points: R with `R·a_i ≈ b_i`, the rotation nearest to H = Σ b_i a_iᵀ.
pub(crate) fn procrustes_d(a: &[DVec3], b: &[DVec3]) -> DMat3 {
    let mut h = DMat3::ZERO;
    for (p, q) in a.iter().zip(b) {
        // Column c of the outer product q pᵀ is q · p[c].
        h += DMat3::from_cols(*q * p.x, *q * p.y, *q * p.z);
    }
    polar_rotation(&h)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud() -> Vec<Vec3> {
        (0..20)
            .map(|i| {
                let t = i as f32;
                Vec3::new((t * 0.7).sin() * 3.0, (t * 1.3).cos() * 2.0, t * 0.1 - 1.0)
            })
            .collect()
    }

    #[test]
    fn e3d_ignores_similarity_transforms() {
        let a = cloud();
        let r = Mat3::from_euler(glam::EulerRot::XYZ, 0.3, -1.1, 2.0);
        let b: Vec<Vec3> = a
            .iter()
            .map(|p| 2.5 * (r * *p) + Vec3::new(4.0, -2.0, 9.0))
            .collect();
        assert!(e3d(&a, &b) < 1e-5, "{}", e3d(&a, &b));
    }

    #[test]
    fn e3d_sees_a_mirror_image() {
        let a = cloud();
        let b: Vec<Vec3> = a.iter().map(|p| Vec3::new(p.x, p.y, -p.z)).collect();
        assert!(e3d(&a, &b) > 0.05);
        assert!(e3d(&a, &[Vec3::ONE; 20]).is_nan());
    }

    #[test]
    fn rotation_error_of_a_known_turn() {
        let a = Mat3::from_rotation_y(0.4);
        let b = a * Mat3::from_rotation_z(3f32.to_radians());
        assert!((rotation_error_deg(&a, &b) - 3.0).abs() < 1e-3);
        assert!(rotation_error_deg(&a, &a) < 1e-3);
        let p = procrustes_rotation(
            &cloud(),
            &cloud().iter().map(|v| a * *v).collect::<Vec<_>>(),
        );
        assert!(rotation_error_deg(&a, &p) < 1e-3);
    }
}
