//! One frame's fitting problem: the residuals of the projected model against the tracked
//! points, their analytic Jacobian, and the normal equations the solver steps on.

// `!(x > y)` is used on purpose throughout: it is also true for NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use super::{FitOptions, MAX_K, MAX_P, MIN_DEPTH_CM};
use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::face3d::FaceModel3d;
use crate::pose::{angles_of, drot_x, drot_y, drot_z, from_rows, rot_x, rot_y, rot_z};
use crate::shape::{Shape, N_POINTS};
use glam::{DMat3, DVec2, DVec3};

/// The fitting problem of one frame, gathered into a flat layout over the used points.
pub(super) struct Problem {
    pub(super) k: usize,
    pub(super) n_pts: usize,
    pub(super) cam: [f64; 4],
    pub(super) obs: [DVec2; N_POINTS],
    pub(super) mean: [DVec3; N_POINTS],
    /// Point-major: `bases[i * k + j]` is basis j at used point i.
    pub(super) bases: Vec<DVec3>,
    /// λ / σⱼ² per coefficient.
    pub(super) prior: [f64; MAX_K],
}

/// Rotation and its three partial derivatives at one parameter vector.
pub(super) struct Rotations {
    pub(super) r: DMat3,
    pub(super) d: [DMat3; 3],
}

impl Rotations {
    pub(super) fn at(theta: &[f64]) -> Rotations {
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
    pub(super) fn new(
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

    pub(super) fn n_params(&self) -> usize {
        6 + self.k
    }

    /// Model-space position of used point i.
    #[inline]
    pub(super) fn model_point(&self, theta: &[f64], i: usize) -> DVec3 {
        let mut y = self.mean[i];
        let b = &self.bases[i * self.k..(i + 1) * self.k];
        for (bj, pj) in b.iter().zip(&theta[6..6 + self.k]) {
            y += *bj * *pj;
        }
        y
    }

    pub(super) fn prior_cost(&self, theta: &[f64]) -> f64 {
        (0..self.k)
            .map(|j| self.prior[j] * theta[6 + j] * theta[6 + j])
            .sum()
    }

    /// Sum of squared reprojection residuals (no prior), or None when a point is behind or at
    /// the camera or a number is not finite.
    pub(super) fn reprojection_cost(&self, theta: &[f64]) -> Option<f64> {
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

    pub(super) fn cost(&self, theta: &[f64]) -> Option<f64> {
        Some(self.reprojection_cost(theta)? + self.prior_cost(theta))
    }

    /// The residual (u, v) of used point i and its two Jacobian rows over `[α, β, γ, T, p]`,
    /// written into `ju`, `jv` (length `6 + k`). None when the point is not in front of the
    /// camera.
    #[inline]
    pub(super) fn point_rows(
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
    pub(super) fn normal_equations(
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
    pub(super) fn initial_params(&self) -> Result<[f64; MAX_P]> {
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

pub(super) fn validate(
    model: &FaceModel3d,
    camera: &Camera,
    k: usize,
    opts: &FitOptions,
) -> Result<()> {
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
