//! The whole method on a video, frame by frame: decode, track the 68 landmarks (detecting when
//! needed), and fit the 3D face. One `FrameResult` per frame is the single record that the CLI's
//! CSV, the evaluations and (later) the GUI's plots all read.

use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::face3d::FaceModel3d;
use crate::fit::{Chain, FitOptions, FrameFit};
use crate::io::video::{Damage, Frame, FrameSource};
use crate::landmarks::track::{TrackedFrame, Tracker};
use crate::shape::Shape;
use std::sync::Arc;
use std::time::Instant;

/// The per-frame 3D fit: a model, how many bases, and the warm start it carries between frames;
/// optionally more basis counts fitted beside it (the RMS curves of the app's plot and of
/// `rms-vs-k`), each along its own [`Chain`].
pub struct FitStage {
    pub model: FaceModel3d,
    pub options: FitOptions,
    /// Focal length in pixels; None: the default 60° horizontal field of view.
    pub focal_px: Option<f32>,
    camera: Option<Camera>,
    /// The fit's own chain first, then one per extra basis count.
    chains: Vec<Chain>,
}

/// What the fit stage made of one frame.
#[derive(Clone, Debug, Default)]
pub struct FitOutcome {
    pub fit: Option<FrameFit>,
    /// Why the fit failed on this frame (the previous pose is kept as the next warm start).
    pub error: Option<Arc<Error>>,
    /// RMS (px) of the fit with each of [`FitStage::curve_ks`] bases; None where that fit failed
    /// or there was no face.
    pub curve_rms: Vec<Option<f32>>,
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
            options,
            focal_px,
            camera: None,
            chains: vec![Chain::new(k)],
        }
    }

    /// Also fits each of `ks` (those other than the fit's own k) on every frame.
    pub fn with_curves(mut self, ks: &[usize]) -> FitStage {
        let k = self.k();
        self.chains
            .extend(ks.iter().filter(|&&c| c != k).map(|&c| Chain::new(c)));
        self
    }

    /// The fit's basis count.
    pub fn k(&self) -> usize {
        self.chains[0].k
    }

    /// The basis counts of [`FitOutcome::curve_rms`], the fit's own first.
    pub fn curve_ks(&self) -> Vec<usize> {
        self.chains.iter().map(|c| c.k).collect()
    }

    /// Starts from this camera instead of one made from the first frame's size.
    pub fn set_camera(&mut self, camera: Camera) {
        self.camera = Some(camera);
    }

    /// The camera for frames of this size (fixed after the first frame, as the paper calibrates
    /// once).
    pub fn camera(&mut self, width: u32, height: u32) -> Camera {
        *self.camera.get_or_insert_with(|| match self.focal_px {
            Some(f) => Camera::with_focal(f, width, height),
            None => Camera::from_frame_size(width, height),
        })
    }

    /// Fits one frame's shape (None: a lost face) with every chain; `cold` for a re-detection.
    pub fn fit(&mut self, camera: &Camera, shape: Option<&Shape>, cold: bool) -> FitOutcome {
        let mut out = FitOutcome::default();
        for (j, chain) in self.chains.iter_mut().enumerate() {
            let r = chain.step(&self.model, camera, shape, cold, &self.options);
            out.curve_rms
                .push(r.as_ref().and_then(|r| r.as_ref().ok()).map(|f| f.rms_px));
            if j == 0 {
                match r {
                    Some(Ok(f)) => out.fit = Some(f),
                    Some(Err(e)) => out.error = Some(Arc::new(e)),
                    None => {}
                }
            }
        }
        out
    }
}

/// Time spent per stage on one frame, milliseconds.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Times {
    /// Decoding the frame and making the grey image the tracker reads.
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
    pub fit_error: Option<Arc<Error>>,
    /// RMS of the fit stage's extra basis counts ([`FitStage::curve_ks`]), empty without one.
    pub curve_rms: Vec<Option<f32>>,
    /// The camera the fit used (None without a fit stage).
    pub camera: Option<Camera>,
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
                crate::landmarks::asm::AsmModel::default_model(),
                crate::landmarks::track::TrackerOptions::default(),
            ),
            fit: Some(FitStage::new(model, k, FitOptions::default(), None)),
        }
    }

    /// Whether the tracker's output is smoothed.
    pub fn tracker_smoothing(&self) -> bool {
        self.tracker.options().smoothing.is_some()
    }

    pub fn process(&mut self, frame: &Frame, decode_ms: f64) -> FrameResult {
        // The grey image the tracker reads counts with the decode, as the peers' decoders hand
        // them grey frames (about a fifth of the tracking's time on franck.mp4, once counted
        // nowhere).
        let t = Instant::now();
        let gray = frame.gray();
        let decode_ms = decode_ms + t.elapsed().as_secs_f64() * 1e3;
        let track = self.tracker.process(&gray, frame.timestamp_s);
        let mut times = Times {
            decode_ms,
            detect_ms: track.times.detect_ms,
            asm_ms: track.times.asm_ms,
            fit_ms: 0.0,
        };
        let (mut outcome, mut camera) = (FitOutcome::default(), None);
        if let Some(stage) = self.fit.as_mut() {
            let c = stage.camera(frame.rgb.width(), frame.rgb.height());
            let t = Instant::now();
            outcome = stage.fit(&c, track.shape.as_ref(), track.detected);
            times.fit_ms = t.elapsed().as_secs_f64() * 1e3;
            camera = Some(c);
        }
        FrameResult {
            index: frame.index,
            timestamp_s: frame.timestamp_s,
            track,
            fit: outcome.fit,
            fit_error: outcome.error,
            curve_rms: outcome.curve_rms,
            camera,
            times,
        }
    }
}

/// What [`run`] hands to its caller, frame by frame in display order.
pub enum Item<'a> {
    /// A decoded frame and what the pipeline made of it.
    Frame(Frame, &'a FrameResult),
    /// A frame the source could not decode.
    Damaged {
        index: usize,
        timestamp_s: f64,
        /// Why (the same for every frame of a damaged span).
        reason: &'a str,
    },
}

/// How a run over a video ended.
#[derive(Clone, Debug, Default)]
pub struct RunSummary {
    /// Frames decoded and processed.
    pub frames: usize,
    /// The spans of frames the source could not decode, in order; each of their frames was
    /// handed over as [`Item::Damaged`].
    pub damage: Vec<Damage>,
    /// An error that ended the run early (damage does not): the frames before it were handed
    /// over.
    pub error: Option<String>,
}

impl RunSummary {
    /// Frames lost to damage.
    pub fn frames_damaged(&self) -> usize {
        self.damage.iter().map(|d| d.frames.len()).sum()
    }
}

/// Counts and per-stage time sums over a run, fed every [`Item`] the run hands over.
#[derive(Clone, Debug, Default)]
pub struct Tally {
    /// Frames decoded (the per-frame times are over these).
    pub frames: usize,
    /// Frames that could not be decoded.
    pub damaged: usize,
    pub tracked: usize,
    /// Face detections: the first frame and every re-detection.
    pub detections: usize,
    pub fit_failures: usize,
    pub times: Times,
}

impl Tally {
    pub fn add(&mut self, item: &Item<'_>) {
        let Item::Frame(_, r) = item else {
            self.damaged += 1;
            return;
        };
        self.frames += 1;
        self.tracked += r.track.shape.is_some() as usize;
        self.detections += r.track.detected as usize;
        self.fit_failures += r.fit_error.is_some() as usize;
        self.times.decode_ms += r.times.decode_ms;
        self.times.detect_ms += r.times.detect_ms;
        self.times.asm_ms += r.times.asm_ms;
        self.times.fit_ms += r.times.fit_ms;
    }

    /// Every frame of the run, decoded or not.
    pub fn total(&self) -> usize {
        self.frames + self.damaged
    }

    /// Frames per second of a stage that took `ms` in all over the decoded frames.
    pub fn fps(&self, ms: f64) -> f64 {
        self.frames as f64 / (ms / 1e3).max(1e-9)
    }

    /// Frames per second of tracking (detection and landmark search), decode excluded.
    pub fn fps_track(&self) -> f64 {
        self.fps(self.times.detect_ms + self.times.asm_ms)
    }
}

/// Runs the pipeline over `source` from its current position, at most `max_frames` frames
/// (damaged ones included), handing each frame, or each frame lost to damage, to `on_item`
/// (which returns false to stop). Damage does not stop the run: the tracker treats the gap as a
/// loss, so the next good frame is detected afresh and fitted cold. Any other decode error ends
/// the run and is reported in the summary, after every frame before it has been handed over.
pub fn run(
    source: &mut dyn FrameSource,
    pipeline: &mut Pipeline,
    max_frames: Option<usize>,
    on_item: &mut dyn FnMut(Item<'_>) -> bool,
) -> Result<RunSummary> {
    let mut summary = RunSummary::default();
    let mut handed = 0;
    while max_frames.is_none_or(|m| handed < m) {
        let t = Instant::now();
        let frame = match source.next_frame() {
            Ok(Some(f)) => f,
            Ok(None) => break,
            Err(Error::Damaged { damage, .. }) => {
                pipeline.tracker.reset();
                let start = damage.frames.start;
                let room = max_frames.map_or(usize::MAX, |m| m - handed);
                let mut end = damage.frames.end.min(start.saturating_add(room));
                let mut go_on = true;
                for index in start..end {
                    let timestamp_s = source
                        .timestamp_s(index)
                        .unwrap_or(index as f64 / source.fps());
                    go_on = on_item(Item::Damaged {
                        index,
                        timestamp_s,
                        reason: &damage.reason,
                    });
                    if !go_on {
                        end = index + 1;
                        break;
                    }
                }
                handed += end - start;
                summary.damage.push(Damage {
                    frames: start..end,
                    reason: damage.reason,
                });
                if !go_on {
                    break;
                }
                continue;
            }
            Err(e) => {
                summary.error = Some(e.to_string());
                break;
            }
        };
        let decode_ms = t.elapsed().as_secs_f64() * 1e3;
        let result = pipeline.process(&frame, decode_ms);
        summary.frames += 1;
        handed += 1;
        if !on_item(Item::Frame(frame, &result)) {
            break;
        }
    }
    Ok(summary)
}

/// What [`run_live`] hands over for each frame it tracked.
pub struct LiveItem<'a> {
    /// The frame, its `index` its place among the frames tracked (0, 1, 2, ... as a recording
    /// of them numbers them), its timestamp the device's.
    pub frame: Frame,
    pub result: &'a FrameResult,
    /// The device's number of the frame (gaps: frames dropped while tracking was busy).
    pub device_index: usize,
    /// When the frame reached the program.
    pub arrived: std::time::Instant,
    /// Frames delivered and dropped so far.
    pub counts: crate::io::video::live::CaptureCounts,
    /// The pipeline, for a change that takes effect from the next frame on (a new 3D model).
    pub pipeline: &'a mut Pipeline,
}

/// How a live run went.
#[derive(Clone, Debug, Default)]
pub struct LiveSummary {
    /// Frames tracked.
    pub tracked: usize,
    /// Frames the camera delivered, and of them dropped because tracking was busy.
    pub counts: crate::io::video::live::CaptureCounts,
    /// The device time of the last frame tracked, seconds.
    pub last_timestamp_s: f64,
    /// Arrival to result ready (tracking and fit done), per frame tracked.
    pub latency: crate::io::video::live::LatencyStats,
    /// Why the stream ended, when the camera ended it with an error.
    pub error: Option<String>,
}

/// Tracks a live stream as it comes: each frame the capture holds is tracked and handed to
/// `on_frame` (false stops); frames that came while tracking was busy are dropped, never
/// queued, so each result is at most one frame behind the camera.
pub fn run_live(
    capture: &crate::io::video::live::Capture,
    pipeline: &mut Pipeline,
    on_frame: &mut dyn FnMut(LiveItem<'_>) -> bool,
) -> LiveSummary {
    let mut summary = LiveSummary::default();
    loop {
        let live = match capture.take() {
            Ok(Some(f)) => f,
            Ok(None) => break,
            Err(e) => {
                summary.error = Some(e.to_string());
                break;
            }
        };
        let device_index = live.frame.index;
        let frame = Frame {
            index: summary.tracked,
            ..live.frame
        };
        let result = pipeline.process(&frame, 0.0);
        summary.tracked += 1;
        summary.last_timestamp_s = frame.timestamp_s;
        summary
            .latency
            .add(live.arrived.elapsed().as_secs_f64() * 1e3);
        let go_on = on_frame(LiveItem {
            frame,
            result: &result,
            device_index,
            arrived: live.arrived,
            counts: capture.counts(),
            pipeline,
        });
        if !go_on {
            break;
        }
    }
    summary.counts = capture.counts();
    summary
}
