//! Non-rigid structure from motion (paper §1.2): from 2D landmark tracks to a 3D mean shape S₀
//! and deformation bases S₁..S_m, in centimetres.
//!
//! The model: each frame's centred 2D shape is `W_f = s_f R_f (S₀ + Σᵢ pᵢᶠ Sᵢ)` with `R_f` the
//! first two rows of a rotation and `s_f` the weak-perspective scale. Stacking F frames gives
//! `W = M B` (2F x 68) with rank at most 3(m + 1).
//!
//! Two methods, chosen by [`Method`]:
//! - [`Method::Paper`]: the paper's closed form (`bases/paper.rs`). Rank-3(m+1) SVD, the corrective
//!   matrix G from the rotation constraints `|i|² = |j|²`, `i·j = 0` by least squares (past
//!   its rotation triple as [`PaperCompletion`] says), then `B = G⁻¹ B̃`. Its failure modes are
//!   reported in [`Diagnostics`].
//! - [`Method::Robust`]: a rigid Tomasi–Kanade start, then EM on a probabilistic PCA shape
//!   model with orthonormal rotations (`bases/robust.rs`, after Torresani, Hertzmann & Bregler 2008).
//!
//! Both end the same way (`bases/gauge.rs`): bases ordered by the variance they explain, each of unit
//! norm with its coefficient variance kept; S₀ in an upright frontal frame (x = 0 its plane of
//! left-right symmetry, x toward image right; y down, in the plane of the eye and mouth corners,
//! which faces the camera; the nose toward −z, resolving the depth reflection); metric scale
//! from a mean outer-eye-corner distance of 9 cm. The robust method's bases can also be
//! anchored on the skull points ([`Options::skull_anchor`]).
//!
//! ```no_run
//! use facetrace::bases::{self, Measurements, Method};
//! # let shapes: Vec<Option<facetrace::shape::Shape>> = vec![];
//! let w = Measurements::from_shapes(&shapes)?;
//! let rec = bases::factorize(&w, 10, Method::Robust, &mut |p| eprintln!("{} {:.0}%", p.stage, 100.0 * p.fraction))?;
//! rec.model.save("bases.ftb".as_ref())?;
//! # Ok::<(), facetrace::Error>(())
//! ```

mod evaluate;
mod gauge;
mod measurement;
mod paper;
mod perspective;
mod rigid;
mod robust;
pub mod synthetic;

pub use evaluate::{score, Score};
pub use measurement::Measurements;

use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::face3d::{FaceModel3d, Shape3};
use crate::shape::{Shape, N_POINTS};
use glam::Mat3;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// The largest m the paper's method allows: a centred 68-point W has rank at most 67, and
/// 3(m + 1) ≤ 67.
pub const PAPER_MAX_BASES: usize = (N_POINTS - 1) / 3 - 1;
/// The largest m the robust method allows: the dimension of 68-point 3D shapes modulo
/// rotation, translation and scale (3·68 − 7).
pub const ROBUST_MAX_BASES: usize = 3 * N_POINTS - 7;

/// The perspective correction stops when its largest point move falls below this, pixels.
pub const PERSPECTIVE_TOLERANCE_PX: f64 = 0.05;

/// Which factorisation to run (robust by default).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum Method {
    /// SVD + corrective matrix from the rotation constraints (the paper's method).
    Paper,
    /// Rigid start + EM-PPCA with orthonormal rotations.
    #[default]
    Robust,
}

/// `name()` (the command line's word), `FromStr` and `Display` for an enum of named variants.
macro_rules! named {
    ($ty:ident, $what:literal, $($variant:ident => $name:literal),+) => {
        impl $ty {
            pub fn name(self) -> &'static str {
                match self {
                    $($ty::$variant => $name,)+
                }
            }
        }

        impl std::str::FromStr for $ty {
            type Err = String;
            fn from_str(s: &str) -> std::result::Result<$ty, String> {
                match s {
                    $($name => Ok($ty::$variant),)+
                    other => Err(format!(
                        "unknown {} {other:?} (expected {})",
                        $what,
                        [$($name),+].join(" or ")
                    )),
                }
            }
        }

        impl std::fmt::Display for $ty {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.name())
            }
        }
    };
}

named!(Method, "method", Paper => "paper", Robust => "robust");

/// How the paper's method completes the corrective matrix G past its rotation triple (see
/// `bases/paper.rs`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum PaperCompletion {
    /// The frames' rotations from the triple, then the coefficient series and the shapes by
    /// least squares in W's row space (well posed on real tracks).
    #[default]
    RotationsFirst,
    /// Every other triple from the null space of the block constraints (ill-conditioned with
    /// noise: the shapes scale noise up; kept to show why).
    NullSpace,
}

named!(
    PaperCompletion,
    "completion",
    RotationsFirst => "rotations-first",
    NullSpace => "null-space"
);

/// A flag another thread raises to stop a factorisation: it is checked at every EM or LM
/// iteration and between the passes of the perspective correction, and the factorisation then
/// returns [`Error::Cancelled`]. Clones share the flag; two flags are equal when they are the
/// same flag.
#[derive(Clone, Debug, Default)]
pub struct CancelFlag(Arc<AtomicBool>);

impl CancelFlag {
    pub fn cancel(&self) {
        self.0.store(true, Ordering::Relaxed);
    }

    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }

    /// `Err(Cancelled)` once the flag is raised.
    pub(crate) fn check(&self) -> Result<()> {
        if self.is_cancelled() {
            Err(Error::Cancelled("nrsfm"))
        } else {
            Ok(())
        }
    }
}

/// A flag raised elsewhere (the app's background tasks have one each).
impl From<Arc<AtomicBool>> for CancelFlag {
    fn from(flag: Arc<AtomicBool>) -> CancelFlag {
        CancelFlag(flag)
    }
}

impl PartialEq for CancelFlag {
    fn eq(&self, other: &CancelFlag) -> bool {
        Arc::ptr_eq(&self.0, &other.0)
    }
}

/// Tuning that rarely needs changing.
#[derive(Clone, Debug, PartialEq)]
pub struct Options {
    /// The most iterations of the robust method's EM (and of the paper's G fit).
    pub max_iterations: usize,
    /// The robust method stops when an EM iteration turns the frames' rotations by less than
    /// this many degrees on average (after removing the turn common to all frames, which is a
    /// gauge).
    pub tolerance: f64,
    /// Robust method: weight of the zero-mean Gaussian prior on the bases' entries (a ridge on
    /// the bases in the shape M-step), as a fraction of the mean diagonal of that step's
    /// system (so it is relative to the data's weight, whatever F and the image scale).
    /// Without it EM overfits depth: more iterations raise the reprojection fit and the 3D
    /// error together. 0 turns it off.
    pub basis_prior: f64,
    /// Robust method: anchor the bases on the skull ([`crate::shape::SKULL_POINTS`]), taking
    /// out of each basis the small rigid motion it gives those points and turning each frame's
    /// rotation by it instead. A factorisation cannot tell a turn of the head from a
    /// deformation that turns the whole face, and without the anchor its bases carry some of
    /// the head's rotation, so a fit reads expressions (a jaw opening) as a nod. The first k
    /// bases and a rotation reach the same shapes either way, for every k. For landmarks fixed
    /// on the face (ICT: the fit's pose error with the sequence's own bases falls from 1.51° to
    /// 1.20°); off by default (the paper, and the shipped model), because in tracked faces the
    /// contour points sit on the silhouette, and anchoring on them puts the tracker's contour
    /// errors into the pose (the demo clip: 2.74° to 3.64°). The paper's method is never
    /// anchored (see the gauge step).
    pub skull_anchor: bool,
    /// Paper's method: how G is completed past its rotation triple.
    pub paper_completion: PaperCompletion,
    /// Mean outer-eye-corner distance (points 36 and 45) the result is scaled to, cm.
    pub eye_distance_cm: f64,
    /// Provenance text for the model; empty for a generic one naming the method and data size.
    pub provenance: String,
    /// The camera the measurements were taken with. With one, W is corrected for perspective
    /// and factorised again, `perspective_passes` times (`bases/perspective.rs`); without one (the
    /// paper), weak perspective is assumed throughout.
    pub camera: Option<Camera>,
    /// The most passes of the perspective correction when `camera` is given; they stop
    /// earlier once no point moves by more than [`PERSPECTIVE_TOLERANCE_PX`].
    pub perspective_passes: usize,
    /// Raised by the caller to stop early.
    pub cancel: CancelFlag,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            max_iterations: 60,
            tolerance: 0.02,
            basis_prior: 0.2,
            skull_anchor: false,
            paper_completion: PaperCompletion::default(),
            eye_distance_cm: 9.0,
            provenance: String::new(),
            camera: None,
            perspective_passes: 8,
            cancel: CancelFlag::default(),
        }
    }
}

/// A progress report: the stage, and how far through the whole run (0..=1).
#[derive(Clone, Debug, PartialEq)]
pub struct Progress {
    pub stage: String,
    pub fraction: f64,
}

/// What went right or wrong, stage by stage.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct Diagnostics {
    /// Singular values of W, largest first.
    pub singular_values: Vec<f64>,
    /// The rank the method factorised W at: 3(m + 1) for the paper's method, 3 for the robust
    /// method's rigid start.
    pub rank: usize,
    /// RMS over frames of the normalised rotation-constraint residual
    /// `sqrt(((|i|² − |j|²)² + (2 i·j)²)) / (|i|² + |j|²)` of the corrective matrix's rotation
    /// part (0 when every frame's rows are exactly a scaled rotation).
    pub g_fit_residual: f64,
    /// Paper's method: the m + 1 smallest and the next eigenvalue of the system that completes
    /// G (every column triple of M̃G a multiple of the frame's rotation), relative: divided by
    /// the largest ([`PaperCompletion::NullSpace`]), or the share of each coefficient series'
    /// blocks outside W's column space ([`PaperCompletion::RotationsFirst`]). The first m + 1
    /// near 0 and the next clearly not: G is well determined.
    pub completion_eigenvalues: Vec<f64>,
    /// Paper's method: condition number of G.
    pub g_condition: f64,
    /// The rigid start's Q needed clipping to be positive definite.
    pub q_clipped: bool,
    /// RMS reprojection error of the result over all frames and points, pixels.
    pub reprojection_rms_px: f64,
    /// Robust method: the estimated noise standard deviation, pixels.
    pub noise_px: f64,
    /// Iterations run (EM for the robust method, LM for the paper's G fit), over all the
    /// passes of the perspective correction.
    pub iterations: usize,
    /// Share of the deformation variance each basis explains (sums to 1 when m > 0).
    pub variance_share: Vec<f64>,
    /// The face had to be mirrored in depth to point its nose toward the camera.
    pub reflected: bool,
    /// Anything else worth knowing, in words.
    pub notes: Vec<String>,
}

/// The result of [`factorize`].
#[derive(Clone, Debug, PartialEq)]
pub struct Reconstruction {
    /// S₀ and the bases in cm, in the face's own upright frontal frame (see the module
    /// documentation), with the coefficient variances and a provenance string.
    pub model: FaceModel3d,
    pub method: Method,
    /// For each reconstructed frame, its index in the input (lost frames were skipped).
    pub frames: Vec<usize>,
    /// Per frame: the camera-from-model rotation (its first two rows project).
    pub rotations: Vec<Mat3>,
    /// Per frame: weak-perspective scale, pixels per cm.
    pub scales: Vec<f32>,
    /// Per frame: the coefficient of each basis (cm; the bases have unit norm).
    pub coefficients: Vec<Vec<f32>>,
    pub diagnostics: Diagnostics,
}

impl Reconstruction {
    /// The reconstructed 3D shape of frame `i` (an index into `frames`), cm, model frame.
    pub fn frame_shape(&self, i: usize) -> Shape3 {
        self.model.shape(&self.coefficients[i])
    }
}

/// [`factorize_with`] with the default [`Options`].
pub fn factorize(
    w: &Measurements,
    bases: usize,
    method: Method,
    progress: &mut dyn FnMut(Progress),
) -> Result<Reconstruction> {
    factorize_with(w, bases, method, &Options::default(), progress)
}

/// The most bases `method` can factorise from `frames` frames: the caps and frame counts
/// [`factorize_with`] checks, turned around.
pub fn most_bases(method: Method, frames: usize) -> usize {
    match method {
        Method::Paper => PAPER_MAX_BASES.min((frames / 3).saturating_sub(1)),
        Method::Robust => ROBUST_MAX_BASES.min(frames.saturating_sub(2)),
    }
}

/// Builds `bases` deformation bases (m) and the mean shape from W by `method`.
///
/// Errors, before any work: m above the method's cap ([`PAPER_MAX_BASES`],
/// [`ROBUST_MAX_BASES`]); too few frames (the paper's method needs 3(m + 1), the robust one
/// m + 2, both at least 4); and from the numbers: W of rank below 3(m + 1) for the paper's
/// method, views too alike to recover depth, a singular G, or a divergence.
pub fn factorize_with(
    w: &Measurements,
    bases: usize,
    method: Method,
    opts: &Options,
    progress: &mut dyn FnMut(Progress),
) -> Result<Reconstruction> {
    let frames = w.num_frames();
    let (cap, needed) = match method {
        Method::Paper => (PAPER_MAX_BASES, (3 * (bases + 1)).max(4)),
        Method::Robust => (ROBUST_MAX_BASES, (bases + 2).max(4)),
    };
    if bases > cap {
        return Err(Error::Invalid(match method {
            Method::Paper => format!(
                "nrsfm paper method: {bases} bases need rank 3(m+1) = {}, but a centred \
                 {N_POINTS}-point W has rank at most {}: use at most {cap} bases",
                3 * (bases + 1),
                N_POINTS - 1
            ),
            Method::Robust => format!("nrsfm robust method: {bases} bases, at most {cap}"),
        }));
    }
    if frames < needed {
        return Err(Error::Invalid(format!(
            "nrsfm {method} method with {bases} bases needs at least {needed} frames, got {frames}"
        )));
    }
    if !(opts.eye_distance_cm.is_finite() && opts.eye_distance_cm > 0.0) {
        return Err(Error::Invalid(format!(
            "nrsfm: eye distance {} cm must be positive",
            opts.eye_distance_cm
        )));
    }
    // The share of the progress bar the spectrum of W takes.
    const SPECTRUM_FRACTION: f64 = 0.02;
    let singular_values = w.singular_values();
    progress(Progress {
        stage: "spectrum of W".into(),
        fraction: SPECTRUM_FRACTION,
    });
    let passes = 1 + opts.camera.map_or(0, |_| opts.perspective_passes);
    let mut pass_progress = |pass: usize, p: Progress| {
        progress(Progress {
            stage: if passes > 1 {
                format!("pass {} of {passes}: {}", pass + 1, p.stage)
            } else {
                p.stage
            },
            fraction: SPECTRUM_FRACTION
                + (1.0 - SPECTRUM_FRACTION) * (pass as f64 + p.fraction) / passes as f64,
        })
    };
    // One factorisation of `w`. A later pass of the perspective correction starts the robust
    // method's EM from the previous pass's fit (W changes little between passes) and keeps
    // the rigid start's diagnostics of the first.
    let once = |w: &Measurements,
                start: Option<(&RawFit, &Diagnostics)>,
                progress: &mut dyn FnMut(Progress)|
     -> Result<(Reconstruction, RawFit)> {
        let mut diag = match start {
            Some((_, d)) => Diagnostics {
                notes: Vec::new(),
                ..d.clone()
            },
            None => Diagnostics {
                singular_values: singular_values.clone(),
                ..Diagnostics::default()
            },
        };
        let raw = match method {
            Method::Paper => paper::factorize(w, bases, opts, &mut diag, progress)?,
            Method::Robust => {
                let start = start.map(|(raw, _)| raw);
                robust::factorize(w, bases, opts, &mut diag, progress, start)?
            }
        };
        Ok((gauge::finish(w, raw.clone(), method, opts, diag)?, raw))
    };
    let (mut rec, mut raw) = once(w, None, &mut |p| pass_progress(0, p))?;
    if let Some(camera) = &opts.camera {
        // Each pass must lower the full-perspective reprojection error against the original
        // measurements; a pass that does not (a poor reconstruction's depths can mislead the
        // correction) is dropped and the correction stops there.
        let mut input = w.clone();
        let mut best = perspective::reprojection_rms(w, &input, &rec, camera);
        let mut errors = vec![format!("{best:.3}")];
        let mut stop = "the passes ran out";
        let mut iterations = rec.diagnostics.iterations;
        for pass in 1..passes {
            opts.cancel.check()?;
            let (next, moved) = perspective::corrected(w, &rec, camera, &input);
            if moved < PERSPECTIVE_TOLERANCE_PX {
                stop = "converged";
                break;
            }
            let (candidate, candidate_raw) =
                once(&next, Some((&raw, &rec.diagnostics)), &mut |p| {
                    pass_progress(pass, p)
                })?;
            iterations += candidate.diagnostics.iterations;
            let error = perspective::reprojection_rms(w, &next, &candidate, camera);
            errors.push(format!("{error:.3}"));
            let improved = error < best;
            if improved {
                (input, rec, raw) = (next, candidate, candidate_raw);
            }
            if error > best * (1.0 - 1e-3) {
                stop = if improved {
                    "converged"
                } else {
                    "the last pass did not lower it and was dropped"
                };
                break;
            }
            best = error;
        }
        rec.diagnostics.iterations = iterations;
        rec.diagnostics.notes.push(format!(
            "perspective correction (fx {:.0} px): perspective reprojection RMS per pass, \
             uncorrected first: {} px; {stop}. The reprojection RMS above is against the \
             corrected W",
            camera.fx,
            errors.join(", ")
        ));
    }
    progress(Progress {
        stage: "done".into(),
        fraction: 1.0,
    });
    Ok(rec)
}

/// Each shape followed by its mirror image (left and right swapped, [`Shape::mirrored`]): a
/// mirrored face is a face too, and the pairs tell the factorisation that faces are nearly
/// symmetric. The mirror is about the image column `axis_x` when given (the principal point's,
/// so that the same perspective camera sees the mirrored scene), else about each shape's own
/// centroid (the same thing under weak perspective). A lost frame stays lost, twice.
pub fn with_mirror_images(shapes: &[Option<Shape>], axis_x: Option<f32>) -> Vec<Option<Shape>> {
    shapes
        .iter()
        .flat_map(|s| {
            let m = s.map(|s| s.mirrored(axis_x.unwrap_or_else(|| s.centroid().x)));
            [*s, m]
        })
        .collect()
}

/// Builds W from `shapes` (lost frames `None`) and runs [`factorize`].
pub fn factorize_shapes(
    shapes: &[Option<Shape>],
    bases: usize,
    method: Method,
    progress: &mut dyn FnMut(Progress),
) -> Result<Reconstruction> {
    let w = Measurements::from_shapes(shapes)?;
    factorize(&w, bases, method, progress)
}

/// How a 3D model is made from 2D shapes, beyond the data and m: the method, and what is done
/// to the data first (default: the robust method, neither mirror images nor the skull anchor,
/// as the paper).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Recipe {
    pub method: Method,
    /// Add every shape's mirror image ([`with_mirror_images`]).
    pub mirror: bool,
    /// Anchor the bases on the skull points ([`Options::skull_anchor`]).
    pub skull_anchor: bool,
}

impl Recipe {
    /// The model with `m` bases factorised from `shapes` (lost frames `None`), corrected for
    /// perspective with `camera` when given (mirrored about its principal point's column);
    /// `what` names the data in the model's provenance.
    pub fn model(
        &self,
        shapes: &[Option<Shape>],
        m: usize,
        what: &str,
        camera: Option<Camera>,
    ) -> Result<FaceModel3d> {
        let mirrored;
        let shapes = if self.mirror {
            mirrored = with_mirror_images(shapes, camera.map(|c| c.cx));
            &mirrored
        } else {
            shapes
        };
        let w = Measurements::from_shapes(shapes)?;
        let opts = Options {
            provenance: format!(
                "NRSfM ({}{}{}{}) of {what}, {m} bases",
                self.method,
                if camera.is_some() {
                    ", perspective-corrected"
                } else {
                    ""
                },
                if self.mirror {
                    ", with mirror images"
                } else {
                    ""
                },
                if self.skull_anchor {
                    ", skull-anchored"
                } else {
                    ""
                }
            ),
            camera,
            skull_anchor: self.skull_anchor,
            ..Options::default()
        };
        Ok(factorize_with(&w, m, self.method, &opts, &mut |_| {})?.model)
    }
}

/// The factorisation before the gauge is fixed: per-frame motion and a linear shape model.
#[derive(Clone)]
pub(crate) struct RawFit {
    /// Proper rotations; rows 0 and 1 project.
    pub rotations: Vec<glam::DMat3>,
    pub scales: Vec<f64>,
    pub mean: [glam::DVec3; N_POINTS],
    pub bases: Vec<[glam::DVec3; N_POINTS]>,
    /// Per frame, one coefficient per basis.
    pub coeffs: Vec<Vec<f64>>,
    /// The mean posterior covariance of the coefficients (EM), added to their spread when
    /// the bases are reordered by variance.
    pub coeff_cov: Option<nalgebra::DMatrix<f64>>,
}
