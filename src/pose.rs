//! A head pose: the rotation R, in the one angle convention of the project — (α, β, γ) about
//! x, y and z (pitch, yaw, roll), composed as `R = R_z(γ) R_x(α) R_y(β)` — and the translation T.

use glam::{DMat3, DVec3, Mat3, Vec3};

/// The rigid part of a fit: `x_camera = R · x_model + T`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    /// (α, β, γ) in degrees: rotations about x, y and z, composed as `R_z(γ) R_x(α) R_y(β)`.
    pub angles_deg: [f32; 3],
    /// T in cm, camera frame (x right, y down, z forward).
    pub translation_cm: Vec3,
}

impl Pose {
    pub fn rotation(&self) -> Mat3 {
        self.rotation_d().as_mat3()
    }

    pub fn rotation_d(&self) -> DMat3 {
        let [a, b, g] = self.angles_deg.map(|d| (d as f64).to_radians());
        rotation(a, b, g)
    }

    /// The pose with rotation `r` (a proper rotation) and translation `t`.
    pub fn from_rotation(r: DMat3, t: DVec3) -> Pose {
        let (a, b, g) = angles_of(&r);
        Pose {
            angles_deg: [a, b, g].map(|x| x.to_degrees() as f32),
            translation_cm: t.as_vec3(),
        }
    }

    /// A model-space point in the camera frame.
    pub fn apply(&self, p: Vec3) -> Vec3 {
        self.rotation() * p + self.translation_cm
    }
}

/// `R_z(γ) R_x(α) R_y(β)`, angles in radians.
pub fn rotation(alpha: f64, beta: f64, gamma: f64) -> DMat3 {
    rot_z(gamma) * rot_x(alpha) * rot_y(beta)
}

/// The angles (α, β, γ) in radians of a rotation `R = R_z(γ) R_x(α) R_y(β)`, α in [−90°, 90°].
pub fn angles_of(r: &DMat3) -> (f64, f64, f64) {
    // With rows of R indexed (row, col): R₂₁ = sin α, R₂₀ = −cos α sin β, R₂₂ = cos α cos β,
    // R₀₁ = −sin γ cos α, R₁₁ = cos γ cos α.
    let m = |row: usize, col: usize| r.col(col)[row];
    let alpha = m(2, 1).clamp(-1.0, 1.0).asin();
    let beta = (-m(2, 0)).atan2(m(2, 2));
    let gamma = (-m(0, 1)).atan2(m(1, 1));
    (alpha, beta, gamma)
}

pub(crate) fn from_rows(r0: [f64; 3], r1: [f64; 3], r2: [f64; 3]) -> DMat3 {
    DMat3::from_cols(DVec3::from(r0), DVec3::from(r1), DVec3::from(r2)).transpose()
}

pub(crate) fn rot_x(a: f64) -> DMat3 {
    let (s, c) = a.sin_cos();
    from_rows([1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c])
}

pub(crate) fn rot_y(b: f64) -> DMat3 {
    let (s, c) = b.sin_cos();
    from_rows([c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c])
}

pub(crate) fn rot_z(g: f64) -> DMat3 {
    let (s, c) = g.sin_cos();
    from_rows([c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0])
}

pub(crate) fn drot_x(a: f64) -> DMat3 {
    let (s, c) = a.sin_cos();
    from_rows([0.0, 0.0, 0.0], [0.0, -s, -c], [0.0, c, -s])
}

pub(crate) fn drot_y(b: f64) -> DMat3 {
    let (s, c) = b.sin_cos();
    from_rows([-s, 0.0, c], [0.0, 0.0, 0.0], [-c, 0.0, -s])
}

pub(crate) fn drot_z(g: f64) -> DMat3 {
    let (s, c) = g.sin_cos();
    from_rows([-s, -c, 0.0], [c, -s, 0.0], [0.0, 0.0, 0.0])
}

/// [`rotation`] from angles in degrees.
pub fn rotation_deg(alpha_deg: f64, beta_deg: f64, gamma_deg: f64) -> DMat3 {
    rotation(
        alpha_deg.to_radians(),
        beta_deg.to_radians(),
        gamma_deg.to_radians(),
    )
}
