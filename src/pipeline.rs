//! The whole method on a video, frame by frame: decode, track the 68 landmarks (detecting when
//! needed), and fit the 3D face. One `FrameResult` per frame is the single record that the CLI's
//! CSV, the evaluations and (later) the GUI's plots all read.

use crate::camera::Camera;
use crate::error::Result;
use crate::face3d::FaceModel3d;
use crate::fit::{pose_and_coeffs, FitOptions, FrameFit};
use crate::track::{TrackedFrame, Tracker};
use crate::video::{Frame, FrameSource};
use std::time::Instant;

/// The per-frame 3D fit: a model, how many bases, and the warm start it carries between frames.
pub struct FitStage {
    pub model: FaceModel3d,
    pub k: usize,
    pub options: FitOptions,
    /// Focal length in pixels; None: the default 60° horizontal field of view.
    pub focal_px: Option<f32>,
    camera: Option<Camera>,
    last: Option<FrameFit>,
}

impl FitStage {
    pub fn new(
        model: FaceModel3d,
        k: usize,
        options: FitOptions,
        focal_px: Option<f32>,
    ) -> FitStage {
        FitStage {
            model,
            k,
            options,
            focal_px,
            camera: None,
            last: None,
        }
    }

    /// The camera for frames of this size (fixed after the first frame, as the paper calibrates
    /// once).
    pub fn camera(&mut self, width: u32, height: u32) -> Camera {
        *self.camera.get_or_insert_with(|| match self.focal_px {
            Some(f) => Camera::with_focal(f, width, height),
            None => Camera::from_frame_size(width, height),
        })
    }
}

/// Time spent per stage on one frame, milliseconds.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Times {
    pub decode_ms: f64,
    pub detect_ms: f64,
    pub asm_ms: f64,
    pub fit_ms: f64,
}

#[derive(Clone, Debug)]
pub struct FrameResult {
    pub index: usize,
    pub timestamp_s: f64,
    pub track: TrackedFrame,
    pub fit: Option<FrameFit>,
    /// Why the fit failed on this frame (the previous pose is kept as the next warm start).
    pub fit_error: Option<String>,
    pub times: Times,
}

pub struct Pipeline {
    pub tracker: Tracker,
    pub fit: Option<FitStage>,
}

impl Pipeline {
    /// The shipped ASM with the default tracker, and a default fit of `model` with `k` bases:
    /// what the demo, the app and most callers run.
    pub fn with_fit(model: FaceModel3d, k: usize) -> Pipeline {
        Pipeline {
            tracker: Tracker::new(
                crate::asm::AsmModel::default_model(),
                crate::track::TrackerOptions::default(),
            ),
            fit: Some(FitStage::new(model, k, FitOptions::default(), None)),
        }
    }

    /// Whether the tracker's output is smoothed.
    pub fn tracker_smoothing(&self) -> bool {
        self.tracker.options().smoothing.is_some()
    }

    pub fn process(&mut self, frame: &Frame, decode_ms: f64) -> FrameResult {
        let gray = frame.gray();
        let track = self.tracker.process(&gray, frame.timestamp_s);
        let mut times = Times {
            decode_ms,
            detect_ms: track.times.detect_ms,
            asm_ms: track.times.asm_ms,
            fit_ms: 0.0,
        };
        let (mut fit, mut fit_error) = (None, None);
        if let (Some(stage), Some(shape)) = (self.fit.as_mut(), track.shape.as_ref()) {
            let camera = stage.camera(frame.rgb.width(), frame.rgb.height());
            let t = Instant::now();
            // A frame after a loss or a re-detection starts cold: the old pose may be far off.
            let warm = if track.detected {
                None
            } else {
                stage.last.as_ref()
            };
            match pose_and_coeffs(&stage.model, &camera, shape, stage.k, &stage.options, warm) {
                Ok(f) => {
                    stage.last = Some(f.clone());
                    fit = Some(f);
                }
                Err(e) => fit_error = Some(e.to_string()),
            }
            times.fit_ms = t.elapsed().as_secs_f64() * 1e3;
        }
        if track.shape.is_none() {
            if let Some(stage) = self.fit.as_mut() {
                stage.last = None;
            }
        }
        FrameResult {
            index: frame.index,
            timestamp_s: frame.timestamp_s,
            track,
            fit,
            fit_error,
            times,
        }
    }
}

/// How a run over a video ended.
#[derive(Clone, Debug, Default)]
pub struct RunSummary {
    pub frames: usize,
    /// A decode error that ended the run early: the frames before it were processed.
    pub error: Option<String>,
}

/// Runs the pipeline over `source` from its current position, at most `max_frames` frames,
/// handing each result to `on_frame` (which returns false to stop). A decode error ends the run
/// and is reported in the summary, after every frame before it has been handed over.
pub fn run(
    source: &mut dyn FrameSource,
    pipeline: &mut Pipeline,
    max_frames: Option<usize>,
    on_frame: &mut dyn FnMut(&FrameResult) -> bool,
) -> Result<RunSummary> {
    let mut summary = RunSummary::default();
    while max_frames.is_none_or(|m| summary.frames < m) {
        let t = Instant::now();
        let frame = match source.next_frame() {
            Ok(Some(f)) => f,
            Ok(None) => break,
            Err(e) => {
                summary.error = Some(e.to_string());
                break;
            }
        };
        let decode_ms = t.elapsed().as_secs_f64() * 1e3;
        let result = pipeline.process(&frame, decode_ms);
        summary.frames += 1;
        if !on_frame(&result) {
            break;
        }
    }
    Ok(summary)
}
