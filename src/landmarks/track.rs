//! Landmark tracking through video (paper §1.1, last paragraph): detect on the first frame and
//! whenever the track is lost, otherwise start each frame's search from the previous result.
//!
//! "Lost" is decided by the face detector itself, run on a small crop around the tracked shape:
//! the ASM's own costs barely separate a face from background (measured on 300-W: the profile
//! cost of a converged face and of a search started on background overlap), while the
//! detector on a crop costs little and answers the question directly.

use crate::gray::GrayImage;
use crate::landmarks::asm::{search, AsmModel, SearchOptions};
use crate::landmarks::detect::{Detector, FaceBox};
use crate::shape::{Shape, N_POINTS};
use glam::Vec2;
use std::time::Instant;

/// How the tracker searches, checks and smooths.
#[derive(Clone, Debug, PartialEq)]
pub struct TrackerOptions {
    pub search: SearchOptions,
    /// Verify the track with the detector every this many frames (1: every frame) after a
    /// detection or a failed check; each check passed doubles the interval, up to
    /// `verify_backoff` times this.
    pub verify_every: usize,
    /// How far the periodic check's interval grows while the track keeps passing it (1: fixed).
    /// At 4, franck.mp4 tracks at 741-788 frames/s instead of 498-575, the same track
    /// (`eval-track`); a face that vanishes without the search's cost rising is then reported
    /// for up to 4 x `verify_every` frames (`--verify-backoff 1` for the fixed interval).
    pub verify_backoff: usize,
    /// Verify at once when the fit's profile cost exceeds this (a converged face is at about
    /// 1.4, 2.0 for the worst 5 %; a search on background at about 2.5).
    pub verify_above_cost: f32,
    /// Verify at once when the fit's shape cost (mean b²/λ) exceeds this (converged faces on
    /// 300-W: 0.45 typical, 1.04 for the worst 1 %; a fit drifting on background grows past 2).
    pub verify_above_shape_cost: f32,
    /// Temporal smoothing of the output landmarks; None: raw search results.
    pub smoothing: Option<OneEuroParams>,
    /// Start each frame from the mean shape placed on the previous result (what the regression
    /// cascade was trained on) instead of from the previous shape itself.
    pub restart_from_mean: bool,
}

impl Default for TrackerOptions {
    fn default() -> Self {
        TrackerOptions {
            // In video the trees pay (demo clip: rotation error 3.29° against 3.63° with the
            // cascade alone; franck: 2.21 % NME to dlib's track against 2.32 %), on stills not.
            search: SearchOptions::trees(),
            verify_every: 5,
            verify_backoff: 4,
            verify_above_cost: 1.9,
            verify_above_shape_cost: 1.3,
            smoothing: Some(OneEuroParams::default()),
            restart_from_mean: true,
        }
    }
}

impl TrackerOptions {
    /// The paper's tracker: its profile search, started from the previous frame's shape.
    pub fn paper() -> TrackerOptions {
        TrackerOptions {
            search: SearchOptions::paper(),
            smoothing: None,
            restart_from_mean: false,
            ..TrackerOptions::default()
        }
    }
}

/// Milliseconds spent per stage on one frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct StageTimes {
    pub detect_ms: f64,
    pub asm_ms: f64,
}

/// What the tracker found on one frame.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TrackedFrame {
    /// The landmarks (smoothed when smoothing is on); None when no face is tracked.
    pub shape: Option<Shape>,
    /// The search's own result before smoothing.
    pub raw: Option<Shape>,
    /// 0..1, from the profile and shape costs of the fit.
    pub confidence: f32,
    /// Full-frame detection ran on this frame (first frame, or after a loss).
    pub detected: bool,
    /// The detector box that started the search, when detection ran.
    pub face_box: Option<FaceBox>,
    pub times: StageTimes,
}

pub struct Tracker {
    model: AsmModel,
    detector: Detector,
    opts: TrackerOptions,
    previous: Option<Shape>,
    since_verify: usize,
    /// Frames between periodic checks now: `verify_every` after a detection or a failed check,
    /// doubled by each check passed, up to `verify_backoff` times that.
    verify_interval: usize,
    smoother: Option<ShapeSmoother>,
}

impl Tracker {
    pub fn new(model: AsmModel, opts: TrackerOptions) -> Tracker {
        Tracker {
            model,
            detector: Detector::new(),
            smoother: None,
            previous: None,
            since_verify: 0,
            verify_interval: opts.verify_every,
            opts,
        }
    }

    pub fn model(&self) -> &AsmModel {
        &self.model
    }

    pub fn options(&self) -> &TrackerOptions {
        &self.opts
    }

    /// Forgets the current track: the next frame starts with detection (after a seek).
    pub fn reset(&mut self) {
        self.previous = None;
        self.smoother = None;
    }

    /// Tracks one frame taken at `timestamp_s`.
    pub fn process(&mut self, img: &GrayImage, timestamp_s: f64) -> TrackedFrame {
        let mut times = StageTimes::default();
        let mut detected = false;
        let mut face_box = None;
        let init = match self.previous {
            Some(prev) if self.opts.restart_from_mean => Some(self.mean_on(&prev)),
            Some(prev) => Some(prev),
            None => {
                let t = Instant::now();
                face_box = self.detector.detect(img).into_iter().next();
                times.detect_ms += ms(t);
                detected = true;
                self.smoother = None;
                self.verify_interval = self.opts.verify_every;
                face_box.map(|b| self.model.shape_in_box(&b))
            }
        };
        let Some(init) = init else {
            return lost(times);
        };
        let t = Instant::now();
        let mut found = search(&self.model, img, &init, &self.opts.search);
        times.asm_ms += ms(t);

        // Verify: periodically, or at once if the fit left the image or degenerated.
        self.since_verify += 1;
        let sane = plausible(&found.shape, img);
        let suspicious = found.profile_cost > self.opts.verify_above_cost
            || found.shape_cost > self.opts.verify_above_shape_cost;
        if !detected && (!sane || suspicious || self.since_verify >= self.verify_interval) {
            self.since_verify = 0;
            let t = Instant::now();
            let ok = sane && self.detector.verify(img, &found.shape).is_some();
            times.detect_ms += ms(t);
            // A track that keeps passing is checked less often (the check was a quarter of
            // franck's tracking time); a suspicious cost is checked at once whatever the interval.
            self.verify_interval = if ok && !suspicious {
                (2 * self.verify_interval)
                    .min(self.opts.verify_backoff.max(1) * self.opts.verify_every)
            } else {
                self.opts.verify_every
            };
            if !ok {
                // Lost: re-detect on this same frame rather than drift.
                let t = Instant::now();
                face_box = self.detector.detect(img).into_iter().next();
                times.detect_ms += ms(t);
                detected = true;
                self.smoother = None;
                let Some(b) = face_box else {
                    self.previous = None;
                    return lost(times);
                };
                let t = Instant::now();
                found = search(
                    &self.model,
                    img,
                    &self.model.shape_in_box(&b),
                    &self.opts.search,
                );
                times.asm_ms += ms(t);
            }
        }
        if !plausible(&found.shape, img) {
            self.previous = None;
            return lost(times);
        }
        self.previous = Some(found.shape);
        let shape = match self.opts.smoothing {
            Some(p) => self
                .smoother
                .get_or_insert_with(|| ShapeSmoother::new(p))
                .filter(&found.shape, timestamp_s),
            None => found.shape,
        };
        TrackedFrame {
            shape: Some(shape),
            raw: Some(found.shape),
            confidence: confidence(found.profile_cost, found.shape_cost),
            detected,
            face_box,
            times,
        }
    }

    /// The model's mean shape placed by the similarity that best fits `s`.
    fn mean_on(&self, s: &Shape) -> Shape {
        let mean = &self.model.shape.mean;
        crate::landmarks::asm::shape_model::align(mean, s, None).apply_shape(mean)
    }
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

fn lost(times: StageTimes) -> TrackedFrame {
    TrackedFrame {
        shape: None,
        raw: None,
        confidence: 0.0,
        detected: true,
        face_box: None,
        times,
    }
}

/// A shape worth keeping: finite, not collapsed, mostly inside the image.
fn plausible(s: &Shape, img: &GrayImage) -> bool {
    if !s.is_finite() || s.rms_radius() < 4.0 {
        return false;
    }
    let inside = s
        .points()
        .iter()
        .filter(|p| p.x >= 0.0 && p.y >= 0.0 && p.x < img.width as f32 && p.y < img.height as f32)
        .count();
    inside * 4 >= N_POINTS * 3
}

/// Maps the fit's costs to 0..1: 1 for a typical converged face (profile cost about 1.4 and
/// shape cost about 0.5 on 300-W), falling as either grows. 0 when a cost is NaN (f32::max
/// would otherwise drop the NaN and report full confidence).
pub fn confidence(profile_cost: f32, shape_cost: f32) -> f32 {
    if profile_cost.is_nan() || shape_cost.is_nan() {
        return 0.0;
    }
    let excess = (profile_cost - 1.4).max(0.0) / 1.0 + (shape_cost - 0.5).max(0.0) / 1.0;
    (-excess).exp().clamp(0.0, 1.0)
}

/// One-Euro filter parameters (Casiez, Roussel & Vogel 2012): a low-pass whose cutoff rises
/// with speed, so slow motion is smoothed hard and fast motion passes with little lag.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OneEuroParams {
    /// Cutoff at rest, Hz.
    pub min_cutoff: f32,
    /// How fast the cutoff rises with speed, per (pixel / s).
    pub beta: f32,
    /// Cutoff of the speed estimate, Hz.
    pub d_cutoff: f32,
}

impl Default for OneEuroParams {
    fn default() -> Self {
        OneEuroParams {
            // Measured with the six-stage landmarker (franck.webm against dlib: NME, smoothed
            // jitter; the demo clip: NME at |yaw| 30-40°): 1.5 Hz and beta 0.1 gave 2.28 %,
            // 0.47 px, 3.47 %; 1.5 and 0.07 2.32 %, 0.44 px, 3.52 % (lag on the head's turns);
            // these 2.30 %, 0.457 px, 3.49 %. Unsmoothed: 0.85 px.
            min_cutoff: 2.0,
            beta: 0.07,
            d_cutoff: 1.0,
        }
    }
}

/// A One-Euro filter on every coordinate of a shape. The speed is taken per point (both axes
/// together) so a point's x and y are smoothed alike.
pub struct ShapeSmoother {
    params: OneEuroParams,
    last_t: Option<f64>,
    x: Shape,
    dx: [Vec2; N_POINTS],
}

impl ShapeSmoother {
    pub fn new(params: OneEuroParams) -> ShapeSmoother {
        ShapeSmoother {
            params,
            last_t: None,
            x: Shape::default(),
            dx: [Vec2::ZERO; N_POINTS],
        }
    }

    pub fn filter(&mut self, s: &Shape, t: f64) -> Shape {
        let Some(last) = self.last_t else {
            self.last_t = Some(t);
            self.x = *s;
            return *s;
        };
        // A repeated or backward timestamp: assume one frame at 25 fps.
        let dt = if t > last { (t - last) as f32 } else { 0.04 };
        self.last_t = Some(t);
        let alpha = |cutoff: f32| {
            let tau = 1.0 / (std::f32::consts::TAU * cutoff);
            1.0 / (1.0 + tau / dt)
        };
        let a_d = alpha(self.params.d_cutoff);
        for i in 0..N_POINTS {
            let speed = (s[i] - self.x.0[i]) / dt;
            self.dx[i] += (speed - self.dx[i]) * a_d;
            let cutoff = self.params.min_cutoff + self.params.beta * self.dx[i].length();
            let a = alpha(cutoff);
            let x = self.x[i];
            self.x[i] = x + (s[i] - x) * a;
        }
        self.x
    }
}
