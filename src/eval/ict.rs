//! The ICT Face Model Light landmarks (`../shared/data/ict68/ict68.json`) and a sampler of
//! synthetic face sequences with exact 3D truth, for evaluating non-rigid structure from motion
//! and the per-frame 3D fit against shapes nobody here designed.
//!
//! The file's model space has +x toward the subject's left, +y up and +z out of the face. On
//! loading, every point `(x, y, z)` becomes `(x, −y, −z)`, a half turn about x (a proper
//! rotation, not a mirror), so the model lives in the camera-frame convention of
//! [`crate::face3d`]: x toward image right, y down, z away from the camera, the nose tip toward
//! −z. Units stay centimetres.
//!
//! A sequence is one person (random identity weights) making smooth random expressions under a
//! smooth head-pose path, seen by a camera ([`sample_sequence`]). Everything is a deterministic
//! function of [`SequenceConfig::seed`].
//!
//! ```no_run
//! use facetrace::eval::ict::{IctModel, Projection, SequenceConfig, sample_sequence};
//! let model = IctModel::load("../shared/data/ict68/ict68.json".as_ref())?;
//! let cfg = SequenceConfig { frames: 300, noise_px: 0.5, projection: Projection::Perspective,
//!     ..SequenceConfig::default() };
//! let seq = sample_sequence(&model, &cfg)?;
//! let (shape2d, truth3d, rotation) = (&seq.frames[0].shape2d, &seq.frames[0].truth, seq.frames[0].rotation);
//! # Ok::<(), facetrace::Error>(())
//! ```

use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::face3d::Shape3;
use crate::shape::{Shape, N_POINTS};
use glam::{DMat3, DVec3, Mat3, Vec2, Vec3};
use std::collections::BTreeMap;
use std::path::Path;

/// The ICT landmark model in camera-frame axes (see the module docs), centimetres.
#[derive(Clone, Debug, PartialEq)]
pub struct IctModel {
    /// The neutral face. Its origin is ICT's (inside the head, behind the face), not the
    /// landmarks' centroid: heads turn about a point behind the face.
    pub neutral: Shape3,
    /// Identity PCA modes, offsets from `neutral`; weights of order 1 (unit variance).
    pub identity_modes: Vec<Shape3>,
    /// Expression blendshapes, offsets from `neutral`; weights in [0, 1].
    pub expressions: Vec<Shape3>,
    /// The blendshape names (`jawOpen`, `mouthSmile_L`, ...), in the order of `expressions`
    /// (alphabetical).
    pub expression_names: Vec<String>,
    /// The file's `source` line (origin and licence).
    pub source: String,
}

#[derive(serde::Deserialize)]
struct IctJson {
    #[serde(default)]
    source: String,
    neutral: Vec<Vec<f64>>,
    identity_modes: BTreeMap<String, Vec<Vec<f64>>>,
    expressions: BTreeMap<String, Vec<Vec<f64>>>,
}

impl IctModel {
    /// Loads `ict68.json`.
    pub fn load(path: &Path) -> Result<IctModel> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        IctModel::from_json_str(&text, path)
    }

    /// Parses the text of `ict68.json`; `path` only names the input in errors.
    pub fn from_json_str(text: &str, path: &Path) -> Result<IctModel> {
        let bad = |msg: String| Error::Model {
            path: path.to_path_buf(),
            kind: "ICT landmark model",
            msg,
        };
        let json: IctJson = serde_json::from_str(text).map_err(|e| bad(e.to_string()))?;
        let convert = |what: &str, pts: &[Vec<f64>]| -> Result<Shape3> {
            if pts.len() != N_POINTS {
                return Err(bad(format!(
                    "{what} has {} points, expected {N_POINTS}",
                    pts.len()
                )));
            }
            let mut s = [Vec3::ZERO; N_POINTS];
            for (i, p) in pts.iter().enumerate() {
                if p.len() != 3 || p.iter().any(|v| !v.is_finite()) {
                    return Err(bad(format!(
                        "{what} point {i} is not 3 finite numbers: {p:?}"
                    )));
                }
                // ICT (left, up, toward camera) -> camera frame (right in the image, down, away).
                s[i] = Vec3::new(p[0] as f32, -p[1] as f32, -p[2] as f32);
            }
            Ok(s)
        };
        let neutral = convert("neutral", &json.neutral)?;
        let identity_modes = json
            .identity_modes
            .iter()
            .map(|(k, v)| convert(k, v))
            .collect::<Result<Vec<_>>>()?;
        let mut expressions = Vec::new();
        let mut expression_names = Vec::new();
        for (k, v) in &json.expressions {
            expressions.push(convert(k, v)?);
            expression_names.push(k.clone());
        }
        if expressions.is_empty() {
            return Err(bad("no expressions".into()));
        }
        Ok(IctModel {
            neutral,
            identity_modes,
            expressions,
            expression_names,
            source: json.source,
        })
    }

    /// `neutral + Σ identity[i]·identity_modes[i] + Σ expression[j]·expressions[j]`; missing
    /// trailing weights count as zero, extra ones are ignored.
    pub fn face(&self, identity: &[f32], expression: &[f32]) -> Shape3 {
        let mut s = self.neutral;
        let terms = self
            .identity_modes
            .iter()
            .zip(identity)
            .chain(self.expressions.iter().zip(expression));
        for (mode, &w) in terms {
            if w != 0.0 {
                for (p, d) in s.iter_mut().zip(mode.iter()) {
                    *p += w * *d;
                }
            }
        }
        s
    }
}

/// How the 3D face becomes 2D landmarks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Projection {
    /// Scaled orthographic: `u = c + (f / z̄)·(x, y)` with z̄ the depth of the face's centroid in
    /// that frame (the model NRSfM assumes).
    Weak,
    /// The pinhole camera `u = c + f·(x, y)/z`.
    Perspective,
}

impl Projection {
    pub fn name(self) -> &'static str {
        match self {
            Projection::Weak => "weak",
            Projection::Perspective => "perspective",
        }
    }
}

/// What to sample. Angles are half-ranges: yaw swings within ±`yaw_deg`, and the path is scaled
/// so that it reaches the limit once in the sequence.
#[derive(Clone, Debug, PartialEq)]
pub struct SequenceConfig {
    /// Number of frames F.
    pub frames: usize,
    /// Seed of the sampler; the same config gives the same sequence, bit for bit.
    pub seed: u64,
    /// Standard deviation of the identity weights (the modes are unit-variance PCA modes).
    pub identity_sigma: f32,
    /// Scale of the expression activity: each blendshape weight is
    /// `clamp((x(t) − threshold) / ramp, 0, 1)` for a smooth unit-variance path x(t), so with
    /// the defaults a blendshape is active about a fifth of the time and fully on about 2 % of
    /// the time (several overlap, as in speech and expressions).
    pub expression_threshold: f32,
    /// See `expression_threshold`.
    pub expression_ramp: f32,
    /// Typical period of expression changes, frames (25 frames = 1 s at 25 fps).
    pub expression_period: f32,
    /// Head pose limits in degrees: rotation `R = R_z(roll) R_x(pitch) R_y(yaw)`.
    pub yaw_deg: f32,
    pub pitch_deg: f32,
    pub roll_deg: f32,
    /// Typical period of head motion, frames.
    pub pose_period: f32,
    /// Translation limits of the head in cm (x, y, and z about `distance_cm`).
    pub translation_cm: Vec3,
    /// Distance from the camera to the head's origin, cm.
    pub distance_cm: f32,
    /// Width of the neutral face's landmark box on the image at `distance_cm`, pixels; sets the
    /// focal length.
    pub face_width_px: f32,
    /// Image size in pixels (the principal point is its centre).
    pub image_size: (u32, u32),
    pub projection: Projection,
    /// Standard deviation of the Gaussian noise added to each landmark coordinate, pixels.
    pub noise_px: f32,
}

impl Default for SequenceConfig {
    fn default() -> Self {
        SequenceConfig {
            frames: 300,
            seed: 1,
            identity_sigma: 1.0,
            expression_threshold: 0.8,
            expression_ramp: 1.2,
            expression_period: 50.0,
            yaw_deg: 45.0,
            pitch_deg: 25.0,
            roll_deg: 15.0,
            pose_period: 120.0,
            translation_cm: Vec3::new(3.0, 2.0, 5.0),
            distance_cm: 60.0,
            face_width_px: 200.0,
            image_size: (640, 480),
            projection: Projection::Weak,
            noise_px: 0.0,
        }
    }
}

/// One sampled frame.
#[derive(Clone, Debug, PartialEq)]
pub struct SequenceFrame {
    /// The 2D landmarks, pixels (0-based), noise included.
    pub shape2d: Shape,
    /// The 3D truth in model coordinates (camera-frame axes, cm, ICT origin): the shape before
    /// the head pose.
    pub truth: Shape3,
    /// Camera-from-model rotation: a camera-frame point is `rotation · truth + translation`.
    pub rotation: Mat3,
    /// Camera-frame translation of the model origin, cm.
    pub translation: Vec3,
    /// (yaw, pitch, roll) in degrees.
    pub angles_deg: [f32; 3],
    /// The expression weights, in [`IctModel::expression_names`] order.
    pub expression: Vec<f32>,
}

/// A sampled sequence: one person, F frames.
#[derive(Clone, Debug, PartialEq)]
pub struct Sequence {
    pub frames: Vec<SequenceFrame>,
    /// The identity weights of the person.
    pub identity: Vec<f32>,
    /// The camera (for the weak projection too: its focal length and principal point).
    pub camera: Camera,
    pub projection: Projection,
    pub noise_px: f32,
}

impl Sequence {
    /// The 2D shapes, as NRSfM takes them (every frame present).
    pub fn shapes2d(&self) -> Vec<Option<Shape>> {
        self.frames.iter().map(|f| Some(f.shape2d)).collect()
    }
}

/// Projects a model-frame shape: `X = R·S + T` in the camera frame, then `projection`.
pub fn project(
    camera: &Camera,
    projection: Projection,
    rotation: &Mat3,
    translation: Vec3,
    shape: &Shape3,
) -> Shape {
    let cam: Vec<DVec3> = shape
        .iter()
        .map(|p| rotation.as_dmat3() * p.as_dvec3() + translation.as_dvec3())
        .collect();
    let mean_z = cam.iter().map(|p| p.z).sum::<f64>() / N_POINTS as f64;
    let (fx, fy, cx, cy) = (
        camera.fx as f64,
        camera.fy as f64,
        camera.cx as f64,
        camera.cy as f64,
    );
    let mut out = Shape::default();
    for (o, p) in out.0.iter_mut().zip(&cam) {
        let z = match projection {
            Projection::Weak => mean_z,
            Projection::Perspective => p.z,
        };
        *o = Vec2::new((fx * p.x / z + cx) as f32, (fy * p.y / z + cy) as f32);
    }
    out
}

/// A 3D face model by PCA of ICT landmark shapes: `people` sampled people (random identities,
/// seeds `seed..seed + people`), each making `frames` random expressions, every shape centred
/// on its centroid; S₀ their mean, S₁..S_m the top principal directions (unit norm over the 204
/// coordinates), variances the PCA eigenvalues (cm²). Built from 3D truth, so it is an
/// oracle-quality stand-in for bases factorised from 2D tracks.
pub fn pca_model(
    ict: &IctModel,
    people: usize,
    frames: usize,
    m: usize,
    seed: u64,
) -> Result<crate::face3d::FaceModel3d> {
    let mut shapes = Vec::with_capacity(people * frames);
    for person in 0..people as u64 {
        let cfg = SequenceConfig {
            frames,
            seed: seed + person,
            projection: Projection::Perspective,
            ..SequenceConfig::default()
        };
        shapes.extend(sample_sequence(ict, &cfg)?.frames.iter().map(|f| f.truth));
    }
    Ok(crate::face3d::FaceModel3d::pca(
        &shapes,
        m,
        format!(
            "PCA of ICT-68 3D landmark truth: {people} people (seeds {seed}..{}), {frames} \
             random expressions each, {m} bases",
            seed + people as u64 - 1
        ),
    ))
}

/// An NRSfM model of ICT people a test never sees: `people` sequences (seeds
/// `seed..seed + people`) of `frames` frames each, projected with full perspective and 0.5 px
/// noise, stacked into one W (several people in one factorisation, as the paper trains);
/// corrected for perspective with their camera when `correct`.
pub fn nrsfm_model(
    ict: &IctModel,
    people: usize,
    frames: usize,
    m: usize,
    seed: u64,
    correct: bool,
    recipe: crate::bases::Recipe,
) -> Result<crate::face3d::FaceModel3d> {
    let mut shapes = Vec::with_capacity(people * frames);
    let mut camera = None;
    for person in 0..people as u64 {
        let cfg = SequenceConfig {
            frames,
            seed: seed + person,
            projection: Projection::Perspective,
            noise_px: 0.5,
            ..SequenceConfig::default()
        };
        let seq = sample_sequence(ict, &cfg)?;
        camera = Some(seq.camera);
        shapes.extend(seq.shapes2d());
    }
    let what = format!(
        "{people} ICT training people (seeds {seed}..{}), {frames} frames each, perspective, 0.5 px noise",
        seed + people as u64 - 1
    );
    recipe.model(&shapes, m, &what, camera.filter(|_| correct))
}

/// Samples a sequence from the ICT model. Errors only for a config that cannot be met (no
/// frames, a non-positive distance or face size, a negative noise level, or a head that would
/// reach the camera).
pub fn sample_sequence(model: &IctModel, cfg: &SequenceConfig) -> Result<Sequence> {
    let positive = |v: f32| v.is_finite() && v > 0.0;
    if cfg.frames == 0 {
        return Err(Error::Invalid(
            "ICT sequence: frames must be at least 1".into(),
        ));
    }
    if !positive(cfg.distance_cm) || !positive(cfg.face_width_px) {
        return Err(Error::Invalid(format!(
            "ICT sequence: distance ({} cm) and face width ({} px) must be positive",
            cfg.distance_cm, cfg.face_width_px
        )));
    }
    if !(cfg.noise_px.is_finite() && cfg.noise_px >= 0.0) {
        return Err(Error::Invalid(format!(
            "ICT sequence: noise {} px must be a non-negative number",
            cfg.noise_px
        )));
    }
    if !positive(cfg.expression_ramp)
        || !positive(cfg.expression_period)
        || !positive(cfg.pose_period)
    {
        return Err(Error::Invalid(
            "ICT sequence: expression ramp and periods must be positive".into(),
        ));
    }
    // Keep the whole head (≈ 12 cm in front of its origin) well in front of the camera.
    if cfg.distance_cm - cfg.translation_cm.z.abs() < 20.0 {
        return Err(Error::Invalid(format!(
            "ICT sequence: distance {} cm ± {} cm brings the face within 20 cm of the camera",
            cfg.distance_cm, cfg.translation_cm.z
        )));
    }
    let mut rng = Rng::new(cfg.seed);
    let frames = cfg.frames;

    let identity: Vec<f32> = (0..model.identity_modes.len())
        .map(|_| cfg.identity_sigma * rng.gaussian() as f32)
        .collect();
    let person = model.face(&identity, &[]);

    // Focal length: the neutral landmark box is `face_width_px` wide at the face's depth.
    let (min_x, max_x) = model
        .neutral
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), p| {
            (a.min(p.x), b.max(p.x))
        });
    let face_depth =
        cfg.distance_cm + model.neutral.iter().map(|p| p.z).sum::<f32>() / N_POINTS as f32;
    let focal = cfg.face_width_px * face_depth / (max_x - min_x).max(1e-3);
    let camera = Camera::with_focal(focal, cfg.image_size.0, cfg.image_size.1);

    let yaw = smooth_path(&mut rng, frames, cfg.pose_period, true);
    let pitch = smooth_path(&mut rng, frames, cfg.pose_period, true);
    let roll = smooth_path(&mut rng, frames, cfg.pose_period, true);
    let tx = smooth_path(&mut rng, frames, cfg.pose_period, true);
    let ty = smooth_path(&mut rng, frames, cfg.pose_period, true);
    let tz = smooth_path(&mut rng, frames, cfg.pose_period, true);
    let expr_paths: Vec<Vec<f64>> = (0..model.expressions.len())
        .map(|_| smooth_path(&mut rng, frames, cfg.expression_period, false))
        .collect();

    let mut out = Vec::with_capacity(frames);
    for t in 0..frames {
        let expression: Vec<f32> = expr_paths
            .iter()
            .map(|p| {
                ((p[t] as f32 - cfg.expression_threshold) / cfg.expression_ramp).clamp(0.0, 1.0)
            })
            .collect();
        let mut truth = person;
        for (mode, &w) in model.expressions.iter().zip(&expression) {
            if w > 0.0 {
                for (p, d) in truth.iter_mut().zip(mode.iter()) {
                    *p += w * *d;
                }
            }
        }
        let angles = [
            cfg.yaw_deg as f64 * yaw[t],
            cfg.pitch_deg as f64 * pitch[t],
            cfg.roll_deg as f64 * roll[t],
        ];
        let rotation = crate::pose::rotation_deg(angles[1], angles[0], angles[2]).as_mat3();
        let translation = Vec3::new(
            cfg.translation_cm.x * tx[t] as f32,
            cfg.translation_cm.y * ty[t] as f32,
            cfg.distance_cm + cfg.translation_cm.z * tz[t] as f32,
        );
        let mut shape2d = project(&camera, cfg.projection, &rotation, translation, &truth);
        if cfg.noise_px > 0.0 {
            for p in shape2d.0.iter_mut() {
                p.x += cfg.noise_px * rng.gaussian() as f32;
                p.y += cfg.noise_px * rng.gaussian() as f32;
            }
        }
        out.push(SequenceFrame {
            shape2d,
            truth,
            rotation,
            translation,
            angles_deg: angles.map(|a| a as f32),
            expression,
        });
    }
    Ok(Sequence {
        frames: out,
        identity,
        camera,
        projection: cfg.projection,
        noise_px: cfg.noise_px,
    })
}

/// A smooth random path over `frames` samples: a sum of six sinusoids with random periods
/// between 0.5 and 2 times `period` (frames), random phases and amplitudes. With
/// `unit_peak` it is scaled so that its largest magnitude over the sequence is 1 (the range
/// limits are reached); otherwise to unit variance (for thresholding).
fn smooth_path(rng: &mut Rng, frames: usize, period: f32, unit_peak: bool) -> Vec<f64> {
    const TERMS: usize = 6;
    let waves: Vec<(f64, f64, f64)> = (0..TERMS)
        .map(|_| {
            let p = period as f64 * 2f64.powf(rng.uniform() * 2.0 - 1.0);
            let amp = 0.5 + rng.uniform();
            let phase = rng.uniform() * std::f64::consts::TAU;
            (std::f64::consts::TAU / p, amp, phase)
        })
        .collect();
    let mut x: Vec<f64> = (0..frames)
        .map(|t| {
            waves
                .iter()
                .map(|&(w, a, ph)| a * (w * t as f64 + ph).sin())
                .sum()
        })
        .collect();
    let norm = if unit_peak {
        x.iter().fold(0.0f64, |m, v| m.max(v.abs()))
    } else {
        (waves.iter().map(|w| w.1 * w.1).sum::<f64>() / 2.0).sqrt()
    };
    if norm > 0.0 {
        x.iter_mut().for_each(|v| *v /= norm);
    }
    x
}

/// A small deterministic PRNG: SplitMix64 (Steele, Lea & Flood 2014) with Box–Muller normals.
/// Not for cryptography; here so that sampled data is reproducible from a seed on every platform.
#[derive(Clone, Debug)]
pub struct Rng {
    state: u64,
    spare: Option<f64>,
}

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng {
            state: seed,
            spare: None,
        }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1), 53 random bits.
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Standard normal.
    pub fn gaussian(&mut self) -> f64 {
        if let Some(v) = self.spare.take() {
            return v;
        }
        // 1 − u lies in (0, 1], so the logarithm is finite.
        let r = (-2.0 * (1.0 - self.uniform()).ln()).sqrt();
        let th = std::f64::consts::TAU * self.uniform();
        self.spare = Some(r * th.sin());
        r * th.cos()
    }

    /// A uniformly distributed rotation (Shoemake's method via a random unit quaternion).
    pub fn rotation(&mut self) -> DMat3 {
        let q = glam::DQuat::from_xyzw(
            self.gaussian(),
            self.gaussian(),
            self.gaussian(),
            self.gaussian(),
        );
        let len = q.length();
        if len < 1e-12 {
            return DMat3::IDENTITY;
        }
        DMat3::from_quat(q / len)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ict_axes_become_camera_axes_by_a_proper_rotation() {
        // The conversion (x, −y, −z) is a half turn about x: determinant +1.
        let m = DMat3::from_cols(DVec3::X, -DVec3::Y, -DVec3::Z);
        assert!((m.determinant() - 1.0).abs() < 1e-12);
        assert!((m - DMat3::from_rotation_x(std::f64::consts::PI)).abs_diff_eq(DMat3::ZERO, 1e-12));
    }

    #[test]
    fn gaussian_has_unit_variance_and_is_reproducible() {
        let mut a = Rng::new(7);
        let mut b = Rng::new(7);
        let xs: Vec<f64> = (0..20000).map(|_| a.gaussian()).collect();
        assert!(xs
            .iter()
            .zip((0..20000).map(|_| b.gaussian()))
            .all(|(x, y)| *x == y));
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let var = xs.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / xs.len() as f64;
        assert!(
            mean.abs() < 0.03 && (var - 1.0).abs() < 0.03,
            "{mean} {var}"
        );
    }

    #[test]
    fn smooth_paths_reach_their_limit_and_move_slowly() {
        let mut rng = Rng::new(3);
        let p = smooth_path(&mut rng, 300, 120.0, true);
        let peak = p.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!((peak - 1.0).abs() < 1e-12);
        let max_step = p
            .windows(2)
            .map(|w| (w[1] - w[0]).abs())
            .fold(0.0, f64::max);
        assert!(max_step < 0.2, "{max_step}");
    }
}
