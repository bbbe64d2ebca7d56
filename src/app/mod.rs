//! The desktop app (feature `gui`, eframe on wgpu): a video with its tracked landmarks, the
//! recovered 3D face, the per-frame RMS plot, a timeline and an inspector of the current frame's
//! fit.
//!
//! Data flow: the UI thread owns the [`clip::Clip`]. Background [`task::Task`]s — tracking on the
//! library's pipeline, the frame server, NRSfM builds, refits, file dialogs — send what they make
//! over channels and wake the UI; each UI frame first takes their reports in, then draws from
//! state it owns, so no lock is held while drawing. When tracking ends the app runs the paper's
//! pipeline: it factorises the clip's own bases (§1.2) and refits every frame with them (§1.3).
//! Panels queue [`commands`], applied at the end of the frame.

pub mod clip;
pub mod commands;
pub mod export;
pub mod frames;
pub mod inspector;
pub mod live;
pub mod plot;
pub mod state;
pub mod task;
pub mod teach;
pub mod timeline;
pub mod video_panel;
pub mod view3d;
pub mod worker;

use crate::bases::Reconstruction;
use crate::face3d::FaceModel3d;
use crate::pipeline::FitOutcome;
use clip::{Clip, FitSet, ModelSource};
use commands::{Command, Commands};
use eframe::{egui, egui_wgpu};
use export::Export;
use frames::FrameServer;
use state::{Settings, SETTINGS_KEY};
use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;
use task::{Task, Wake};
use worker::{Input, TrackEnd, Tracked};

/// The width the top bar's timings label needs, points.
const TIMINGS_WIDTH: f32 = 190.0;

/// How the app starts.
#[derive(Clone, Debug, Default)]
pub struct AppOptions {
    /// A video to open; None: the embedded demo clip.
    pub video: Option<PathBuf>,
    /// Ignore saved settings (tests, screenshots).
    pub fresh_settings: bool,
    /// Hide the frame-time read-out (it changes every frame: snapshots leave it out).
    pub hide_timings: bool,
    /// Bytes of decoded frames a clip keeps (None: [`frames::IMAGE_BUDGET_BYTES`]).
    pub image_budget_bytes: Option<usize>,
}

/// Work on the clip's models: a factorisation, then a refit of every frame.
enum ModelJob {
    Build {
        source: ModelSource,
        task: Box<Task<(), Result<Reconstruction, String>>>,
        /// The clip's frames when the build began (a live clip goes on growing).
        frames: usize,
    },
    /// Filling `clip.fits[set]`; the set comes into use when it is complete.
    Refit {
        set: usize,
        task: Task<(usize, FitOutcome), ()>,
    },
}

/// A clip with its background work.
struct Loaded {
    clip: Clip,
    tracking: Task<Tracked, TrackEnd>,
    /// Starts and stops recordings of a live camera (None for a file).
    control: Option<std::sync::mpsc::Sender<live::Control>>,
    frames: FrameServer,
    job: Option<ModelJob>,
    /// The clip's own bases are built and used when tracking ends (not after a cancel).
    own_bases_after_tracking: bool,
    /// A fit set sent to the live task, until it says from which frame it fits with it.
    live_switch: Option<FitSet>,
    /// The live task fits with the newest set from this frame on: the frames before it are
    /// to be refitted.
    live_refit_from: Option<usize>,
}

/// What a file dialog is for.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Dialog {
    OpenVideo,
    /// Where to record a live camera.
    Record,
    Export(Export),
    ModelFile,
}

/// What was on screen while playing: frames drawn, and how many showed their own image and
/// their 3D face.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PlaybackStats {
    pub drawn: usize,
    pub with_image: usize,
    pub with_face: usize,
}

pub struct App {
    pub settings: Settings,
    shipped: Arc<FaceModel3d>,
    now: Loaded,
    clip_id: usize,
    /// A clip being opened: it replaces `now` once it has a frame, or leaves an error.
    pending: Option<Loaded>,
    pub play: timeline::Playback,
    pub errors: Vec<String>,
    commands: Commands,
    dialog: Option<(Dialog, Task<(), Option<PathBuf>>)>,
    /// The outcome of the last export, in words.
    pub notice: Option<String>,
    video: video_panel::VideoPanel,
    plot: plot::RmsPlot,
    view3d: view3d::View3d,
    inspector: inspector::Inspector,
    pub teach: teach::Teach,
    /// The RMS shown in the inspector on the last frame drawn.
    rms_readout: Option<f32>,
    /// CPU time of the last `ui` calls, ms.
    frame_ms: VecDeque<f32>,
    hide_timings: bool,
    image_budget: usize,
    wake: Wake,
    pub stats: PlaybackStats,
    /// When the frame shown last changed while playing (the displayed frame rate).
    frame_changes: VecDeque<Instant>,
    pub camera_dialog: live::CameraDialog,
    /// A live clip shows its newest frame (until the user steps or seeks).
    live_follow: bool,
    /// The last recording of a live camera that was written out.
    last_recording: Option<crate::io::record::Recorded>,
}

impl App {
    pub fn new(cc: &eframe::CreationContext<'_>, opts: AppOptions) -> App {
        let settings: Settings = match (opts.fresh_settings, cc.storage) {
            (false, Some(st)) => eframe::get_value(st, SETTINGS_KEY).unwrap_or_default(),
            _ => Settings::default(),
        };
        let ctx = cc.egui_ctx.clone();
        let wake: Wake = Arc::new(move || ctx.request_repaint());
        let shipped = Arc::new(crate::face3d::default_model());
        let image_budget = opts
            .image_budget_bytes
            .unwrap_or(frames::IMAGE_BUDGET_BYTES);
        let now = load(
            Input::Demo,
            &shipped,
            settings.k,
            image_budget,
            wake.clone(),
        );
        let mut app = App {
            now,
            clip_id: 0,
            settings,
            shipped,
            pending: None,
            play: Default::default(),
            errors: Vec::new(),
            commands: Default::default(),
            dialog: None,
            notice: None,
            video: Default::default(),
            plot: Default::default(),
            view3d: view3d::View3d::new(cc.wgpu_render_state.as_ref()),
            inspector: Default::default(),
            teach: Default::default(),
            rms_readout: None,
            frame_ms: VecDeque::new(),
            hide_timings: opts.hide_timings,
            image_budget,
            wake,
            stats: PlaybackStats::default(),
            frame_changes: VecDeque::new(),
            camera_dialog: Default::default(),
            live_follow: true,
            last_recording: None,
        };
        app.inspector.hide_times = opts.hide_timings;
        if let Some(p) = opts.video {
            // The demo stays up until the file has a frame (or fails to open).
            app.open(Input::File(p));
        }
        app
    }

    /// The frame shown.
    pub fn current_frame(&self) -> usize {
        self.play.current
    }

    /// Frames tracked so far of the clip shown, and whether its tracking has stopped.
    pub fn tracked_frames(&self) -> (usize, bool) {
        (self.now.clip.frames.len(), self.now.clip.tracking_done)
    }

    /// The clip shown.
    pub fn clip(&self) -> &Clip {
        &self.now.clip
    }

    /// Whether a clip being opened has neither failed nor replaced the shown one yet.
    pub fn opening(&self) -> bool {
        self.pending.is_some()
    }

    /// Whether a model build or refit is running on the clip shown.
    pub fn model_work(&self) -> bool {
        self.now.job.is_some()
    }

    /// Whether the 3D view still waits on its expression ratio image (made in the background).
    pub fn view_pending(&self) -> bool {
        self.view3d.ratio_pending()
    }

    /// The picture of the 3D view as last rendered.
    pub fn view_image(&self) -> Option<&image::RgbaImage> {
        self.view3d.last_image.as_ref()
    }

    /// The 3D model the fits in use were made with.
    pub fn model(&self) -> &FaceModel3d {
        &self.now.clip.fit_set().model
    }

    /// Where the model in use came from.
    pub fn model_source(&self) -> &ModelSource {
        &self.now.clip.fit_set().source
    }

    /// The RMS read-out of the inspector (px) as last drawn.
    pub fn rms_readout(&self) -> Option<f32> {
        self.rms_readout
    }

    /// CPU time of recent frames (ms), oldest first.
    pub fn frame_times_ms(&self) -> Vec<f32> {
        self.frame_ms.iter().copied().collect()
    }

    /// Frames shown per second while playing, over the last second.
    pub fn display_fps(&self) -> Option<f64> {
        let (first, last) = (self.frame_changes.front()?, self.frame_changes.back()?);
        let span = last.duration_since(*first).as_secs_f64();
        (self.frame_changes.len() > 2 && span > 0.0)
            .then(|| (self.frame_changes.len() - 1) as f64 / span)
    }

    /// The last recording of a live camera written out (its MP4, its track CSV, its frames).
    pub fn last_recording(&self) -> Option<&crate::io::record::Recorded> {
        self.last_recording.as_ref()
    }

    /// Queues a command (as the menus, drag and drop and the command line do).
    pub fn queue(&mut self, c: Command) {
        self.commands.push(c);
    }

    fn open(&mut self, input: Input) {
        self.pending = Some(load(
            input,
            &self.shipped,
            self.settings.k,
            self.image_budget,
            self.wake.clone(),
        ));
    }

    /// Takes in every background report: dialogs, dropped files, the clip being opened, and the
    /// clip shown.
    fn poll(&mut self, ctx: &egui::Context) {
        if let Some((purpose, task)) = &mut self.dialog {
            task.poll();
            if let Some(r) = task.take_result() {
                match (r, *purpose) {
                    (Ok(Some(p)), Dialog::OpenVideo) => {
                        self.commands.push(Command::Open(Input::File(p)))
                    }
                    (Ok(Some(p)), Dialog::Record) => self.commands.push(Command::Record(p)),
                    (Ok(Some(p)), Dialog::Export(e)) => self.commands.push(Command::ExportTo(e, p)),
                    (Ok(Some(p)), Dialog::ModelFile) => {
                        self.commands.push(Command::UseModel(ModelSource::File(p)))
                    }
                    (Ok(None), _) => {}
                    (Err(e), _) => self.errors.push(format!("file dialog: {e}")),
                }
                self.dialog = None;
            }
        }
        let dropped: Vec<PathBuf> = ctx.input(|i| {
            i.raw
                .dropped_files
                .iter()
                .map(|f| f.path().to_path_buf())
                .filter(|p| !p.as_os_str().is_empty())
                .collect()
        });
        if let Some(p) = dropped.into_iter().next() {
            self.commands.push(Command::Open(Input::File(p)));
        }
        if let Some(p) = &mut self.pending {
            take_in_tracking(p);
            if !p.clip.frames.is_empty() {
                let p = self.pending.take().expect("checked above");
                if let Input::File(path) = &p.clip.input {
                    self.settings.remember(path);
                }
                self.now = p;
                self.clip_id += 1;
                self.play = Default::default();
                self.live_follow = true;
                self.inspector.coeff_override = None;
            } else if p.clip.tracking_done {
                let msg = p
                    .clip
                    .error
                    .clone()
                    .unwrap_or_else(|| format!("{}: the video has no frames", p.clip.name));
                self.errors.push(msg);
                self.pending = None;
            }
        }
        take_in_tracking(&mut self.now);
        if let Some(r) = self.now.clip.live.as_mut().and_then(|l| l.recorded.take()) {
            match r {
                Ok(r) => {
                    self.notice = Some(format!(
                        "recorded {} frames to {} and {}",
                        r.frames,
                        r.mp4.display(),
                        r.csv.display()
                    ));
                    self.last_recording = Some(r);
                }
                Err(e) => self.errors.push(format!("recording: {e}")),
            }
        }
        self.take_in_model_work();
    }

    /// Takes in a running build or refit; starts the clip's own bases once tracking has ended.
    fn take_in_model_work(&mut self) {
        let n = &mut self.now;
        if n.own_bases_after_tracking && n.clip.tracking_done && n.job.is_none() {
            n.own_bases_after_tracking = false;
            if n.clip.tracked() >= 4 && n.clip.error.is_none() {
                self.commands
                    .push(Command::UseModel(ModelSource::OwnRobust));
            }
        }
        let n = &mut self.now;
        if let Some(first) = n.live_refit_from.take() {
            let c = &n.clip;
            let track = c.frames[..first.min(c.frames.len())]
                .iter()
                .map(|f| (f.track.shape, f.track.detected))
                .collect();
            let set = c.live_set();
            let task = worker::refit(&c.fits[set], c.camera(), track, self.wake.clone());
            n.job = Some(ModelJob::Refit { set, task });
        }
        match &mut n.job {
            None => {}
            Some(ModelJob::Build {
                source,
                task,
                frames,
            }) => {
                task.poll();
                if let Some(r) = task.take_result() {
                    let (source, frames) = (source.clone(), *frames);
                    n.job = None;
                    match r.and_then(|r| r) {
                        Ok(rec) => {
                            let live = n.clip.is_live().then_some(frames);
                            self.refit(source, Arc::new(rec.model), live)
                        }
                        Err(e) => {
                            self.errors
                                .push(format!("{}: {}: {e}", n.clip.name, source.label()))
                        }
                    }
                }
            }
            Some(ModelJob::Refit { set, task }) => {
                let fits = &mut n.clip.fits[*set];
                for (i, o) in task.poll() {
                    if i == fits.frames.len() {
                        fits.frames.push(o);
                    }
                }
                if task.finished() {
                    let set = *set;
                    n.job = None;
                    if set == n.clip.live_set() {
                        n.clip.join_live_tail();
                    }
                    if n.clip.complete(set) {
                        n.clip.active = set;
                        self.inspector.coeff_override = None;
                    } else {
                        n.clip.drop_incomplete();
                    }
                }
            }
        }
    }

    /// Refits every frame with `model` from `source` and the settings' k; the new set comes into
    /// use when it is complete. A live camera fits its next frames with it (`bases_from`: the
    /// frames its bases were built from, if built from the clip).
    fn refit(&mut self, source: ModelSource, model: Arc<FaceModel3d>, bases_from: Option<usize>) {
        let c = &mut self.now.clip;
        let mut fits = FitSet::new(source, model, self.settings.k);
        fits.bases_from = bases_from;
        if c.is_live() {
            let stage = worker::fit_stage(&fits, Some(c.camera()));
            self.now.live_switch = Some(fits);
            self.control(live::Control::Fit(Box::new(stage)));
            return;
        }
        let track = c
            .frames
            .iter()
            .map(|f| (f.track.shape, f.track.detected))
            .collect();
        let task = worker::refit(&fits, c.camera(), track, self.wake.clone());
        c.fits.push(fits);
        self.now.job = Some(ModelJob::Refit {
            set: c.fits.len() - 1,
            task,
        });
    }

    /// Uses `source`'s model with the settings' k: at once when the clip was fitted with it
    /// already, else after building and refitting in the background.
    fn use_model(&mut self, source: ModelSource) {
        let n = &self.now;
        if !n.clip.tracking_done && !n.clip.is_live() {
            self.errors
                .push("the 3D model can be changed once tracking has ended".into());
            return;
        }
        if n.clip.is_live() && (n.job.is_some() || n.live_switch.is_some()) {
            self.errors
                .push("a change of the live camera's 3D model is under way".into());
            return;
        }
        let k = self.settings.k;
        let c = &mut self.now.clip;
        if let Some(i) = (0..c.fits.len()).find(|&i| {
            let f = &c.fits[i];
            f.source == source
                && f.k == k.min(f.model.num_bases())
                && f.bases_from.is_none()
                && c.complete(i)
        }) {
            c.active = i;
            self.inspector.coeff_override = None;
            return;
        }
        // A new job replaces one running.
        self.now.job = None;
        c.drop_incomplete();
        let known = c
            .fits
            .iter()
            .find(|f| f.source == source && f.bases_from.is_none())
            .map(|f| f.model.clone());
        let model = match (&source, known) {
            (_, Some(m)) => m,
            (ModelSource::Shipped, None) => self.shipped.clone(),
            (ModelSource::File(p), None) => match FaceModel3d::load(p) {
                Ok(m) => Arc::new(m),
                Err(e) => {
                    self.errors.push(format!("3D model: {e}"));
                    return;
                }
            },
            (ModelSource::OwnRobust | ModelSource::OwnPaper, None) => {
                let task = worker::build_bases(&source, c.shapes(), c.camera(), self.wake.clone());
                self.now.job = Some(ModelJob::Build {
                    source,
                    task: Box::new(task),
                    frames: c.frames.len(),
                });
                return;
            }
            (ModelSource::Teaching(_), None) => return,
        };
        self.refit(source, model, None);
    }

    /// Shows a file dialog on a thread.
    fn file_dialog(&mut self, purpose: Dialog) {
        if self.dialog.is_some() {
            return;
        }
        let task = Task::spawn("file-dialog", self.wake.clone(), move |_| {
            let d = rfd::AsyncFileDialog::new();
            let f = match purpose {
                Dialog::OpenVideo => pollster::block_on(
                    d.set_title("Open a video")
                        .add_filter(
                            "video",
                            &["mp4", "m4v", "mov", "gif", "y4m", "avi", "webm", "mkv"],
                        )
                        .add_filter("any file", &["*"])
                        .pick_file(),
                ),
                Dialog::Record => pollster::block_on(
                    d.set_title("Record the camera to")
                        .set_file_name("live.mp4")
                        .add_filter("MP4", &["mp4"])
                        .save_file(),
                ),
                Dialog::ModelFile => pollster::block_on(
                    d.set_title("A 3D model (face3d file)")
                        .add_filter("face3d", &["ftb", "json"])
                        .add_filter("any file", &["*"])
                        .pick_file(),
                ),
                Dialog::Export(e) => {
                    let (name, exts) = e.suggestion();
                    pollster::block_on(
                        d.set_title("Export")
                            .set_file_name(name)
                            .add_filter(exts[0], exts)
                            .save_file(),
                    )
                }
            };
            f.map(|h| h.path().to_path_buf())
        });
        self.dialog = Some((purpose, task));
    }

    /// Writes an export of the clip or of the frame shown.
    fn export(&mut self, what: Export, path: &std::path::Path) {
        let c = &self.now.clip;
        let note = format!("3D model: {}", c.fit_set().label());
        let done = match what {
            Export::Track => export::write_track(c, path)
                .map(|n| format!("wrote {n} frames to {} ({note})", path.display())),
            Export::View => match &self.view3d.last_image {
                Some(img) => img
                    .save(path)
                    .map(|_| format!("wrote {}", path.display()))
                    .map_err(|e| crate::Error::Image {
                        path: path.to_path_buf(),
                        msg: e.to_string(),
                    }),
                None => Err(crate::Error::Invalid(
                    "no 3D view has been drawn yet".into(),
                )),
            },
            Export::Mesh => match (&self.view3d.last_mesh, &self.view3d.last_texture) {
                (Some(m), Some(img)) => export::write_mesh(m, img, path, &note)
                    .map(|_| format!("wrote {} ({note})", path.display())),
                _ => Err(crate::Error::Invalid(
                    "no 3D face on the frame shown".into(),
                )),
            },
        };
        match done {
            Ok(msg) => self.notice = Some(msg),
            Err(e) => self.errors.push(format!("export: {e}")),
        }
    }

    fn apply(&mut self, available: usize) {
        for c in self.commands.take() {
            match c {
                Command::Open(input) => self.open(input),
                Command::OpenDialog => self.file_dialog(Dialog::OpenVideo),
                Command::ModelDialog => self.file_dialog(Dialog::ModelFile),
                Command::Export(e) => self.file_dialog(Dialog::Export(e)),
                Command::ExportTo(e, p) => self.export(e, &p),
                Command::StopTracking => {
                    self.now.tracking.cancel();
                    // A camera stopped is a clip complete: its own bases are built as a file's.
                    self.now.own_bases_after_tracking &= self.now.clip.live.is_some();
                }
                Command::OpenCameraDialog => self.camera_dialog.show(self.wake.clone()),
                Command::RecordDialog => self.file_dialog(Dialog::Record),
                Command::Record(p) => self.control(live::Control::Record(p)),
                Command::StopRecording => self.control(live::Control::StopRecording),
                Command::FollowLive => self.live_follow = true,
                Command::CancelModelWork => {
                    self.now.job = None;
                    self.now.clip.drop_incomplete();
                }
                Command::Refit => self.use_model(self.model_source().clone()),
                Command::DismissErrors => self.errors.clear(),
                Command::UseModel(source) => self.use_model(source),
                Command::UseBases(what, model) => {
                    self.now.job = None;
                    self.now.clip.drop_incomplete();
                    self.refit(what, Arc::new(*model), None);
                }
                other => {
                    if matches!(
                        other,
                        Command::Step(_) | Command::Seek(_) | Command::First | Command::TogglePlay
                    ) {
                        self.live_follow = false;
                    }
                    self.play.apply(&other, available)
                }
            }
        }
    }

    /// Sends a recording request to the live task of the clip shown.
    fn control(&mut self, c: live::Control) {
        let sent = self
            .now
            .control
            .as_ref()
            .is_some_and(|tx| tx.send(c).is_ok());
        if !sent || self.now.clip.tracking_done {
            self.errors
                .push("the live camera has stopped (recording and model changes need it)".into());
        }
    }

    fn top_bar(&mut self, ui: &mut egui::Ui) {
        let n = &self.now;
        let c = &n.clip;
        ui.horizontal(|ui| {
            if ui.button("Open video…").clicked() {
                self.commands.push(Command::OpenDialog);
            }
            if ui.button("Demo clip").clicked() {
                self.commands.push(Command::Open(Input::Demo));
            }
            if ui.button("Open camera…").clicked() {
                self.commands.push(Command::OpenCameraDialog);
            }
            if !self.settings.recent_files.is_empty() {
                ui.menu_button("Recent", |ui| {
                    for p in &self.settings.recent_files {
                        if ui.button(p.display().to_string()).clicked() {
                            self.commands.push(Command::Open(Input::File(p.clone())));
                            ui.close();
                        }
                    }
                });
            }
            ui.toggle_value(&mut self.teach.open, "Teaching views")
                .on_hover_text("step through the ASM search, the shape modes, NRSfM inside");
            ui.menu_button("Export", |ui| {
                for (what, label) in [
                    (Export::Track, "track as CSV…"),
                    (Export::Mesh, "3D face as OBJ or PLY…"),
                    (Export::View, "3D view as PNG…"),
                ] {
                    if ui.button(label).clicked() {
                        self.commands.push(Command::Export(what));
                        ui.close();
                    }
                }
            });
            model_menu(ui, c, &mut self.commands);
            ui.separator();
            ui.strong(&c.name);
            if let Some(msg) = &self.notice {
                ui.colored_label(egui::Color32::from_rgb(120, 200, 120), msg);
            }
            if self.dialog.is_some() {
                ui.spinner();
                ui.label("choosing a file…");
            }
            if self.pending.is_some() {
                ui.spinner();
                ui.label("opening…");
            }
            let frames = c.frames.len();
            if let Some(l) = &c.live {
                live::bar(
                    ui,
                    l,
                    !c.tracking_done,
                    self.live_follow,
                    &mut self.commands,
                );
            }
            if !c.tracking_done {
                let text = format!("tracking: {frames} frames");
                match c.progress() {
                    Some(p) => {
                        ui.add(egui::ProgressBar::new(p).desired_width(140.0).text(text));
                    }
                    None => {
                        ui.spinner();
                        ui.label(text);
                    }
                }
                let stop = if c.live.is_some() {
                    "Stop camera"
                } else {
                    "Stop tracking"
                };
                if ui.button(stop).clicked() {
                    self.commands.push(Command::StopTracking);
                }
            } else {
                ui.label(format!("{frames} frames tracked"));
            }
            let damaged = c.damaged();
            if damaged > 0 {
                ui.colored_label(
                    egui::Color32::from_rgb(240, 160, 60),
                    format!("{damaged} could not be decoded"),
                )
                .on_hover_text("marked on the timeline; each says why when shown");
            }
            if let Some(job) = &n.job {
                let (text, progress) = match job {
                    ModelJob::Build { source, task, .. } => (
                        format!(
                            "building {}: {}",
                            source.label(),
                            task.progress().map_or("starting", |p| p.1)
                        ),
                        task.progress().map_or(0.0, |p| p.0),
                    ),
                    ModelJob::Refit { set, .. } => (
                        format!("fitting every frame with {}", c.fits[*set].label()),
                        c.fits[*set].frames.len() as f32 / frames.max(1) as f32,
                    ),
                };
                ui.add(
                    egui::ProgressBar::new(progress)
                        .desired_width(220.0)
                        .text(text),
                );
                if ui.button("cancel").clicked() {
                    self.commands.push(Command::CancelModelWork);
                }
            }
            let mut sorted: Vec<f32> = self.frame_ms.iter().copied().collect();
            sorted.sort_by(f32::total_cmp);
            // The bar's least needed item: shown only where it has room, never over the others.
            let room = ui.available_width() >= TIMINGS_WIDTH;
            if let Some(med) = sorted
                .get(sorted.len() / 2)
                .filter(|_| room && !self.hide_timings)
            {
                ui.with_layout(egui::Layout::right_to_left(egui::Align::Center), |ui| {
                    ui.small(format!(
                        "UI {med:.1} ms · 3D render {:.1} ms",
                        self.view3d.render_ms
                    ));
                });
            }
        });
    }

    /// Counts what was on screen while playing, and when the frame changed.
    fn count_shown(&mut self, moved: bool, with_image: bool, with_face: bool) {
        if !self.play.playing {
            self.frame_changes.clear();
            return;
        }
        self.stats.drawn += 1;
        self.stats.with_image += with_image as usize;
        self.stats.with_face += with_face as usize;
        if moved {
            let t = Instant::now();
            self.frame_changes.push_back(t);
            while self
                .frame_changes
                .front()
                .is_some_and(|f| t.duration_since(*f).as_secs_f64() > 1.0)
            {
                self.frame_changes.pop_front();
            }
        }
    }
}

/// Opens `input` for tracking with the shipped model (the clip's own bases follow).
fn load(input: Input, shipped: &Arc<FaceModel3d>, k: usize, budget: usize, wake: Wake) -> Loaded {
    let fits = FitSet::new(ModelSource::Shipped, shipped.clone(), k);
    let (tracking, control) = if input.is_live() {
        let (tx, rx) = std::sync::mpsc::channel();
        let task = live::track_live(input.clone(), &fits, rx, wake.clone());
        (task, Some(tx))
    } else {
        (worker::track(input.clone(), &fits, wake.clone()), None)
    };
    Loaded {
        tracking,
        control,
        frames: FrameServer::start(input.clone(), wake),
        clip: Clip::new(input, fits, budget),
        job: None,
        own_bases_after_tracking: true,
        live_switch: None,
        live_refit_from: None,
    }
}

/// Takes tracked frames into the clip.
fn take_in_tracking(n: &mut Loaded) {
    for item in n.tracking.poll() {
        match item {
            Tracked::Opened { fps, size, total } => {
                (n.clip.fps, n.clip.size, n.clip.total) = (fps, size, total);
            }
            Tracked::Frame(f) => {
                let (result, image, truth) = *f;
                n.clip.push(result, image, truth);
            }
            Tracked::Damaged {
                timestamp_s,
                reason,
                ..
            } => n.clip.push_damaged(timestamp_s, reason),
            Tracked::Texture(t) => n.clip.texture = Some(t),
            Tracked::Live(live::LiveReport::Refitting { first }) => {
                if let Some(fits) = n.live_switch.take() {
                    n.clip.follow_live(fits);
                    n.live_refit_from = Some(first);
                }
            }
            Tracked::Live(r) => {
                if let Some(l) = n.clip.live.as_mut() {
                    l.take(r);
                }
            }
        }
    }
    if let Some(r) = n.tracking.result().filter(|_| !n.clip.tracking_done) {
        n.clip.tracking_done = true;
        n.clip.error = match r {
            Ok(Ok(None)) => None,
            Ok(Ok(Some(e))) => Some(format!("decoding stopped: {e}")),
            Ok(Err(e)) | Err(e) => Some(e.clone()),
        };
    }
}

/// The model selector: the clip's own bases, the paper's NRSfM on the clip, the shipped model,
/// a file, and any bases the teaching views made.
fn model_menu(ui: &mut egui::Ui, c: &Clip, out: &mut Commands) {
    let current = c.fit_set();
    ui.add_enabled_ui(c.tracking_done || c.is_live(), |ui| {
        ui.menu_button(format!("3D model: {}", current.label()), |ui| {
            let mut choices = vec![
                ModelSource::OwnRobust,
                ModelSource::OwnPaper,
                ModelSource::Shipped,
            ];
            for f in &c.fits {
                if !choices.contains(&f.source) {
                    choices.push(f.source.clone());
                }
            }
            for s in choices {
                let fitted = c.fits.iter().any(|f| f.source == s);
                let label = format!(
                    "{}{}",
                    s.label(),
                    if fitted { "" } else { " (builds and fits)" }
                );
                if ui.selectable_label(current.source == s, label).clicked() {
                    out.push(Command::UseModel(s));
                    ui.close();
                }
            }
            if ui.button("a file…").clicked() {
                out.push(Command::ModelDialog);
                ui.close();
            }
        })
        .response
        .on_disabled_hover_text("available while a camera is live, or once tracking has ended");
    });
}

impl eframe::App for App {
    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        let t0 = Instant::now();
        let ctx = ui.ctx().clone();
        self.poll(&ctx);
        timeline::keys(&ctx, &mut self.commands);
        let available = self.now.clip.frames.len();
        let dt = ctx.input(|i| i.stable_dt).min(0.1) as f64;
        let c = &self.now.clip;
        if c.is_live() && self.live_follow {
            self.play.current = available.saturating_sub(1);
        }
        let moved = self.play.tick(
            dt,
            if c.fps > 0.0 { c.fps } else { 25.0 },
            available,
            c.tracking_done,
        );
        self.play.current = self.play.current.min(available.saturating_sub(1));
        let current = self.play.current;
        {
            let n = &mut self.now;
            n.clip.images.set_playhead(current);
            let bytes = n.clip.frame_bytes();
            n.frames.update(&mut n.clip.images, available, bytes);
        }
        egui::Panel::top("top bar").show(ui, |ui| self.top_bar(ui));
        let c = &self.now.clip;
        let mut banner: Vec<String> = self.errors.clone();
        if let Some(e) = &c.error {
            banner.push(format!(
                "{}: {e} (showing the {available} frames before it)",
                c.name
            ));
        }
        if c.tracking_done && available > 0 && c.tracked() == 0 {
            banner.push(format!("{}: no face found in any frame", c.name));
        }
        if !banner.is_empty() {
            egui::Panel::top("errors").show(ui, |ui| {
                for e in &banner {
                    ui.colored_label(egui::Color32::from_rgb(240, 90, 80), format!("Error: {e}"));
                }
                if !self.errors.is_empty() && ui.small_button("dismiss").clicked() {
                    self.commands.push(Command::DismissErrors);
                }
            });
        }
        let fps_shown = self.display_fps().filter(|_| self.play.playing);
        egui::Panel::bottom("timeline").show(ui, |ui| {
            timeline::ui(ui, &self.play, c, fps_shown, &mut self.commands);
        });
        egui::Panel::bottom("plot")
            .resizable(true)
            .default_size(170.0)
            .show(ui, |ui| {
                self.plot
                    .ui(ui, c, self.clip_id, current, &mut self.commands);
            });
        let record = c.frames.get(current);
        let camera = c.camera();
        let fit = record.and_then(|r| {
            self.inspector.fit_for(
                c.fit_set(),
                (self.clip_id, c.active),
                &camera,
                r,
                self.settings.k,
            )
        });
        self.rms_readout = match &fit {
            Some(Ok(f)) => Some(f.rms_px),
            _ => None,
        };
        let refitting = self.now.job.is_some();
        egui::Panel::right("inspector")
            .resizable(true)
            .default_size(260.0)
            .show(ui, |ui| {
                self.inspector.ui(
                    ui,
                    c.fit_set(),
                    record,
                    fit.as_ref(),
                    refitting || !c.tracking_done,
                    &mut self.settings,
                    &mut self.commands,
                );
            });
        let image = c.images.get(current);
        let shown_image = image.is_some();
        let mut face_shown = false;
        egui::CentralPanel::default().show(ui, |ui| {
            let clip_id = self.clip_id;
            let (video, view3d, settings) = (&mut self.video, &mut self.view3d, &mut self.settings);
            let over = self.inspector.coeff_override;
            let model = &c.fit_set().model;
            ui.columns(2, |cols| {
                video.ui(
                    &mut cols[0],
                    record,
                    image,
                    c.images.failure(current),
                    clip_id,
                    settings,
                );
                let input = match (record, &fit, image) {
                    (Some(r), Some(Ok(f)), Some(image)) => {
                        r.track.shape.as_ref().map(|s| view3d::Face3dInput {
                            image,
                            shape2d: s,
                            fit: f,
                            camera,
                            coeff_override: over,
                            key: [clip_id, c.active, r.index],
                            texture: c.texture.as_deref(),
                        })
                    }
                    _ => None,
                };
                face_shown = view3d.ui(&mut cols[1], model, input, settings);
            });
        });
        if self.teach.open {
            if let Some((what, model)) = self.teach.ui(&ctx, c, self.clip_id, current, &self.wake) {
                self.commands.push(Command::UseBases(what, Box::new(model)));
            }
        }
        self.count_shown(moved, image.is_some(), face_shown);
        if let Some(l) = self.now.clip.live.as_mut() {
            if shown_image {
                l.shown(current);
            }
        }
        if let Some(e) = self.camera_dialog.ui(&ctx, &mut self.commands) {
            self.errors.push(e);
        }
        self.apply(available);
        if self.play.playing {
            ctx.request_repaint();
        }
        self.frame_ms.push_back(t0.elapsed().as_secs_f32() * 1e3);
        if self.frame_ms.len() > 600 {
            self.frame_ms.pop_front();
        }
    }

    fn save(&mut self, storage: &mut dyn eframe::Storage) {
        eframe::set_value(storage, SETTINGS_KEY, &self.settings);
    }
}

/// Whether a window can be opened (an X11 or Wayland display is set).
pub fn display_available() -> bool {
    ["DISPLAY", "WAYLAND_DISPLAY"]
        .iter()
        .any(|v| std::env::var_os(v).is_some_and(|s| !s.is_empty()))
}

/// Keeps glibc's allocator to two arenas, and large blocks out of them. Frames are decoded,
/// tracked and dropped on different threads, and with glibc's default (an arena per thread, up
/// to eight per core) the memory of dropped frames stays held in the arenas they came from: a
/// dropped folder of 10,000 frames, tracked and played, held 864 MB above the start, 630 MB with
/// two (`cargo bench --bench abuse`, one run each). And glibc raises its threshold for mapping a
/// block on its own as large blocks are freed, so a 4K clip's 25 MB frames came to be carved
/// from the arenas, whose holes a frame of another size cannot reuse: with the threshold fixed
/// at 4 MiB every such frame is mapped and handed back whole when dropped (the 4K clip alone:
/// +840 to +983 MB above the start before, +781 to +788 MB after). Call it before the app's
/// threads start.
pub fn limit_heap_arenas() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator settings.
    unsafe {
        libc::mallopt(libc::M_ARENA_MAX, 2);
        libc::mallopt(libc::M_MMAP_THRESHOLD, 4 << 20);
    }
}

/// `setup` asking wgpu for small memory blocks: with its default (performance) hint a software
/// or integrated adapter reserves pools of 64 and 128 MiB on the first large upload (a 4K clip's
/// frame), which is host memory there. The tests and benches ask for the same.
pub fn frugal_wgpu(setup: egui_wgpu::WgpuSetup) -> egui_wgpu::WgpuSetup {
    let egui_wgpu::WgpuSetup::CreateNew(mut new) = setup else {
        return setup;
    };
    let base = new.device_descriptor.clone();
    new.device_descriptor = Arc::new(move |adapter| wgpu::DeviceDescriptor {
        memory_hints: wgpu::MemoryHints::MemoryUsage,
        ..base(adapter)
    });
    new.into()
}

/// Opens the window and runs until it is closed.
pub fn run(opts: AppOptions) -> anyhow::Result<()> {
    limit_heap_arenas();
    let native = eframe::NativeOptions {
        viewport: egui::ViewportBuilder::default()
            .with_title("facetrace")
            .with_inner_size([1280.0, 800.0])
            .with_drag_and_drop(true),
        wgpu_options: egui_wgpu::WgpuConfiguration {
            wgpu_setup: frugal_wgpu(egui_wgpu::WgpuSetup::without_display_handle()),
            ..Default::default()
        },
        ..Default::default()
    };
    eframe::run_native(
        "facetrace",
        native,
        Box::new(move |cc| Ok(Box::new(App::new(cc, opts)))),
    )
    .map_err(|e| anyhow::anyhow!("the window could not be opened: {e}"))
}
