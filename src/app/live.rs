//! A live camera in the app: the tracking task on the core's live run (frames dropped, never
//! queued, when tracking is busy), recording on request, the clip's live read-outs (latency
//! from arrival to display, the camera's, tracking's and display's frame rates, frames
//! dropped), and the "Open camera…" window (device and mode).

use super::clip::FitSet;
use super::commands::{Command, Commands};
use super::frames::FrameImage;
use super::task::{Task, Wake};
use super::worker::{fit_stage, Input, TrackEnd, Tracked};
use crate::io::record::{Recorded, Recorder};
use crate::io::video::camera::{self, CameraDevice, CameraMode};
use crate::io::video::live::{Capture, CaptureCounts, LatencyStats, LiveInfo, LiveSource};
use crate::landmarks::asm::AsmModel;
use crate::landmarks::track::{Tracker, TrackerOptions};
use crate::pipeline::{self, FitStage, Pipeline};
use eframe::egui;
use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::mpsc::{Receiver, TryRecvError};
use std::time::{Duration, Instant};

/// What the UI asks of the live task.
pub enum Control {
    /// Record from the next frame on to this MP4 (its track beside it as .csv).
    Record(PathBuf),
    StopRecording,
    /// Fit from the next frame on with this stage (a 3D model built or chosen while live).
    Fit(Box<FitStage>),
}

/// What the live task tells beside the frames.
#[derive(Clone, Debug)]
pub enum LiveReport {
    /// The camera is streaming.
    Opened(LiveInfo),
    /// Frame `index` of the clip reached the program at `arrived`; the camera's counts then.
    Arrived {
        index: usize,
        arrived: Instant,
        counts: CaptureCounts,
    },
    /// A recording began (its first frame is the clip's frame `first`).
    Recording { path: PathBuf, first: usize },
    /// A recording ended: what it holds, or why it failed.
    Recorded(Result<Recorded, String>),
    /// The stage sent with [`Control::Fit`] fits from the clip's frame `first` on.
    Refitting { first: usize },
}

/// Opens a live input (the stand-in camera renders its frames first).
pub fn open_live(input: &Input) -> Result<Box<dyn LiveSource>, String> {
    match input {
        Input::Camera { index, mode } => camera::open(*index, *mode).map_err(|e| e.to_string()),
        Input::SyntheticCamera(o) => crate::eval::synth::live::SynthLive::new((**o).clone())
            .map(|s| Box::new(s) as Box<dyn LiveSource>)
            .map_err(|e| e.to_string()),
        other => Err(format!("{other:?} is not a live input")),
    }
}

/// Tracks a live input until the camera stops or the task is cancelled; `control` starts and
/// stops recordings.
pub fn track_live(
    input: Input,
    fits: &FitSet,
    control: Receiver<Control>,
    wake: Wake,
) -> Task<Tracked, TrackEnd> {
    let stage = fit_stage(fits, None);
    let k = fits.k;
    Task::spawn("live", wake, move |rep| {
        let source = open_live(&input)?;
        let info = source.info().clone();
        rep.item(Tracked::Opened {
            fps: info.fps,
            size: (info.width, info.height),
            total: None,
        });
        rep.item(Tracked::Live(LiveReport::Opened(info.clone())));
        let capture = Capture::start(source).map_err(|e| e.to_string())?;
        let mut pipeline = Pipeline {
            tracker: Tracker::new(AsmModel::default_model(), TrackerOptions::default()),
            fit: Some(stage),
        };
        let mut recorder: Option<Recorder> = None;
        let finish = |r: Recorder| {
            Tracked::Live(LiveReport::Recorded(r.finish().map_err(|e| e.to_string())))
        };
        let summary = pipeline::run_live(&capture, &mut pipeline, &mut |item| {
            let mut refitting = false;
            loop {
                match control.try_recv() {
                    Ok(Control::Record(path)) => {
                        if let Some(r) = recorder.take() {
                            rep.item(finish(r));
                        }
                        match Recorder::start(&path, info.width, info.height, info.fps, Some(k)) {
                            Ok(r) => {
                                recorder = Some(r);
                                rep.item(Tracked::Live(LiveReport::Recording {
                                    path,
                                    first: item.frame.index,
                                }));
                            }
                            Err(e) => {
                                rep.item(Tracked::Live(LiveReport::Recorded(Err(e.to_string()))));
                            }
                        }
                    }
                    Ok(Control::StopRecording) => {
                        if let Some(r) = recorder.take() {
                            rep.item(finish(r));
                        }
                    }
                    Ok(Control::Fit(stage)) => {
                        item.pipeline.fit = Some(*stage);
                        refitting = true;
                    }
                    Err(TryRecvError::Empty | TryRecvError::Disconnected) => break,
                }
            }
            let index = item.frame.index;
            let image = FrameImage::new(item.frame.rgb);
            if let Some(r) = recorder.as_mut() {
                if !r.add(image.full.clone(), item.result) {
                    if let Some(r) = recorder.take() {
                        rep.item(finish(r));
                    }
                }
            }
            let sent = rep.item(Tracked::Frame(Box::new((item.result.clone(), image, None))))
                && rep.item(Tracked::Live(LiveReport::Arrived {
                    index,
                    arrived: item.arrived,
                    counts: item.counts,
                }))
                && (!refitting
                    || rep.item(Tracked::Live(LiveReport::Refitting { first: index + 1 })));
            sent && !rep.cancelled()
        });
        drop(capture);
        if let Some(r) = recorder.take() {
            rep.item(finish(r));
        }
        Ok(summary.error)
    })
}

/// How long the frame rates are averaged over.
const RATE_WINDOW: Duration = Duration::from_secs(2);

/// How many recent arrivals are kept (for the latency of the frame shown).
const ARRIVALS_KEPT: usize = 256;

/// What the clip of a live camera knows beside its frames.
#[derive(Debug, Default)]
pub struct LiveState {
    pub info: Option<LiveInfo>,
    pub counts: CaptureCounts,
    /// When recent frames arrived, by clip index.
    arrivals: VecDeque<(usize, Instant)>,
    /// (when, frames delivered, frames tracked) over the last [`RATE_WINDOW`].
    rates: VecDeque<(Instant, usize, usize)>,
    /// (when shown) of the frames shown for the first time, over the last [`RATE_WINDOW`].
    shown: VecDeque<Instant>,
    /// The last frame shown, to count each once.
    last_shown: Option<usize>,
    /// Arrival to display of every frame shown.
    pub latency: LatencyStats,
    /// The latency of the frame shown last, ms.
    pub last_latency_ms: Option<f64>,
    /// The recording under way: its MP4 and the clip's frame it began with.
    pub recording: Option<(PathBuf, usize)>,
    /// The last recording finished (or why it failed).
    pub recorded: Option<Result<Recorded, String>>,
}

impl LiveState {
    /// Takes in one report of the live task.
    pub fn take(&mut self, r: LiveReport) {
        match r {
            LiveReport::Opened(info) => self.info = Some(info),
            LiveReport::Arrived {
                index,
                arrived,
                counts,
            } => {
                self.counts = counts;
                self.arrivals.push_back((index, arrived));
                if self.arrivals.len() > ARRIVALS_KEPT {
                    self.arrivals.pop_front();
                }
                let now = Instant::now();
                self.rates.push_back((now, counts.delivered, index + 1));
                while self
                    .rates
                    .front()
                    .is_some_and(|(t, ..)| now.duration_since(*t) > RATE_WINDOW)
                {
                    self.rates.pop_front();
                }
            }
            LiveReport::Recording { path, first } => {
                self.recording = Some((path, first));
                self.recorded = None;
            }
            LiveReport::Recorded(r) => {
                self.recording = None;
                self.recorded = Some(r);
            }
            // The clip's fit sets take it in (`take_in_tracking`).
            LiveReport::Refitting { .. } => {}
        }
    }

    /// Notes that frame `index` is on screen now: its latency when it is shown the first time.
    pub fn shown(&mut self, index: usize) {
        if self.last_shown.is_some_and(|l| l >= index) {
            return;
        }
        self.last_shown = Some(index);
        let now = Instant::now();
        if let Some(&(_, arrived)) = self.arrivals.iter().find(|(i, _)| *i == index) {
            let ms = now.duration_since(arrived).as_secs_f64() * 1e3;
            self.latency.add(ms);
            self.last_latency_ms = Some(ms);
        }
        self.shown.push_back(now);
        while self
            .shown
            .front()
            .is_some_and(|t| now.duration_since(*t) > RATE_WINDOW)
        {
            self.shown.pop_front();
        }
    }

    /// Frames per second of the camera and of tracking, over the last seconds.
    pub fn rates(&self) -> Option<(f64, f64)> {
        let (a, b) = (self.rates.front()?, self.rates.back()?);
        let span = b.0.duration_since(a.0).as_secs_f64();
        (span > 0.2).then(|| ((b.1 - a.1) as f64 / span, (b.2 - a.2) as f64 / span))
    }

    /// New frames shown per second.
    pub fn display_fps(&self) -> Option<f64> {
        let (a, b) = (self.shown.front()?, self.shown.back()?);
        let span = b.duration_since(*a).as_secs_f64();
        (span > 0.2).then(|| (self.shown.len() - 1) as f64 / span)
    }
}

/// The live read-outs and buttons of the top bar.
pub fn bar(
    ui: &mut egui::Ui,
    live: &LiveState,
    running: bool,
    following: bool,
    out: &mut Commands,
) {
    if !running {
        ui.label("camera stopped");
        return;
    }
    ui.colored_label(egui::Color32::from_rgb(230, 70, 60), "LIVE");
    let (camera, tracking) = live.rates().unwrap_or((0.0, 0.0));
    let display = live.display_fps().unwrap_or(0.0);
    ui.small(format!(
        "camera {camera:.1} · tracking {tracking:.1} · display {display:.1} fps"
    ))
    .on_hover_text("frames per second over the last 2 s");
    if let Some(ms) = live.last_latency_ms {
        ui.small(format!(
            "latency {ms:.0} ms (p95 {:.0})",
            live.latency.quantile_ms(0.95)
        ))
        .on_hover_text("from the frame's arrival to its display");
    }
    ui.small(format!("{} dropped", live.counts.dropped))
        .on_hover_text("frames the camera sent while tracking was busy: dropped, not queued");
    if !following && ui.button("back to live").clicked() {
        out.push(Command::FollowLive);
    }
    match &live.recording {
        Some((path, _)) => {
            if ui
                .button("Stop recording")
                .on_hover_text(path.display().to_string())
                .clicked()
            {
                out.push(Command::StopRecording);
            }
        }
        None => {
            if ui
                .button("Record…")
                .on_hover_text("the frames tracked to an MP4 with their track CSV beside it")
                .clicked()
            {
                out.push(Command::RecordDialog);
            }
        }
    }
}

/// The "Open camera…" window: the cameras found (listed on a thread), a mode for each, and the
/// synthetic stand-in.
#[derive(Default)]
pub struct CameraDialog {
    pub open: bool,
    listing: Option<Task<(), Result<Vec<CameraDevice>, String>>>,
    devices: Vec<CameraDevice>,
    /// Why there is no camera to offer.
    pub problem: Option<String>,
    chosen: Option<(usize, Option<CameraMode>)>,
}

impl CameraDialog {
    /// Opens the window and lists the cameras afresh; the error, when there is none, is
    /// returned once the listing ends (from [`Self::ui`]).
    pub fn show(&mut self, wake: Wake) {
        self.open = true;
        self.problem = None;
        self.listing = Some(Task::spawn("cameras", wake, |_| {
            camera::list().map_err(|e| e.to_string())
        }));
    }

    /// Whether the cameras are still being listed.
    pub fn listing(&self) -> bool {
        self.listing.is_some()
    }

    /// Draws the window; returns an error to show in the app's banner once, when the listing
    /// found no camera.
    pub fn ui(&mut self, ctx: &egui::Context, out: &mut Commands) -> Option<String> {
        let mut problem = None;
        if let Some(task) = &mut self.listing {
            task.poll();
            if let Some(r) = task.take_result() {
                self.listing = None;
                match r.and_then(|r| r) {
                    Ok(d) if d.is_empty() => {
                        problem = Some(camera::not_found(0, 0).to_string());
                        self.devices.clear();
                    }
                    Ok(d) => {
                        self.chosen = d
                            .first()
                            .map(|c| (c.index, CameraMode::preferred(&c.modes)));
                        self.devices = d;
                    }
                    Err(e) => problem = Some(e),
                }
                self.problem = problem.clone();
            }
        }
        if !self.open {
            return problem;
        }
        let mut open = self.open;
        egui::Window::new("Open camera")
            .open(&mut open)
            .collapsible(false)
            .show(ctx, |ui| {
                if self.listing.is_some() {
                    ui.horizontal(|ui| {
                        ui.spinner();
                        ui.label("looking for cameras…");
                    });
                }
                if let Some(p) = &self.problem {
                    ui.colored_label(egui::Color32::from_rgb(240, 90, 80), p);
                }
                for d in &self.devices {
                    let selected = self.chosen.is_some_and(|(i, _)| i == d.index);
                    if ui
                        .radio(selected, format!("{}: {}", d.index, d.name))
                        .on_hover_text(&d.description)
                        .clicked()
                    {
                        self.chosen = Some((d.index, CameraMode::preferred(&d.modes)));
                    }
                    if let (true, Some((_, mode))) = (selected, self.chosen.as_mut()) {
                        let text = mode.map_or("default mode".into(), |m| m.to_string());
                        egui::ComboBox::from_id_salt(("mode", d.index))
                            .selected_text(text)
                            .show_ui(ui, |ui| {
                                for m in &d.modes {
                                    ui.selectable_value(mode, Some(*m), m.to_string());
                                }
                            });
                    }
                    if let Some(e) = &d.modes_error {
                        ui.small(format!("modes unknown: {e}"));
                    }
                }
                ui.horizontal(|ui| {
                    if let Some((index, mode)) = self.chosen {
                        if ui.button("Open").clicked() {
                            out.push(Command::Open(Input::Camera { index, mode }));
                            self.open = false;
                        }
                    }
                    if ui
                        .button("synthetic camera")
                        .on_hover_text(
                            "a stand-in: a synthetic talking head delivered in real time \
                             (640 x 480, 30 fps)",
                        )
                        .clicked()
                    {
                        out.push(Command::Open(Input::SyntheticCamera(Box::default())));
                        self.open = false;
                    }
                });
            });
        self.open &= open;
        problem
    }
}
