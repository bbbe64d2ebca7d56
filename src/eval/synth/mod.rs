//! Synthetic talking heads with exact ground truth: the shipped 3D model (S₀ + Σ pᵢSᵢ) posed
//! along a smooth head path, its coefficients driven by expressions, meshed by [`crate::pictures::mesh`],
//! textured with the mean face, lit and drawn by the CPU rasteriser ([`raster`]) through the
//! same [`Camera`] the fit uses, over a generated background.
//!
//! Every frame comes with its truth ([`FrameTruth`]): the 2D landmarks (where the rasteriser put
//! the landmark vertices), the 3D landmarks in the camera frame, the pose and the coefficients.
//! The same seed gives the same frames on every machine. Frames are made on demand, so a clip
//! of any length costs no memory ([`SynthSource`] serves them as a video).

pub mod live;
pub mod raster;
pub mod score;
pub mod texture;

use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::eval::ict::Rng;
use crate::face3d::{FaceModel3d, Shape3};
use crate::io::track_csv::FitColumns;
use crate::io::video::{self, Backend, Frame, FrameSource, VideoInfo, MAX_DIMENSION};
use crate::pictures::mesh::{self, MeshOptions};
use crate::pose::Pose;
use crate::shape::{Shape, N_POINTS};
use glam::{Vec2, Vec3};
use image::RgbImage;
use raster::{Canvas, Light, Material};
use std::f32::consts::TAU;
use std::ops::Range;
use std::path::PathBuf;
use std::sync::Arc;

/// What to generate.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthOptions {
    pub frames: usize,
    /// Frame width and height in pixels.
    pub size: (u32, u32),
    pub fps: f64,
    /// Seeds the motion's phases, the background and the camera noise.
    pub seed: u64,
    /// Amplitudes of the head path in degrees: yaw, pitch, roll.
    pub pose_amplitude_deg: [f32; 3],
    /// Distance of the head from the camera, cm.
    pub distance_cm: f32,
    /// Drive the coefficients with mouth opening, smiles and blinks (else: the neutral S₀).
    pub expressions: bool,
    /// Standard deviation of Gaussian camera noise, grey levels (0: none).
    pub noise_sigma: f32,
    /// Radius in pixels of a box blur applied twice (0: sharp).
    pub blur_px: u32,
    /// Move the light and change its strength over the clip.
    pub lighting_change: bool,
    /// Frames in which the face is away: the background alone, no truth landmarks.
    pub absent: Option<Range<usize>>,
    /// Samples per pixel along each axis (anti-aliasing).
    pub supersample: u32,
}

impl Default for SynthOptions {
    fn default() -> Self {
        SynthOptions {
            frames: 250,
            size: (480, 360),
            fps: 25.0,
            seed: 1,
            pose_amplitude_deg: [35.0, 20.0, 10.0],
            distance_cm: 45.0,
            expressions: true,
            noise_sigma: 2.0,
            blur_px: 0,
            lighting_change: true,
            absent: None,
            supersample: 2,
        }
    }
}

impl SynthOptions {
    /// The embedded demo: ten seconds of the default head path and expressions, the face away
    /// for frames 160..190 (a second and a bit) and back.
    pub fn demo() -> SynthOptions {
        SynthOptions {
            absent: Some(160..190),
            ..SynthOptions::default()
        }
    }

    fn validate(&self) -> Result<()> {
        let bad = |msg: String| Err(Error::Invalid(format!("synthetic clip: {msg}")));
        let (w, h) = self.size;
        if !(64..=MAX_DIMENSION).contains(&w) || !(64..=MAX_DIMENSION).contains(&h) {
            return bad(format!("size {w} x {h} is outside 64..={MAX_DIMENSION}"));
        }
        if self.frames == 0 {
            return bad("no frames".into());
        }
        if !(self.fps.is_finite() && self.fps > 0.0) {
            return bad(format!("frame rate {} is not positive", self.fps));
        }
        if !self
            .pose_amplitude_deg
            .iter()
            .all(|a| a.is_finite() && a.abs() <= 80.0)
        {
            return bad(format!(
                "pose amplitudes {:?} must be within ±80°",
                self.pose_amplitude_deg
            ));
        }
        if !(self.distance_cm.is_finite() && self.distance_cm >= 20.0) {
            return bad(format!(
                "distance {} cm: at least 20 cm, the face must stay in front of the camera",
                self.distance_cm
            ));
        }
        if !(self.noise_sigma.is_finite() && (0.0..=100.0).contains(&self.noise_sigma)) {
            return bad(format!("noise σ {} is outside 0..=100", self.noise_sigma));
        }
        if self.blur_px > 32 || !(1..=4).contains(&self.supersample) {
            return bad(format!(
                "blur {} px (at most 32) or supersampling {} (1..=4) out of range",
                self.blur_px, self.supersample
            ));
        }
        Ok(())
    }
}

/// The exact state of one frame.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameTruth {
    pub index: usize,
    pub timestamp_s: f64,
    /// Model to camera: `x_camera = R · x_model + T`, in the fit's angle convention.
    pub pose: Pose,
    /// Coefficients of all the model's bases.
    pub coeffs: Vec<f32>,
    /// The 68 landmarks in the camera frame, cm.
    pub landmarks3d: Shape3,
    /// Their pixels in the frame; None while the face is away.
    pub landmarks: Option<Shape>,
}

impl FrameTruth {
    /// The truth as the `track` CSV's 3D columns (RMS 0: it is exact).
    pub fn fit_columns(&self) -> FitColumns {
        FitColumns {
            angles_deg: self.pose.angles_deg,
            translation_cm: self.pose.translation_cm.to_array(),
            landmarks: self.landmarks3d.to_vec(),
            coeffs: self.coeffs.clone(),
            rms_px: 0.0,
        }
    }
}

/// An expression the generator drives: a unit pattern of coefficients and how much of the
/// intended landmark motion the model's bases can carry.
#[derive(Clone, Debug, PartialEq)]
pub struct Expression {
    pub name: &'static str,
    /// Coefficients for the expression at full strength.
    pub coeffs: Vec<f32>,
    /// Share of the intended 3D displacement the bases reproduce, (B p)·d / |d|² (1: all).
    pub carried: f32,
}

/// A synthetic clip: everything needed to make any of its frames.
pub struct Synth {
    pub options: SynthOptions,
    pub model: FaceModel3d,
    pub camera: Camera,
    pub expressions: Vec<Expression>,
    texture: RgbImage,
    texture_shape: Shape,
    background: RgbImage,
    phases: [f32; 12],
}

impl Synth {
    /// A clip of the embedded 3D model and mean face.
    pub fn new(options: SynthOptions) -> Result<Synth> {
        let (texture, shape) = crate::eval::meanface::embedded();
        Synth::with_model(options, crate::face3d::default_model(), texture, shape)
    }

    /// A clip of `model`, textured with `texture` whose 68 landmarks are `texture_shape`.
    pub fn with_model(
        options: SynthOptions,
        model: FaceModel3d,
        texture: RgbImage,
        texture_shape: Shape,
    ) -> Result<Synth> {
        options.validate()?;
        if texture.width() == 0 || texture.height() == 0 || !texture_shape.is_finite() {
            return Err(Error::Invalid(
                "synthetic clip: empty texture or non-finite texture landmarks".into(),
            ));
        }
        let (w, h) = options.size;
        let mut rng = Rng::new(options.seed);
        let phases = std::array::from_fn(|_| TAU * rng.uniform() as f32);
        let background = background(w, h, &mut rng);
        let expressions = expressions(&model);
        Ok(Synth {
            camera: Camera::from_frame_size(w, h),
            options,
            model,
            expressions,
            texture,
            texture_shape,
            background,
            phases,
        })
    }

    /// The strengths (0..1) of the expressions at time `s` seconds: mouth opening (talking),
    /// smile (slow), blink (about every 3 s, a quarter of a second long).
    fn expression_strengths(&self, s: f32) -> [f32; 3] {
        let p = &self.phases;
        let talk = (0.6 * (TAU * 0.9 * s + p[0]).sin() + 0.4 * (TAU * 1.7 * s + p[1]).sin())
            .clamp(0.0, 1.0);
        let smile = 0.5 - 0.5 * (TAU * 0.11 * s + p[2]).cos();
        let u = (s + p[3]).rem_euclid(3.1);
        let blink = if u < 0.25 {
            (std::f32::consts::PI * u / 0.25).sin()
        } else {
            0.0
        };
        [talk, smile, blink]
    }

    /// The image the head wears and its 68 landmarks (the true texture).
    pub fn texture(&self) -> (&RgbImage, &Shape) {
        (&self.texture, &self.texture_shape)
    }

    /// The backdrop behind the head.
    pub fn background(&self) -> &RgbImage {
        &self.background
    }

    /// The truth of frame `t` (any `t`: the motion goes on past the clip's end).
    pub fn truth(&self, t: usize) -> FrameTruth {
        let o = &self.options;
        let s = (t as f64 / o.fps) as f32;
        let p = &self.phases;
        let [ay, ap, ar] = o.pose_amplitude_deg;
        let yaw = ay * (TAU * s / 8.0 + p[4]).sin();
        let pitch = ap * (TAU * s / 5.3 + p[5]).sin();
        let roll = ar * (TAU * s / 11.0 + p[6]).sin();
        let translation = Vec3::new(
            0.06 * o.distance_cm * (TAU * s / 13.0 + p[7]).sin(),
            0.03 * o.distance_cm * (TAU * s / 7.7 + p[8]).sin(),
            o.distance_cm * (1.0 + 0.06 * (TAU * s / 17.0 + p[9]).sin()),
        );
        let pose = Pose {
            angles_deg: [pitch, yaw, roll],
            translation_cm: translation,
        };
        let mut coeffs = vec![0.0f32; self.model.num_bases()];
        if o.expressions {
            for (e, a) in self.expressions.iter().zip(self.expression_strengths(s)) {
                for (c, v) in coeffs.iter_mut().zip(&e.coeffs) {
                    *c += a * v;
                }
            }
        }
        let model_shape = self.model.shape(&coeffs);
        let landmarks3d = model_shape.map(|v| pose.apply(v));
        let away = o.absent.as_ref().is_some_and(|r| r.contains(&t));
        let landmarks = (!away).then(|| Shape(landmarks3d.map(|v| self.camera.project(v))));
        FrameTruth {
            index: t,
            timestamp_s: t as f64 / o.fps,
            pose,
            coeffs,
            landmarks3d,
            landmarks,
        }
    }

    /// Writes an H.264 MP4 of `frames` frames at 25 fps that loops the first `distinct` frames
    /// (rendering is the slow part): long clips for playback tests and benches.
    pub fn write_looped_mp4(
        &self,
        path: &std::path::Path,
        frames: usize,
        distinct: usize,
    ) -> crate::error::Result<()> {
        let (w, h) = self.options.size;
        let rendered: Vec<image::RgbImage> =
            (0..distinct.max(1)).map(|t| self.frame(t).0.rgb).collect();
        let mut out = crate::io::video::Mp4Writer::create(path, w, h, 25.0)?;
        for t in 0..frames {
            out.write_frame(&rendered[t % rendered.len()])?;
        }
        out.finish().map(|_| ())
    }

    /// Frame `t` and its truth.
    pub fn frame(&self, t: usize) -> (Frame, FrameTruth) {
        let truth = self.truth(t);
        let o = &self.options;
        let mut canvas = Canvas::new(o.size.0, o.size.1, &self.camera, o.supersample);
        if truth.landmarks.is_some() {
            let s = (t as f64 / o.fps) as f32;
            self.draw_face(&mut canvas, &truth, &self.light(s));
        }
        let mut rgb = canvas.finish(&self.background);
        if o.blur_px > 0 {
            box_blur(&mut rgb, o.blur_px);
            box_blur(&mut rgb, o.blur_px);
        }
        if o.noise_sigma > 0.0 {
            add_noise(
                &mut rgb,
                o.noise_sigma,
                o.seed ^ (t as u64).wrapping_mul(0x2545_F491),
            );
        }
        let frame = Frame {
            index: t,
            timestamp_s: truth.timestamp_s,
            rgb,
        };
        (frame, truth)
    }

    fn light(&self, s: f32) -> Light {
        if !self.options.lighting_change {
            return Light::default();
        }
        let swing = (TAU * s / 6.0 + self.phases[10]).sin();
        Light {
            toward: Vec3::new(-0.3 + 0.6 * swing, -0.4, -1.0).normalize(),
            ambient: 0.45 + 0.1 * (TAU * s / 9.0 + self.phases[11]).sin(),
            ..Light::default()
        }
    }

    fn draw_face(&self, canvas: &mut Canvas, truth: &FrameTruth, light: &Light) {
        let opts = MeshOptions {
            closed_eyes: true,
            ..MeshOptions::default()
        };
        let tex_size = (self.texture.width(), self.texture.height());
        let Ok(m) = mesh::build(&truth.landmarks3d, &self.texture_shape, tex_size, &opts) else {
            return;
        };
        // The mouth's inside: a dark fan behind the inner lip contour, seen through the opening.
        let forward = truth.pose.rotation() * Vec3::Z;
        let lips: Vec<Vec3> = (60..68).map(|i| truth.landmarks3d[i]).collect();
        let centre = lips.iter().sum::<Vec3>() / lips.len() as f32 + 0.8 * forward;
        let mut fan = vec![centre];
        fan.extend(lips.iter().map(|&p| p + 0.3 * forward));
        let mut tris: Vec<[u32; 3]> = (0..8).map(|i| [0, 1 + i, 1 + (i + 1) % 8]).collect();
        for t in tris.iter_mut() {
            let [a, b, c] = t.map(|i| fan[i as usize]);
            if (b - a).cross(c - a).dot(a) > 0.0 {
                t.swap(1, 2);
            }
        }
        let normals = vec![-forward; fan.len()];
        canvas.draw(
            &fan,
            &normals,
            &[],
            &tris,
            Material::Flat([70.0, 28.0, 32.0]),
            light,
        );
        canvas.draw(
            &m.positions,
            &m.normals,
            &m.uvs,
            &m.triangles,
            Material::Texture(&self.texture),
            light,
        );
    }
}

/// The expressions as coefficient patterns: each an intended displacement of S₀'s landmarks
/// (model frame, cm, y down), projected onto the bases by ridge least squares with each
/// coefficient weighted by its variance, and clamped to ±2.5σ.
fn expressions(model: &FaceModel3d) -> Vec<Expression> {
    let s0 = &model.mean;
    let mut open = [Vec3::ZERO; N_POINTS];
    for (i, d) in [
        (56, 1.2),
        (57, 1.2),
        (58, 1.2),
        (65, 1.2),
        (66, 1.2),
        (67, 1.2),
    ]
    .into_iter()
    .chain([(55, 0.9), (59, 0.9), (7, 1.0), (8, 1.0), (9, 1.0)])
    .chain([(6, 0.7), (10, 0.7), (5, 0.4), (11, 0.4)])
    .chain([(48, 0.4), (54, 0.4), (60, 0.4), (64, 0.4)])
    {
        open[i] = Vec3::new(0.0, d, 0.0);
    }
    let mut smile = [Vec3::ZERO; N_POINTS];
    for (i, x, y) in [
        (48, -0.5, -0.3),
        (60, -0.4, -0.25),
        (54, 0.5, -0.3),
        (64, 0.4, -0.25),
    ]
    .into_iter()
    .chain([
        (49, -0.25, -0.15),
        (59, -0.25, -0.1),
        (53, 0.25, -0.15),
        (55, 0.25, -0.1),
    ]) {
        smile[i] = Vec3::new(x, y, 0.0);
    }
    let mut blink = [Vec3::ZERO; N_POINTS];
    for (upper, lower) in [(37, 41), (38, 40), (43, 47), (44, 46)] {
        let gap = s0[lower] - s0[upper];
        blink[upper] = 0.85 * gap;
        blink[lower] = -0.1 * gap;
    }
    [("mouth open", open), ("smile", smile), ("blink", blink)]
        .into_iter()
        .map(|(name, d)| project_on_bases(model, name, &d))
        .collect()
}

fn project_on_bases(model: &FaceModel3d, name: &'static str, d: &Shape3) -> Expression {
    let m = model.num_bases();
    let flat = |s: &Shape3| -> Vec<f64> {
        s.iter()
            .flat_map(|v| [v.x as f64, v.y as f64, v.z as f64])
            .collect()
    };
    let target = nalgebra::DVector::from_vec(flat(d));
    let cols: Vec<nalgebra::DVector<f64>> = model
        .bases
        .iter()
        .map(|b| nalgebra::DVector::from_vec(flat(b)))
        .collect();
    let b = nalgebra::DMatrix::from_columns(&cols);
    // A light prior: each coefficient costs (p / σ)² times a hundredth of the squared basis norm.
    let mut normal = b.transpose() * &b;
    for j in 0..m {
        let var = (model.variances.get(j).copied().unwrap_or(1.0) as f64).max(1e-9);
        normal[(j, j)] += 0.01 * normal[(j, j)].max(1e-9) / var;
    }
    let rhs = b.transpose() * &target;
    let p = normal
        .cholesky()
        .map(|c| c.solve(&rhs))
        .unwrap_or_else(|| nalgebra::DVector::zeros(m));
    let coeffs: Vec<f32> = (0..m)
        .map(|j| {
            let sd = model
                .variances
                .get(j)
                .copied()
                .unwrap_or(1.0)
                .max(0.0)
                .sqrt();
            (p[j] as f32).clamp(-2.5 * sd, 2.5 * sd)
        })
        .collect();
    let moved = b * nalgebra::DVector::from_iterator(m, coeffs.iter().map(|&c| c as f64));
    let carried = (moved.dot(&target) / target.norm_squared().max(1e-12)) as f32;
    Expression {
        name,
        coeffs,
        carried,
    }
}

/// A soft indoor-looking backdrop: a lit wall gradient with a few blurred shapes.
fn background(w: u32, h: u32, rng: &mut Rng) -> RgbImage {
    let tint = [
        0.9 + 0.2 * rng.uniform() as f32,
        0.9,
        0.8 + 0.2 * rng.uniform() as f32,
    ];
    let blobs: Vec<(Vec2, f32, f32)> = (0..6)
        .map(|_| {
            let c = Vec2::new(
                rng.uniform() as f32 * w as f32,
                rng.uniform() as f32 * h as f32,
            );
            let r = (0.1 + 0.25 * rng.uniform() as f32) * w.min(h) as f32;
            let v = (rng.uniform() as f32 - 0.5) * 70.0;
            (c, r, v)
        })
        .collect();
    RgbImage::from_fn(w, h, |x, y| {
        let p = Vec2::new(x as f32, y as f32);
        let mut v = 95.0 + 50.0 * (1.0 - y as f32 / h as f32) + 15.0 * (x as f32 / w as f32);
        for (c, r, dv) in &blobs {
            let t = ((p - *c).length() / r).min(1.0);
            v += dv * (1.0 - t * t * (3.0 - 2.0 * t));
        }
        image::Rgb(tint.map(|k| (v * k).clamp(0.0, 255.0) as u8))
    })
}

/// One pass of a box blur of radius `r`, rows then columns, edges clamped.
fn box_blur(img: &mut RgbImage, r: u32) {
    let (w, h) = img.dimensions();
    for horizontal in [true, false] {
        let src = img.clone();
        let (len, lines) = if horizontal { (w, h) } else { (h, w) };
        for line in 0..lines {
            for i in 0..len {
                let mut acc = [0u32; 3];
                for k in -(r as i64)..=r as i64 {
                    let j = (i as i64 + k).clamp(0, len as i64 - 1) as u32;
                    let (x, y) = if horizontal { (j, line) } else { (line, j) };
                    let p = src.get_pixel(x, y).0;
                    for c in 0..3 {
                        acc[c] += p[c] as u32;
                    }
                }
                let n = 2 * r + 1;
                let (x, y) = if horizontal { (i, line) } else { (line, i) };
                img.put_pixel(x, y, image::Rgb(acc.map(|a| ((a + n / 2) / n) as u8)));
            }
        }
    }
}

/// Adds zero-mean noise of standard deviation `sigma`: each value the scaled sum of four
/// uniforms from one 64-bit draw (Irwin–Hall, close to Gaussian and far cheaper than
/// Box–Muller at a quarter of a million values per frame).
fn add_noise(img: &mut RgbImage, sigma: f32, seed: u64) {
    let mut rng = Rng::new(seed);
    // The sum of four U(0, 1) has variance 1/3.
    let scale = sigma * 3f32.sqrt() / 65536.0;
    for v in img.iter_mut() {
        let r = rng.next_u64();
        let sum: u32 = (0..4).map(|k| ((r >> (16 * k)) & 0xffff) as u32).sum();
        let n = (sum as f32 - 2.0 * 65536.0) * scale;
        *v = (*v as f32 + n + 0.5).max(0.0) as u8;
    }
}

/// A synthetic clip served as a video, frame by frame on demand.
pub struct SynthSource {
    synth: Arc<Synth>,
    info: VideoInfo,
    next: usize,
}

impl SynthSource {
    pub fn new(synth: Arc<Synth>) -> SynthSource {
        let o = &synth.options;
        let info = VideoInfo {
            path: PathBuf::from(format!("synthetic clip (seed {})", o.seed)),
            container: "synthetic".into(),
            codec: "CPU-rendered 3D face".into(),
            backend: Backend::Native,
            width: o.size.0,
            height: o.size.1,
            fps: o.fps,
            frame_count: Some(o.frames),
        };
        SynthSource {
            synth,
            info,
            next: 0,
        }
    }

    pub fn synth(&self) -> &Arc<Synth> {
        &self.synth
    }
}

impl FrameSource for SynthSource {
    fn info(&self) -> &VideoInfo {
        &self.info
    }

    fn timestamp_s(&self, index: usize) -> Option<f64> {
        Some(index as f64 / self.synth.options.fps)
    }

    fn position(&self) -> usize {
        self.next
    }

    fn next_frame(&mut self) -> Result<Option<Frame>> {
        if self.next >= self.synth.options.frames {
            return Ok(None);
        }
        let (frame, _) = self.synth.frame(self.next);
        self.next += 1;
        Ok(Some(frame))
    }

    fn seek(&mut self, index: usize) -> Result<()> {
        video::check_seek(&self.info.path, index, self.synth.options.frames)?;
        self.next = index;
        Ok(())
    }
}
