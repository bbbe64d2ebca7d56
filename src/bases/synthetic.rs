//! Synthetic NRSfM input with known truth, needing no data files: a linear 3D model
//! (`S₀ + Σ pₖ Sₖ`) seen under random head poses by a weak-perspective camera or a pinhole
//! one, or moving smoothly as in a video. For tests and the benchmark; the ICT sampler
//! ([`crate::eval::ict`]) is the evaluation against real 3D faces.

use crate::camera::Camera;
use crate::eval::ict::Rng;
use crate::face3d::{FaceModel3d, Shape3};
use crate::pose::rotation_deg;
use crate::shape::Shape;
use glam::{Mat3, Vec2, Vec3};

/// What [`sequence`] made: the 2D input and the truth behind it.
#[derive(Clone, Debug, PartialEq)]
pub struct Synthetic {
    /// The 2D shapes, pixels (every frame present).
    pub shapes: Vec<Option<Shape>>,
    /// Per frame: the 3D shape in model coordinates, cm.
    pub truth: Vec<Shape3>,
    /// Per frame: camera-from-model rotation.
    pub rotations: Vec<Mat3>,
    /// Per frame: the coefficients used.
    pub coefficients: Vec<Vec<f32>>,
}

/// `frames` views of `model` with its first `bases` bases: coefficients drawn from
/// N(0, variance) (unit variance where the model stores none), yaw, pitch and roll uniform in
/// ±45°, ±25°, ±15°, a scale of 12–16 px/cm, a random image position, and Gaussian noise of
/// `noise_px` on every coordinate. Deterministic in `seed`.
pub fn sequence(
    model: &FaceModel3d,
    frames: usize,
    bases: usize,
    noise_px: f32,
    seed: u64,
) -> Synthetic {
    sequence_seen_by(model, frames, bases, noise_px, seed, None)
}

/// [`sequence`] seen by `camera` when one is given: each face at the depth `f / scale` where
/// its scale is right (35–46 cm for a 60° camera 640 px wide: strong perspective), its centroid
/// on the ray through the drawn image position.
pub fn sequence_seen_by(
    model: &FaceModel3d,
    frames: usize,
    bases: usize,
    noise_px: f32,
    seed: u64,
    camera: Option<&Camera>,
) -> Synthetic {
    let bases = bases.min(model.num_bases());
    render(model, frames, noise_px, Rng::new(seed), camera, |rng, _| {
        let coeffs = (0..bases)
            .map(|k| standard_deviation(model, k) * rng.gaussian() as f32)
            .collect();
        let yaw = 45.0 * (2.0 * rng.uniform() - 1.0);
        let pitch = 25.0 * (2.0 * rng.uniform() - 1.0);
        let roll = 15.0 * (2.0 * rng.uniform() - 1.0);
        let r = rotation_deg(pitch, yaw, roll).as_mat3();
        let scale = 12.0 + 4.0 * rng.uniform() as f32;
        let t = Vec2::new(
            200.0 + 100.0 * rng.uniform() as f32,
            150.0 + 100.0 * rng.uniform() as f32,
        );
        (coeffs, r, scale, t)
    })
}

/// `frames` views of `model` with its first `bases` bases moving as in a video, under weak
/// perspective: yaw, pitch and roll along sines over [`sequence`]'s ranges (±45°, ±25°, ±15°,
/// periods of 120, 90 and 150 frames), each coefficient along a sine of its own period (40–160 frames) and phase with the
/// basis's variance, 14 px/cm, and Gaussian noise of `noise_px` on every coordinate.
/// Deterministic in `seed`.
pub fn smooth_sequence(
    model: &FaceModel3d,
    frames: usize,
    bases: usize,
    noise_px: f32,
    seed: u64,
) -> Synthetic {
    let mut rng = Rng::new(seed);
    let tau = std::f64::consts::TAU;
    let mut phase = || tau * rng.uniform();
    let head = [phase(), phase(), phase()];
    let waves: Vec<(f64, f64)> = (0..bases.min(model.num_bases()))
        .map(|_| (40.0 + 120.0 * rng.uniform(), tau * rng.uniform()))
        .collect();
    render(model, frames, noise_px, rng, None, |_, f| {
        let wave = |period: f64, phase: f64| (tau * f as f64 / period + phase).sin();
        let coeffs = waves
            .iter()
            .enumerate()
            .map(|(k, &(period, phase))| {
                // √2 sin has unit variance.
                standard_deviation(model, k)
                    * (std::f64::consts::SQRT_2 * wave(period, phase)) as f32
            })
            .collect();
        // Yaw ±45°, pitch ±25°, roll ±15°.
        let r = rotation_deg(
            25.0 * wave(90.0, head[1]),
            45.0 * wave(120.0, head[0]),
            15.0 * wave(150.0, head[2]),
        )
        .as_mat3();
        (coeffs, r, 14.0, Vec2::new(320.0, 240.0))
    })
}

/// The standard deviation of basis k's coefficient (1 where the model stores no variance).
fn standard_deviation(model: &FaceModel3d, k: usize) -> f32 {
    model
        .variances
        .get(k)
        .copied()
        .unwrap_or(1.0)
        .max(0.0)
        .sqrt()
}

/// Projects `model` in each of `frames` frames as `pose(rng, f)` says (coefficients, rotation,
/// scale in px/cm, image position of the centroid): through `camera` when one is given, else
/// by weak perspective; then adds the noise.
fn render(
    model: &FaceModel3d,
    frames: usize,
    noise_px: f32,
    mut rng: Rng,
    camera: Option<&Camera>,
    mut pose: impl FnMut(&mut Rng, usize) -> (Vec<f32>, Mat3, f32, Vec2),
) -> Synthetic {
    let mut out = Synthetic {
        shapes: Vec::with_capacity(frames),
        truth: Vec::with_capacity(frames),
        rotations: Vec::with_capacity(frames),
        coefficients: Vec::with_capacity(frames),
    };
    for f in 0..frames {
        let (coeffs, r, scale, t) = pose(&mut rng, f);
        let truth = model.shape(&coeffs);
        let centre = truth.iter().copied().sum::<Vec3>() / truth.len() as f32;
        let mut s = Shape::default();
        for (out_p, q) in s.0.iter_mut().zip(truth.iter()) {
            let p: Vec3 = r * (*q - centre);
            let noise = Vec2::new(rng.gaussian() as f32, rng.gaussian() as f32) * noise_px;
            let image = match camera {
                Some(c) => c.project(p + c.unproject(t, c.fx / scale)),
                None => t + scale * Vec2::new(p.x, p.y),
            };
            *out_p = image + noise;
        }
        out.shapes.push(Some(s));
        out.truth.push(truth);
        out.rotations.push(r);
        out.coefficients.push(coeffs);
    }
    out
}
