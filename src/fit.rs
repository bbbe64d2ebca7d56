//! Per-frame 3D recovery (paper §1.3): the pose R, T and the basis coefficients p₁..p_k that make
//! the full-perspective projection `A [R | T] (S₀ + Σᵢ pᵢ Sᵢ)` match a tracked 2D shape.
//!
//! Unknowns, in this order: the angles α, β, γ (radians inside, degrees in [`Pose`]) with
//! `R = R_z(γ) R_x(α) R_y(β)`, the translation `T = (tx, ty, tz)` in cm, and p₁..p_k. The solver
//! is a hand-written Levenberg–Marquardt over an analytic Jacobian, in f64, with fixed-size
//! normal equations (nothing is allocated per iteration). It starts from the previous frame's
//! fit when given one, else from a closed-form weak-perspective pose. An optional Tikhonov prior
//! `λ Σ pⱼ² / σⱼ²` (σⱼ² the model's coefficient variances) keeps large k from fitting noise;
//! λ = 0 is the paper's unregularised fit. The cost is in px², so λ = σ_px² (the 2D noise
//! variance) makes the fit a MAP estimate under a Gaussian prior on p.

// `!(x > y)` is used on purpose throughout: it is also true for NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::face3d::{FaceModel3d, Shape3};
use crate::shape::{Shape, N_POINTS};
use glam::{DMat3, DVec2, DVec3, Mat3, Vec2, Vec3};
use std::time::Instant;

/// The largest k the fixed-size solver takes (a factorised model has at most 21 bases).
pub const MAX_K: usize = 40;
const MAX_P: usize = 6 + MAX_K;

/// A point closer to the pinhole than this (cm) makes a step invalid: a face is never there,
/// and the projection blows up near z = 0.
const MIN_DEPTH_CM: f64 = 1.0;

/// The 10 points left out of the fit to measure a held-out error, spread over the face: jaw
/// right (2), chin (8), jaw left (14), right brow middle (19), left brow middle (24), nose tip
/// (30), right upper eyelid (37), left lower eyelid (46), upper lip top (51), lower lip bottom
/// (57).
pub const HELDOUT_POINTS: [usize; 10] = [2, 8, 14, 19, 24, 30, 37, 46, 51, 57];

/// The mask that fits on every point except [`HELDOUT_POINTS`] (58 points).
pub fn heldout_fit_mask() -> [bool; N_POINTS] {
    let mut m = [true; N_POINTS];
    for i in HELDOUT_POINTS {
        m[i] = false;
    }
    m
}

/// The mask of [`HELDOUT_POINTS`] alone.
pub fn heldout_eval_mask() -> [bool; N_POINTS] {
    let mut m = [false; N_POINTS];
    for i in HELDOUT_POINTS {
        m[i] = true;
    }
    m
}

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

fn from_rows(r0: [f64; 3], r1: [f64; 3], r2: [f64; 3]) -> DMat3 {
    DMat3::from_cols(DVec3::from(r0), DVec3::from(r1), DVec3::from(r2)).transpose()
}

fn rot_x(a: f64) -> DMat3 {
    let (s, c) = a.sin_cos();
    from_rows([1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c])
}

fn rot_y(b: f64) -> DMat3 {
    let (s, c) = b.sin_cos();
    from_rows([c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c])
}

fn rot_z(g: f64) -> DMat3 {
    let (s, c) = g.sin_cos();
    from_rows([c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0])
}

fn drot_x(a: f64) -> DMat3 {
    let (s, c) = a.sin_cos();
    from_rows([0.0, 0.0, 0.0], [0.0, -s, -c], [0.0, c, -s])
}

fn drot_y(b: f64) -> DMat3 {
    let (s, c) = b.sin_cos();
    from_rows([-s, 0.0, c], [0.0, 0.0, 0.0], [-c, 0.0, -s])
}

fn drot_z(g: f64) -> DMat3 {
    let (s, c) = g.sin_cos();
    from_rows([-s, -c, 0.0], [c, -s, 0.0], [0.0, 0.0, 0.0])
}

/// How to fit one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FitOptions {
    /// Tikhonov weight λ on `Σ pⱼ² / σⱼ²`, in px² (0: the paper's unregularised fit).
    pub lambda: f32,
    /// Most Levenberg–Marquardt iterations (Jacobian evaluations).
    pub max_iters: u32,
    /// Stop once an accepted step lowers the cost by less than this fraction of it.
    pub tol: f64,
    /// The points to fit on (`None`: all 68), e.g. [`heldout_fit_mask`].
    pub mask: Option<[bool; N_POINTS]>,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            lambda: 0.0,
            max_iters: 50,
            tol: 1e-6,
            mask: None,
        }
    }
}

/// One frame's fit.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameFit {
    pub pose: Pose,
    /// p₁..p_k.
    pub coeffs: Vec<f32>,
    /// The fitted shape `S₀ + Σ pᵢ Sᵢ` in model space (cm), before the pose; see
    /// [`FrameFit::landmarks_camera`] for the camera frame.
    pub landmarks3d: Shape3,
    /// RMS reprojection error over the fitted points, pixels (DESIGN.md §3).
    pub rms_px: f32,
    /// Levenberg–Marquardt iterations used.
    pub iterations: u32,
    /// False when `max_iters` ran out before the cost settled.
    pub converged: bool,
    /// Whether the solve started from the previous frame's fit (false: closed-form start).
    pub warm_started: bool,
    /// Wall time of the whole fit, microseconds.
    pub micros: f32,
}

impl FrameFit {
    /// The fitted landmarks in the camera frame, `R · S + T` (cm).
    pub fn landmarks_camera(&self) -> Shape3 {
        let r = self.pose.rotation();
        self.landmarks3d.map(|p| r * p + self.pose.translation_cm)
    }

    /// The fitted landmarks projected into the image.
    pub fn project(&self, camera: &Camera) -> Shape {
        Shape(self.landmarks_camera().map(|p| camera.project(p)))
    }

    /// The parameter vector `[α, β, γ (rad), tx, ty, tz (cm), p₁..p_k]`.
    pub fn params(&self) -> Vec<f64> {
        let mut v: Vec<f64> = self
            .pose
            .angles_deg
            .iter()
            .map(|d| (*d as f64).to_radians())
            .collect();
        v.extend(self.pose.translation_cm.to_array().map(|t| t as f64));
        v.extend(self.coeffs.iter().map(|p| *p as f64));
        v
    }
}

/// RMS distance in pixels between two shapes over the points where `mask` is true (all points
/// for `None`); NaN when the mask is empty.
pub fn rms_px(a: &Shape, b: &Shape, mask: Option<&[bool; N_POINTS]>) -> f32 {
    let mut sum = 0.0f64;
    let mut n = 0usize;
    for i in 0..N_POINTS {
        if mask.is_none_or(|m| m[i]) {
            sum += (a[i] - b[i]).as_dvec2().length_squared();
            n += 1;
        }
    }
    (sum / n as f64).sqrt() as f32
}

/// The fitting problem of one frame, gathered into a flat layout over the used points.
struct Problem {
    k: usize,
    n_pts: usize,
    cam: [f64; 4],
    obs: [DVec2; N_POINTS],
    mean: [DVec3; N_POINTS],
    /// Point-major: `bases[i * k + j]` is basis j at used point i.
    bases: Vec<DVec3>,
    /// λ / σⱼ² per coefficient.
    prior: [f64; MAX_K],
}

/// Rotation and its three partial derivatives at one parameter vector.
struct Rotations {
    r: DMat3,
    d: [DMat3; 3],
}

impl Rotations {
    fn at(theta: &[f64]) -> Rotations {
        let (a, b, g) = (theta[0], theta[1], theta[2]);
        let (rx, ry, rz) = (rot_x(a), rot_y(b), rot_z(g));
        Rotations {
            r: rz * rx * ry,
            d: [
                rz * drot_x(a) * ry,
                rz * rx * drot_y(b),
                drot_z(g) * rx * ry,
            ],
        }
    }
}

impl Problem {
    fn new(
        model: &FaceModel3d,
        camera: &Camera,
        shape2d: &Shape,
        k: usize,
        opts: &FitOptions,
    ) -> Result<Problem> {
        validate(model, camera, k, opts)?;
        let mut p = Problem {
            k,
            n_pts: 0,
            cam: [camera.fx, camera.fy, camera.cx, camera.cy].map(|v| v as f64),
            obs: [DVec2::ZERO; N_POINTS],
            mean: [DVec3::ZERO; N_POINTS],
            bases: Vec::with_capacity(N_POINTS * k),
            prior: [0.0; MAX_K],
        };
        for i in 0..N_POINTS {
            if !opts.mask.is_none_or(|m| m[i]) {
                continue;
            }
            let s = shape2d[i];
            if !s.is_finite() {
                return Err(Error::Numeric {
                    stage: "fit",
                    msg: format!("2D point {i} is not finite ({s})"),
                });
            }
            p.obs[p.n_pts] = s.as_dvec2();
            p.mean[p.n_pts] = model.mean[i].as_dvec3();
            p.bases
                .extend(model.bases[..k].iter().map(|b| b[i].as_dvec3()));
            p.n_pts += 1;
        }
        let n = p.n_pts as f64;
        let sbar = p.obs[..p.n_pts].iter().copied().sum::<DVec2>() / n;
        let spread = (p.obs[..p.n_pts]
            .iter()
            .map(|s| (*s - sbar).length_squared())
            .sum::<f64>()
            / n)
            .sqrt();
        // Also catches overflow: a spread of inf or NaN is no shape.
        if !(spread > 1e-3 && spread < 1e12) {
            return Err(Error::Numeric {
                stage: "fit",
                msg: format!("the 2D shape has no usable spread (RMS radius {spread:.2e} px)"),
            });
        }
        if opts.lambda > 0.0 {
            for j in 0..k {
                p.prior[j] = opts.lambda as f64 / model.variances[j] as f64;
            }
        }
        Ok(p)
    }

    fn n_params(&self) -> usize {
        6 + self.k
    }

    /// Model-space position of used point i.
    #[inline]
    fn model_point(&self, theta: &[f64], i: usize) -> DVec3 {
        let mut y = self.mean[i];
        let b = &self.bases[i * self.k..(i + 1) * self.k];
        for (bj, pj) in b.iter().zip(&theta[6..6 + self.k]) {
            y += *bj * *pj;
        }
        y
    }

    fn prior_cost(&self, theta: &[f64]) -> f64 {
        (0..self.k)
            .map(|j| self.prior[j] * theta[6 + j] * theta[6 + j])
            .sum()
    }

    /// Sum of squared reprojection residuals (no prior), or None when a point is behind or at
    /// the camera or a number is not finite.
    fn reprojection_cost(&self, theta: &[f64]) -> Option<f64> {
        let r = Rotations::at(theta).r;
        let t = DVec3::new(theta[3], theta[4], theta[5]);
        let [fx, fy, cx, cy] = self.cam;
        let mut sum = 0.0;
        for i in 0..self.n_pts {
            let x = r * self.model_point(theta, i) + t;
            if !(x.z > MIN_DEPTH_CM) {
                return None;
            }
            let du = fx * x.x / x.z + cx - self.obs[i].x;
            let dv = fy * x.y / x.z + cy - self.obs[i].y;
            sum += du * du + dv * dv;
        }
        sum.is_finite().then_some(sum)
    }

    fn cost(&self, theta: &[f64]) -> Option<f64> {
        Some(self.reprojection_cost(theta)? + self.prior_cost(theta))
    }

    /// The residual (u, v) of used point i and its two Jacobian rows over `[α, β, γ, T, p]`,
    /// written into `ju`, `jv` (length `6 + k`). None when the point is not in front of the
    /// camera.
    #[inline]
    fn point_rows(
        &self,
        theta: &[f64],
        rot: &Rotations,
        i: usize,
        ju: &mut [f64],
        jv: &mut [f64],
    ) -> Option<DVec2> {
        let [fx, fy, cx, cy] = self.cam;
        let y = self.model_point(theta, i);
        let x = rot.r * y + DVec3::new(theta[3], theta[4], theta[5]);
        if !(x.z > MIN_DEPTH_CM) {
            return None;
        }
        let iz = 1.0 / x.z;
        let (xn, yn) = (x.x * iz, x.y * iz);
        // ∂(u, v)/∂X of the pinhole projection.
        let du = DVec3::new(fx * iz, 0.0, -fx * xn * iz);
        let dv = DVec3::new(0.0, fy * iz, -fy * yn * iz);
        for a in 0..3 {
            let dx = rot.d[a] * y;
            ju[a] = du.dot(dx);
            jv[a] = dv.dot(dx);
        }
        ju[3..6].copy_from_slice(&du.to_array());
        jv[3..6].copy_from_slice(&dv.to_array());
        // ∂X/∂pⱼ = R Sⱼ, so ∂u/∂pⱼ = (Rᵀ ∂u/∂X) · Sⱼ.
        let gu = rot.r.transpose() * du;
        let gv = rot.r.transpose() * dv;
        let b = &self.bases[i * self.k..(i + 1) * self.k];
        for (j, bj) in b.iter().enumerate() {
            ju[6 + j] = gu.dot(*bj);
            jv[6 + j] = gv.dot(*bj);
        }
        Some(DVec2::new(
            fx * xn + cx - self.obs[i].x,
            fy * yn + cy - self.obs[i].y,
        ))
    }

    /// Fills the upper triangle of `h = JᵀJ + prior` and `g = Jᵀr + prior gradient`; returns the
    /// cost (with the prior), or None when some point is not in front of the camera.
    fn normal_equations(
        &self,
        theta: &[f64],
        h: &mut [[f64; MAX_P]; MAX_P],
        g: &mut [f64; MAX_P],
    ) -> Option<f64> {
        let n = self.n_params();
        for row in h.iter_mut().take(n) {
            row[..n].fill(0.0);
        }
        g[..n].fill(0.0);
        let rot = Rotations::at(theta);
        let mut ju = [0.0; MAX_P];
        let mut jv = [0.0; MAX_P];
        let mut cost = 0.0;
        for i in 0..self.n_pts {
            let r = self.point_rows(theta, &rot, i, &mut ju[..n], &mut jv[..n])?;
            cost += r.length_squared();
            for a in 0..n {
                let (ua, va) = (ju[a], jv[a]);
                g[a] += ua * r.x + va * r.y;
                let row = &mut h[a][a..n];
                for ((hb, ub), vb) in row.iter_mut().zip(&ju[a..n]).zip(&jv[a..n]) {
                    *hb += ua * ub + va * vb;
                }
            }
        }
        for j in 0..self.k {
            let w = self.prior[j];
            h[6 + j][6 + j] += w;
            g[6 + j] += w * theta[6 + j];
            cost += w * theta[6 + j] * theta[6 + j];
        }
        cost.is_finite().then_some(cost)
    }

    /// A closed-form start: the least-squares affine camera from the mean shape (p = 0) to the
    /// 2D points, its rows orthonormalised into a rotation, and the depth from its scale
    /// (weak perspective about the centroid).
    fn initial_params(&self) -> Result<[f64; MAX_P]> {
        let n = self.n_pts as f64;
        let ybar = self.mean[..self.n_pts].iter().copied().sum::<DVec3>() / n;
        let sbar = self.obs[..self.n_pts].iter().copied().sum::<DVec2>() / n;
        let mut m = DMat3::ZERO;
        let mut nu = DVec3::ZERO;
        let mut nv = DVec3::ZERO;
        for i in 0..self.n_pts {
            let y = self.mean[i] - ybar;
            let s = self.obs[i] - sbar;
            m += DMat3::from_cols(y * y.x, y * y.y, y * y.z);
            nu += y * s.x;
            nv += y * s.y;
        }
        if !(m.determinant().abs() > 1e-12 * m.col(0).length().powi(3)) {
            return Err(Error::Numeric {
                stage: "fit",
                msg: "the fitted 3D points are coplanar: no pose from them".into(),
            });
        }
        let mi = m.inverse();
        let (a1, a2) = (mi * nu, mi * nv);
        let (su, sv) = (a1.length(), a2.length());
        let (b1, b2) = (a1 / su, a2 / sv);
        // The orthonormal pair nearest to (b1, b2): rotate both symmetrically about their
        // bisector until they are 90° apart.
        let c = (b1 + b2).normalize();
        let d = (b1 - b2).normalize();
        let r1 = (c + d) * std::f64::consts::FRAC_1_SQRT_2;
        let r2 = (c - d) * std::f64::consts::FRAC_1_SQRT_2;
        let r = from_rows(r1.to_array(), r2.to_array(), r1.cross(r2).to_array());
        let [fx, fy, cx, cy] = self.cam;
        let z = 0.5 * (fx / su + fy / sv);
        let centre = DVec3::new((sbar.x - cx) * z / fx, (sbar.y - cy) * z / fy, z);
        let t = centre - r * ybar;
        let (a, b, g) = angles_of(&r);
        let mut theta = [0.0; MAX_P];
        theta[..6].copy_from_slice(&[a, b, g, t.x, t.y, t.z]);
        if theta.iter().all(|v| v.is_finite()) && z > MIN_DEPTH_CM {
            Ok(theta)
        } else {
            Err(Error::Numeric {
                stage: "fit",
                msg: format!("no usable initial pose (depth {z:.3e} cm)"),
            })
        }
    }
}

fn validate(model: &FaceModel3d, camera: &Camera, k: usize, opts: &FitOptions) -> Result<()> {
    if k > model.num_bases() {
        return Err(Error::Invalid(format!(
            "k = {k} bases asked for, the model has {}",
            model.num_bases()
        )));
    }
    if k > MAX_K {
        return Err(Error::Invalid(format!(
            "k = {k} is above the fit's limit of {MAX_K}"
        )));
    }
    if !(opts.lambda >= 0.0 && opts.lambda.is_finite()) {
        return Err(Error::Invalid(format!(
            "λ = {} must be finite and non-negative",
            opts.lambda
        )));
    }
    if opts.lambda > 0.0 {
        if model.variances.len() < k {
            return Err(Error::Invalid(format!(
                "λ > 0 needs a variance for each of the {k} coefficients, the model has {}",
                model.variances.len()
            )));
        }
        if let Some(j) = (0..k).find(|&j| !(model.variances[j] > 0.0)) {
            return Err(Error::Invalid(format!(
                "coefficient variance {} of basis {} is not positive",
                model.variances[j],
                j + 1
            )));
        }
    }
    let [fx, fy, cx, cy] = [camera.fx, camera.fy, camera.cx, camera.cy];
    let usable = fx > 0.0 && fy > 0.0 && fx.is_finite() && fy.is_finite();
    if !usable || !cx.is_finite() || !cy.is_finite() {
        return Err(Error::Invalid(format!("unusable camera {camera:?}")));
    }
    let used = opts
        .mask
        .map_or(N_POINTS, |m| m.iter().filter(|b| **b).count());
    // Without a prior every unknown needs data: two equations per point.
    let needed = if opts.lambda > 0.0 {
        4
    } else {
        (6 + k).div_ceil(2).max(4)
    };
    if used < needed {
        return Err(Error::Invalid(format!(
            "{used} points to fit, at least {needed} needed for k = {k}"
        )));
    }
    Ok(())
}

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

struct Solved {
    theta: [f64; MAX_P],
    iterations: u32,
    converged: bool,
}

/// Levenberg–Marquardt from `theta`, with Marquardt's diagonal scaling.
fn levenberg_marquardt(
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

/// Fits pose and the first `k` basis coefficients of `model` to one frame's 2D shape.
///
/// - `model`: S₀ and the bases (cm, camera-style axes); `camera`: the intrinsics A.
/// - `shape2d`: the tracked landmarks in pixels; only the points of `opts.mask` are used.
/// - `k`: how many bases to fit (0: rigid).
/// - `warm`: the previous frame's fit to start from (`None` on the first frame or after a loss:
///   a closed-form weak-perspective start). A warm start that fails numerically is retried cold.
///
/// Errors: [`Error::Invalid`] for a request that cannot be met (k above the model's bases, too
/// few points, a bad camera or λ); [`Error::Numeric`] for non-finite or degenerate input (all
/// points equal, NaN) or a diverged solve — the caller keeps the previous pose.
pub fn pose_and_coeffs(
    model: &FaceModel3d,
    camera: &Camera,
    shape2d: &Shape,
    k: usize,
    opts: &FitOptions,
    warm: Option<&FrameFit>,
) -> Result<FrameFit> {
    let start = Instant::now();
    let problem = Problem::new(model, camera, shape2d, k, opts)?;
    let warm_theta = warm.map(|w| {
        let mut theta = [0.0; MAX_P];
        for (a, v) in w.params().into_iter().take(6 + k).enumerate() {
            theta[a] = v;
        }
        theta
    });
    let solved = match warm_theta {
        Some(theta) if problem.cost(&theta).is_some() => {
            match levenberg_marquardt(&problem, theta, opts) {
                Ok(s) => Ok((s, true)),
                Err(_) => levenberg_marquardt(&problem, problem.initial_params()?, opts)
                    .map(|s| (s, false)),
            }
        }
        _ => levenberg_marquardt(&problem, problem.initial_params()?, opts).map(|s| (s, false)),
    };
    let (s, warm_started) = solved?;
    let reproj = problem
        .reprojection_cost(&s.theta)
        .ok_or_else(|| Error::Numeric {
            stage: "fit",
            msg: "the fitted face is not in front of the camera".into(),
        })?;
    let theta = &s.theta[..6 + k];
    let r = rotation(theta[0], theta[1], theta[2]);
    let t = DVec3::new(theta[3], theta[4], theta[5]);
    let coeffs: Vec<f32> = theta[6..].iter().map(|p| *p as f32).collect();
    Ok(FrameFit {
        pose: Pose::from_rotation(r, t),
        landmarks3d: model.shape(&coeffs),
        coeffs,
        rms_px: (reproj / problem.n_pts as f64).sqrt() as f32,
        iterations: s.iterations,
        converged: s.converged,
        warm_started,
        micros: start.elapsed().as_secs_f32() * 1e6,
    })
}

/// The reprojection residuals `projection − observation`, interleaved `(u₀, v₀, u₁, v₁, ..)` over
/// the used points, at `theta = [α, β, γ (rad), tx, ty, tz (cm), p₁..p_k]` (k = len − 6). No
/// prior rows.
pub fn residuals(
    model: &FaceModel3d,
    camera: &Camera,
    shape2d: &Shape,
    mask: Option<[bool; N_POINTS]>,
    theta: &[f64],
) -> Result<Vec<f64>> {
    let (problem, th) = inspect(model, camera, shape2d, mask, theta)?;
    let rot = Rotations::at(&th);
    let n = problem.n_params();
    let (mut ju, mut jv) = ([0.0; MAX_P], [0.0; MAX_P]);
    let mut out = Vec::with_capacity(2 * problem.n_pts);
    for i in 0..problem.n_pts {
        let r = problem
            .point_rows(&th, &rot, i, &mut ju[..n], &mut jv[..n])
            .ok_or_else(behind)?;
        out.extend([r.x, r.y]);
    }
    Ok(out)
}

/// The analytic Jacobian the solver uses, one row per residual of [`residuals`], `6 + k`
/// columns in the order of `theta`.
pub fn jacobian(
    model: &FaceModel3d,
    camera: &Camera,
    shape2d: &Shape,
    mask: Option<[bool; N_POINTS]>,
    theta: &[f64],
) -> Result<Vec<Vec<f64>>> {
    let (problem, th) = inspect(model, camera, shape2d, mask, theta)?;
    let rot = Rotations::at(&th);
    let n = problem.n_params();
    let mut out = Vec::with_capacity(2 * problem.n_pts);
    for i in 0..problem.n_pts {
        let (mut ju, mut jv) = (vec![0.0; n], vec![0.0; n]);
        problem
            .point_rows(&th, &rot, i, &mut ju, &mut jv)
            .ok_or_else(behind)?;
        out.push(ju);
        out.push(jv);
    }
    Ok(out)
}

fn behind() -> Error {
    Error::Numeric {
        stage: "fit",
        msg: "a point is not in front of the camera".into(),
    }
}

fn inspect(
    model: &FaceModel3d,
    camera: &Camera,
    shape2d: &Shape,
    mask: Option<[bool; N_POINTS]>,
    theta: &[f64],
) -> Result<(Problem, [f64; MAX_P])> {
    if theta.len() < 6 {
        return Err(Error::Invalid(format!(
            "a parameter vector has at least 6 entries, got {}",
            theta.len()
        )));
    }
    let k = theta.len() - 6;
    let opts = FitOptions {
        mask,
        ..FitOptions::default()
    };
    let problem = Problem::new(model, camera, shape2d, k, &opts)?;
    let mut th = [0.0; MAX_P];
    th[..theta.len()].copy_from_slice(theta);
    Ok((problem, th))
}

/// The fits of a whole track.
#[derive(Clone, Debug, Default)]
pub struct SequenceFit {
    /// One entry per input frame: None for a lost frame (no 2D shape) or a failed fit.
    pub frames: Vec<Option<FrameFit>>,
    /// (frame index, what went wrong) for each failed fit; the next frame starts from the last
    /// good fit.
    pub failures: Vec<(usize, String)>,
}

/// One basis count's fit along a sequence of frames, the one warm-start rule of the pipeline,
/// the app's refits and [`sequence`]: each frame starts from the last good fit; a lost face ends
/// the warm start, and a frame the caller marks cold (a re-detection: the old pose may be far
/// off) starts from the closed form. A failed fit keeps the last good one as the next start.
#[derive(Clone, Debug)]
pub struct Chain {
    pub k: usize,
    last: Option<FrameFit>,
}

impl Chain {
    pub fn new(k: usize) -> Chain {
        Chain { k, last: None }
    }

    /// Fits `shape` with this chain's k; None for a lost face (`shape` None).
    pub fn step(
        &mut self,
        model: &FaceModel3d,
        camera: &Camera,
        shape: Option<&Shape>,
        cold: bool,
        opts: &FitOptions,
    ) -> Option<Result<FrameFit>> {
        let Some(shape) = shape else {
            self.last = None;
            return None;
        };
        let warm = if cold { None } else { self.last.as_ref() };
        let r = pose_and_coeffs(model, camera, shape, self.k, opts, warm);
        if let Ok(f) = &r {
            self.last = Some(f.clone());
        }
        Some(r)
    }
}

/// Fits every frame of a track in order along one [`Chain`]. Per-frame numeric failures are
/// recorded in [`SequenceFit::failures`], not returned; an invalid request (k above the model's
/// bases, ...) is an error.
pub fn sequence(
    model: &FaceModel3d,
    camera: &Camera,
    shapes: &[Option<Shape>],
    k: usize,
    opts: &FitOptions,
) -> Result<SequenceFit> {
    validate(model, camera, k, opts)?;
    let mut out = SequenceFit::default();
    let mut chain = Chain::new(k);
    for (f, shape) in shapes.iter().enumerate() {
        match chain.step(model, camera, shape.as_ref(), false, opts) {
            None => out.frames.push(None),
            Some(Ok(fit)) => out.frames.push(Some(fit)),
            Some(Err(e @ Error::Invalid(_))) => return Err(e),
            Some(Err(e)) => {
                out.failures.push((f, e.to_string()));
                out.frames.push(None);
            }
        }
    }
    Ok(out)
}

/// Projects `shape3` (model space) through `pose` and `camera`: a synthetic 2D shape.
pub fn project_shape(camera: &Camera, pose: &Pose, shape3: &Shape3) -> Shape {
    let r = pose.rotation_d();
    let t = pose.translation_cm.as_dvec3();
    Shape(shape3.map(|p| {
        let uv = camera.project_d(r * p.as_dvec3() + t);
        Vec2::new(uv.x as f32, uv.y as f32)
    }))
}
