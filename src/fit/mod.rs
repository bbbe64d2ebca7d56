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

mod lm;
mod problem;

use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::face3d::{FaceModel3d, Shape3};
use crate::pose::{rotation, Pose};
use crate::shape::{Shape, N_POINTS};
use glam::{DMat3, DVec3, Vec2};
use lm::levenberg_marquardt;
use problem::{validate, Problem, Rotations};
use std::time::Instant;

/// The largest k the fixed-size solver takes (a factorised model has at most 21 bases).
pub const MAX_K: usize = 40;
const MAX_P: usize = 6 + MAX_K;

/// A point closer to the pinhole than this (cm) makes a step invalid: a face is never there,
/// and the projection blows up near z = 0.
const MIN_DEPTH_CM: f64 = 1.0;

/// How to fit one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FitOptions {
    /// Tikhonov weight λ on `Σ pⱼ² / σⱼ²`, in px² (0: the paper's unregularised fit).
    pub lambda: f32,
    /// Most Levenberg–Marquardt iterations (Jacobian evaluations).
    pub max_iters: u32,
    /// Stop once an accepted step lowers the cost by less than this fraction of it.
    pub tol: f64,
    /// The points to fit on (`None`: all 68), e.g. [`crate::eval::metrics::heldout_fit_mask`].
    pub mask: Option<[bool; N_POINTS]>,
    /// How the jaw contour's points are read.
    pub contour: ContourRule,
}

/// What the jaw contour's points (0–16) stand for.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ContourRule {
    /// Points fixed on the face, like every other landmark: the paper's fit, and right for
    /// markers or a scan's vertices (ICT's truth, the synthetic head's).
    Fixed,
    /// As 300-W annotates them, and so as every tracker trained on it finds them: on the face's
    /// silhouette. A contour point the head turns away from the camera has slid off its place on
    /// the face onto the cheek's outline; fitted as a fixed point it drags the pose toward the
    /// far side. Such points are left out: the fit solves without those the start's pose turns
    /// away (see [`turned_away_contour`]; none for a cold start) and solves again, from where it
    /// ended, when its own pose turns away others.
    #[default]
    Silhouette,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            lambda: 0.0,
            max_iters: 50,
            tol: 1e-6,
            mask: None,
            contour: ContourRule::default(),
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
    let warm_theta = warm.map(|w| {
        let mut theta = [0.0; MAX_P];
        for (a, v) in w.params().into_iter().take(6 + k).enumerate() {
            theta[a] = v;
        }
        theta
    });
    // With the silhouette rule the points to fit depend on the pose: a warm start takes the
    // previous pose's, a cold one all points; the solve is rerun only when its own pose leaves
    // out other points.
    let used = opts.mask.unwrap_or([true; N_POINTS]);
    let fitted_at = |theta: &[f64; MAX_P]| -> [bool; N_POINTS] {
        if opts.contour == ContourRule::Fixed {
            return used;
        }
        let (r, t) = pose_of(theta);
        let away = turned_away_contour(&model.shape(&coeffs_of(theta, k)), &r, t);
        std::array::from_fn(|i| used[i] && !away[i])
    };
    let with_mask = |mask: [bool; N_POINTS]| FitOptions {
        mask: Some(mask),
        ..*opts
    };
    let mask = warm_theta.as_ref().map_or(used, fitted_at);
    let mut problem = Problem::new(model, camera, shape2d, k, &with_mask(mask))?;
    let cold = |problem: &Problem| {
        levenberg_marquardt(problem, problem.initial_params()?, opts).map(|s| (s, false))
    };
    let solved = match warm_theta {
        Some(theta) if problem.cost(&theta).is_some() => {
            match levenberg_marquardt(&problem, theta, opts) {
                Ok(s) => Ok((s, true)),
                Err(_) => cold(&problem),
            }
        }
        _ => cold(&problem),
    };
    let (mut s, warm_started) = solved?;
    let settled = fitted_at(&s.theta);
    if settled != mask {
        let refit = Problem::new(model, camera, shape2d, k, &with_mask(settled))?;
        if let Ok(s2) = levenberg_marquardt(&refit, s.theta, opts) {
            s = lm::Solved {
                iterations: s.iterations + s2.iterations,
                ..s2
            };
            problem = refit;
        }
    }
    let reproj = problem
        .reprojection_cost(&s.theta)
        .ok_or_else(|| Error::Numeric {
            stage: "fit",
            msg: "the fitted face is not in front of the camera".into(),
        })?;
    let (r, t) = pose_of(&s.theta);
    let coeffs = coeffs_of(&s.theta, k);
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

fn pose_of(theta: &[f64]) -> (DMat3, DVec3) {
    (
        rotation(theta[0], theta[1], theta[2]),
        DVec3::new(theta[3], theta[4], theta[5]),
    )
}

fn coeffs_of(theta: &[f64], k: usize) -> Vec<f32> {
    theta[6..6 + k].iter().map(|p| *p as f32).collect()
}

/// How far past facing the camera edge-on (degrees) a contour point must be turned before it
/// counts as slid onto the silhouette: a point seen at a grazing angle is still about where the
/// annotators put it.
const CONTOUR_MARGIN_DEG: f64 = 10.0;

/// The jaw points (0–16) of `shape3` (model space) that the pose `r`, `t` turns away from the
/// camera: a contour point's outward direction is taken as horizontal in the face, from the
/// face's midline at the depth of the two ends of the jaw (0 and 16, which 300-W puts on the
/// frontal silhouette, so they face sideways); a point is turned away once that direction, in
/// the camera frame, faces the camera less than [`CONTOUR_MARGIN_DEG`] past edge-on, or for a
/// point about edge-on on the unturned face already (the ends of the jaw), once the turn has
/// taken it that much further.
pub fn turned_away_contour(shape3: &Shape3, r: &DMat3, t: DVec3) -> [bool; N_POINTS] {
    let p = |i: usize| shape3[i].as_dvec3();
    let mid_x = (27..=30).map(|i| p(i).x).sum::<f64>() / 4.0;
    let ref_z = 0.5 * (p(0).z + p(16).z);
    let grazing = CONTOUR_MARGIN_DEG.to_radians().sin();
    let mut away = [false; N_POINTS];
    for (i, a) in away.iter_mut().enumerate().take(17) {
        let q = p(i);
        let out = DVec3::new(q.x - mid_x, 0.0, q.z - ref_z).normalize_or_zero();
        let facing = -(*r * out).dot((*r * q + t).normalize_or_zero());
        // Unturned, as seen from the same place: up close the camera sees less of the sides.
        let frontal = -out.dot((q + t).normalize_or_zero());
        *a = facing < grazing.min(frontal - grazing);
    }
    away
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

/// Averages over the fitted frames of a [`SequenceFit`].
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SequenceSummary {
    pub fitted: usize,
    pub failed: usize,
    pub mean_rms: f64,
    pub mean_micros: f64,
    pub mean_iterations: f64,
}

impl SequenceFit {
    pub fn summary(&self) -> SequenceSummary {
        let fits: Vec<&FrameFit> = self.frames.iter().flatten().collect();
        let n = fits.len().max(1) as f64;
        let mean = |f: fn(&FrameFit) -> f64| fits.iter().map(|x| f(x)).sum::<f64>() / n;
        SequenceSummary {
            fitted: fits.len(),
            failed: self.failures.len(),
            mean_rms: mean(|f| f.rms_px as f64),
            mean_micros: mean(|f| f.micros as f64),
            mean_iterations: mean(|f| f.iterations as f64),
        }
    }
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
