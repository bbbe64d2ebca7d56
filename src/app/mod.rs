//! The desktop app (feature `gui`, eframe on wgpu): a video with its tracked landmarks, the
//! recovered 3D face, the per-frame RMS plot, a timeline and an inspector of the current frame's
//! fit. Tracking runs ahead of playback on a thread ([`worker`]) into one cache ([`state`]);
//! panels read it and queue [`commands`], applied at the end of each frame.

pub mod commands;
pub mod export;
pub mod inspector;
pub mod plot;
pub mod state;
pub mod teach;
pub mod timeline;
pub mod video_panel;
pub mod view3d;
pub mod worker;

use commands::{Command, Commands};
use eframe::egui;
use export::Export;
use state::{Settings, IMAGE_BUDGET_BYTES, SETTINGS_KEY};
use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::mpsc;
use std::time::Instant;
use worker::{Input, Worker};

/// How the app starts.
#[derive(Clone, Debug, Default)]
pub struct AppOptions {
    /// A video to open; None: the embedded demo clip.
    pub video: Option<PathBuf>,
    /// Ignore saved settings (tests, screenshots).
    pub fresh_settings: bool,
    /// Hide the frame-time read-out (it changes every frame: snapshots leave it out).
    pub hide_timings: bool,
}

pub struct App {
    pub settings: Settings,
    model: crate::face3d::FaceModel3d,
    clip: Worker,
    clip_id: usize,
    /// A clip being opened: it replaces `clip` once it has a frame, or leaves an error.
    pending: Option<Worker>,
    pub play: timeline::Playback,
    pub errors: Vec<String>,
    commands: Commands,
    /// A file dialog open on its thread: what it is for, and where its answer comes.
    dialog: Option<(Option<Export>, mpsc::Receiver<Option<PathBuf>>)>,
    /// The outcome of the last export, in words.
    pub notice: Option<String>,
    video: video_panel::VideoPanel,
    view3d: view3d::View3d,
    inspector: inspector::Inspector,
    pub teach: teach::Teach,
    /// The RMS shown in the inspector on the last frame drawn.
    rms_readout: Option<f32>,
    /// CPU time of the last `ui` calls, ms.
    frame_ms: VecDeque<f32>,
    hide_timings: bool,
}

impl App {
    pub fn new(cc: &eframe::CreationContext<'_>, opts: AppOptions) -> App {
        let settings: Settings = match (opts.fresh_settings, cc.storage) {
            (false, Some(st)) => eframe::get_value(st, SETTINGS_KEY).unwrap_or_default(),
            _ => Settings::default(),
        };
        let input = opts.video.map_or(Input::Demo, Input::File);
        let ctx = cc.egui_ctx.clone();
        let model = crate::face3d::default_model();
        let mut app = App {
            clip: Worker::start(
                Input::Demo,
                model.clone(),
                settings.k,
                IMAGE_BUDGET_BYTES,
                move || ctx.request_repaint(),
            ),
            clip_id: 0,
            settings,
            model,
            pending: None,
            play: Default::default(),
            errors: Vec::new(),
            commands: Default::default(),
            dialog: None,
            notice: None,
            video: Default::default(),
            view3d: view3d::View3d::new(cc.wgpu_render_state.as_ref()),
            inspector: Default::default(),
            teach: Default::default(),
            rms_readout: None,
            frame_ms: VecDeque::new(),
            hide_timings: opts.hide_timings,
        };
        app.inspector.hide_times = opts.hide_timings;
        if input != Input::Demo {
            // The demo stays up until the file has a frame (or fails to open).
            app.open(&cc.egui_ctx, input);
        }
        app
    }

    /// The frame shown.
    pub fn current_frame(&self) -> usize {
        self.play.current
    }

    /// Frames tracked so far of the clip shown, and whether its worker has stopped.
    pub fn tracked_frames(&self) -> (usize, bool) {
        let c = self.clip.cache.lock();
        (c.frames.len(), c.done)
    }

    /// Whether a clip being opened has neither failed nor replaced the shown one yet.
    pub fn opening(&self) -> bool {
        self.pending.is_some()
    }

    /// The picture of the 3D view as last rendered.
    pub fn view_image(&self) -> Option<&image::RgbaImage> {
        self.view3d.last_image.as_ref()
    }

    /// The 3D model the fit uses.
    pub fn model(&self) -> &crate::face3d::FaceModel3d {
        &self.model
    }

    /// The RMS read-out of the inspector (px) as last drawn.
    pub fn rms_readout(&self) -> Option<f32> {
        self.rms_readout
    }

    /// CPU time of recent frames (ms), oldest first.
    pub fn frame_times_ms(&self) -> Vec<f32> {
        self.frame_ms.iter().copied().collect()
    }

    /// Queues opening `input` (as the menu, drag and drop and the command line do).
    pub fn queue(&mut self, c: Command) {
        self.commands.push(c);
    }

    fn open(&mut self, ctx: &egui::Context, input: Input) {
        let ctx = ctx.clone();
        self.pending = Some(Worker::start(
            input,
            self.model.clone(),
            self.settings.k,
            IMAGE_BUDGET_BYTES,
            move || ctx.request_repaint(),
        ));
    }

    /// File dialog results, dropped files, and a pending clip that opened or failed.
    fn poll(&mut self, ctx: &egui::Context) {
        if let Some((purpose, rx)) = &self.dialog {
            match rx.try_recv() {
                Ok(Some(p)) => {
                    self.commands.push(match purpose {
                        None => Command::Open(Input::File(p)),
                        Some(e) => Command::ExportTo(*e, p),
                    });
                    self.dialog = None;
                }
                Ok(None) | Err(mpsc::TryRecvError::Disconnected) => self.dialog = None,
                Err(mpsc::TryRecvError::Empty) => {}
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
        let Some(p) = &self.pending else { return };
        let (has_frame, failed) = {
            let c = p.cache.lock();
            (!c.frames.is_empty(), c.done && c.frames.is_empty())
        };
        if has_frame {
            let p = self.pending.take().expect("checked above");
            if let Input::File(path) = &p.input {
                self.settings.remember(path);
            }
            self.clip = p;
            self.clip_id += 1;
            self.play = Default::default();
            self.inspector.coeff_override = None;
        } else if failed {
            let p = self.pending.take().expect("checked above");
            let c = p.cache.lock();
            let msg = c
                .error
                .clone()
                .unwrap_or_else(|| format!("{}: the video has no frames", c.name));
            self.errors.push(msg);
        }
    }

    /// Shows a file dialog on a thread: an open dialog (`purpose` None) or a save dialog for
    /// an export.
    fn file_dialog(&mut self, purpose: Option<Export>) {
        if self.dialog.is_some() {
            return;
        }
        let (tx, rx) = mpsc::channel();
        let spawned = std::thread::Builder::new()
            .name("facetrace-file-dialog".into())
            .spawn(move || {
                let d = rfd::AsyncFileDialog::new();
                let f = match purpose {
                    None => pollster::block_on(
                        d.set_title("Open a video")
                            .add_filter(
                                "video",
                                &["mp4", "m4v", "mov", "gif", "y4m", "avi", "webm", "mkv"],
                            )
                            .add_filter("any file", &["*"])
                            .pick_file(),
                    ),
                    Some(e) => {
                        let (name, exts) = e.suggestion();
                        pollster::block_on(
                            d.set_title("Export")
                                .set_file_name(name)
                                .add_filter(exts[0], exts)
                                .save_file(),
                        )
                    }
                };
                let _ = tx.send(f.map(|h| h.path().to_path_buf()));
            });
        match spawned {
            Ok(_) => self.dialog = Some((purpose, rx)),
            Err(e) => self.errors.push(format!("cannot show a file dialog: {e}")),
        }
    }

    /// Writes an export of the clip or of the frame shown.
    fn export(&mut self, what: Export, path: &std::path::Path) {
        let done = match what {
            Export::Track => export::write_track(&self.clip.cache.lock(), path)
                .map(|n| format!("wrote {n} frames to {}", path.display())),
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
            Export::Mesh => {
                let c = self.clip.cache.lock();
                let frame = c
                    .frames
                    .get(self.play.current)
                    .and_then(|e| e.image.clone());
                match (&self.view3d.last_mesh, frame) {
                    (Some(m), Some(img)) => export::write_mesh(m, &img, path)
                        .map(|_| format!("wrote {}", path.display())),
                    _ => Err(crate::Error::Invalid(
                        "no 3D face on the frame shown".into(),
                    )),
                }
            }
        };
        match done {
            Ok(msg) => self.notice = Some(msg),
            Err(e) => self.errors.push(format!("export: {e}")),
        }
    }

    fn apply(&mut self, ctx: &egui::Context, available: usize) {
        for c in self.commands.take() {
            match c {
                Command::Open(input) => self.open(ctx, input),
                Command::OpenDialog => self.file_dialog(None),
                Command::Export(e) => self.file_dialog(Some(e)),
                Command::ExportTo(e, p) => self.export(e, &p),
                Command::Retrack => {
                    let input = self.clip.input.clone();
                    self.open(ctx, input);
                }
                Command::DismissErrors => self.errors.clear(),
                Command::UseModel(model) => {
                    self.model = *model;
                    self.settings.k = self.settings.k.min(self.model.num_bases());
                    self.inspector.coeff_override = None;
                    let input = self.clip.input.clone();
                    self.open(ctx, input);
                }
                other => self.play.apply(&other, available),
            }
        }
    }

    fn top_bar(
        &mut self,
        ui: &mut egui::Ui,
        name: &str,
        progress: Option<f32>,
        done: bool,
        n: usize,
    ) {
        ui.horizontal(|ui| {
            if ui.button("Open video…").clicked() {
                self.commands.push(Command::OpenDialog);
            }
            if ui.button("Demo clip").clicked() {
                self.commands.push(Command::Open(Input::Demo));
            }
            if !self.settings.recent_files.is_empty() {
                ui.menu_button("Recent", |ui| {
                    for p in self.settings.recent_files.clone() {
                        if ui.button(p.display().to_string()).clicked() {
                            self.commands.push(Command::Open(Input::File(p)));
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
            ui.separator();
            ui.strong(name);
            if let Some(n) = &self.notice {
                ui.colored_label(egui::Color32::from_rgb(120, 200, 120), n);
            }
            if self.dialog.is_some() {
                ui.spinner();
                ui.label("choosing a file…");
            }
            if self.pending.is_some() {
                ui.spinner();
                ui.label("opening…");
            }
            if !done {
                let text = format!("tracking: {n} frames");
                match progress {
                    Some(p) => {
                        ui.add(egui::ProgressBar::new(p).desired_width(140.0).text(text));
                    }
                    None => {
                        ui.spinner();
                        ui.label(text);
                    }
                }
                if ui.button("Stop tracking").clicked() {
                    self.clip.cancel();
                }
            } else {
                ui.label(format!("{n} frames tracked"));
            }
            let mut sorted: Vec<f32> = self.frame_ms.iter().copied().collect();
            sorted.sort_by(f32::total_cmp);
            if let Some(med) = sorted.get(sorted.len() / 2).filter(|_| !self.hide_timings) {
                ui.with_layout(egui::Layout::right_to_left(egui::Align::Center), |ui| {
                    ui.small(format!(
                        "UI {med:.1} ms · 3D render {:.1} ms",
                        self.view3d.render_ms
                    ));
                });
            }
        });
    }
}

impl eframe::App for App {
    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        let t0 = Instant::now();
        let ctx = ui.ctx().clone();
        self.poll(&ctx);
        timeline::keys(&ctx, &mut self.commands);
        let cache = self.clip.cache.clone();
        let mut c = cache.lock();
        let available = c.frames.len();
        let dt = ctx.input(|i| i.stable_dt).min(0.1) as f64;
        self.play.tick(
            dt,
            if c.fps > 0.0 { c.fps } else { 25.0 },
            available,
            c.done,
        );
        self.play.current = self.play.current.min(available.saturating_sub(1));
        c.playhead = self.play.current;
        let entry = c.frames.get(self.play.current);
        if entry.is_some_and(|e| e.image.is_none()) {
            self.clip.request_image(self.play.current);
        }
        let (name, progress, done) = (c.name.clone(), c.progress(), c.done);
        egui::Panel::top("top bar").show(ui, |ui| {
            self.top_bar(ui, &name, progress, done, available);
        });
        let mut banner: Vec<String> = self.errors.clone();
        if let Some(e) = &c.error {
            banner.push(format!(
                "{}: {e} (showing the {available} frames before it)",
                c.name
            ));
        }
        if c.done && available > 0 && c.tracked() == 0 {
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
        egui::Panel::bottom("timeline").show(ui, |ui| {
            timeline::ui(
                ui,
                &self.play,
                available,
                c.total,
                c.fps,
                &mut self.commands,
            );
        });
        egui::Panel::bottom("plot")
            .resizable(true)
            .default_size(170.0)
            .show(ui, |ui| {
                plot::ui(ui, &c, self.play.current, &mut self.commands);
            });
        let fit = entry.and_then(|e| {
            self.inspector
                .fit_for(&self.model, self.clip_id, c.k, e, self.settings.k)
        });
        self.rms_readout = match &fit {
            Some(Ok(f)) => Some(f.rms_px),
            _ => None,
        };
        egui::Panel::right("inspector")
            .resizable(true)
            .default_size(260.0)
            .show(ui, |ui| {
                self.inspector.ui(
                    ui,
                    &self.model,
                    c.k,
                    entry,
                    fit.as_ref(),
                    &mut self.settings,
                    &mut self.commands,
                );
            });
        egui::CentralPanel::default().show(ui, |ui| {
            let clip_id = self.clip_id;
            let (video, view3d, settings, model) = (
                &mut self.video,
                &mut self.view3d,
                &mut self.settings,
                &self.model,
            );
            let over = self.inspector.coeff_override;
            ui.columns(2, |cols| {
                video.ui(&mut cols[0], entry, clip_id, settings);
                let input = match (entry, &fit) {
                    (Some(e), Some(Ok(f))) => {
                        let shape = e.result.track.shape.as_ref();
                        shape
                            .zip(e.image.as_ref())
                            .map(|(s, image)| view3d::Face3dInput {
                                image,
                                shape2d: s,
                                fit: f,
                                coeff_override: over,
                                key: (clip_id, e.result.index),
                            })
                    }
                    _ => None,
                };
                view3d.ui(&mut cols[1], model, input, settings);
            });
        });
        if self.teach.open {
            if let Some(model) = self.teach.ui(&ctx, &c, self.clip_id, self.play.current) {
                self.commands.push(Command::UseModel(Box::new(model)));
            }
        }
        drop(c);
        self.apply(&ctx, available);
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

/// Opens the window and runs until it is closed.
pub fn run(opts: AppOptions) -> anyhow::Result<()> {
    let native = eframe::NativeOptions {
        viewport: egui::ViewportBuilder::default()
            .with_title("facetrace")
            .with_inner_size([1280.0, 800.0])
            .with_drag_and_drop(true),
        ..Default::default()
    };
    eframe::run_native(
        "facetrace",
        native,
        Box::new(move |cc| Ok(Box::new(App::new(cc, opts)))),
    )
    .map_err(|e| anyhow::anyhow!("the window could not be opened: {e}"))
}
