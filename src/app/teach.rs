//! Teaching views (issue 10): watch the method think. Four tabs in one window:
//! - **ASM search**: the core's own trace of the search on the frame shown ([`search_traced`]),
//!   the paper's configuration beside facetrace's; step through levels and iterations, pick a
//!   landmark, see its normal, its candidates' costs and its profile against the model's mean.
//! - **Shape modes**: one slider per PCA mode of the 2D shape model (±3√λ), the mean morphing.
//! - **NRSfM**: the factorisation of this clip's own track (on a thread): the singular values of
//!   W with the rank cut 3(m + 1), the G-fit residual, the per-frame rotations and coefficients,
//!   and the 3D mean shape from three sides; paper and robust methods side by side.
//! - **Texture**: the expression ratio image of the frame shown (the paper's rendering, its
//!   ref. [16]): the clip's neutral texture, this frame's texture normalised for illumination,
//!   their ratio, and the clip's texture with this frame's expression.

use super::clip::{Clip, FrameRecord, ModelSource};
use super::task::{Task, Wake};
use crate::bases::{self, Method, Reconstruction};
use crate::landmarks::asm::trace::{shape_of, SearchTrace, TraceStep};
use crate::landmarks::asm::{search_traced, AsmModel, SearchOptions};
use crate::pictures::texture;
use crate::pose::angles_of;
use crate::shape::{Shape, CONTOURS};
use eframe::egui;
use egui::{Color32, Pos2, Rect, Stroke};
use egui_plot::{Legend, Line, Plot, PlotPoints, VLine};
use std::sync::Arc;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Tab {
    Asm,
    Modes,
    Nrsfm,
    Texture,
}

/// An NRSfM run on a thread: its progress and, once done, its result.
type Build = Task<(), Result<Reconstruction, String>>;

pub struct Teach {
    pub open: bool,
    pub tab: Tab,
    model: AsmModel,
    /// (clip, frame) the traces belong to, and the paper's and facetrace's traces.
    traces: Option<((usize, usize), [SearchTrace; 2])>,
    /// The frame the traces were made on, uploaded once.
    frame_tex: Option<egui::TextureHandle>,
    pub step: [usize; 2],
    pub landmark: usize,
    pub modes: Vec<f32>,
    pub bases: usize,
    /// Correct the NRSfM input for perspective with the clip's camera (off: the paper's weak
    /// perspective).
    pub perspective: bool,
    /// Anchor the bases on the skull points (off: the bases as factorised, as in the paper).
    pub skull_anchor: bool,
    builds: [Option<Build>; 2],
    /// Builds started so far (tells their bases apart in the model selector).
    build_count: usize,
    /// (clip, frame, frames gathered) the texture pictures belong to, and the pictures.
    ratio: Option<([usize; 3], TexturePictures)>,
    /// The pictures being made in the background (a few ms, too long for a UI frame), and for
    /// which key; till they come the tab shows the last ones.
    ratio_task: Option<([usize; 3], RatioTask)>,
}

/// The teaching view's texture pictures (neutral, current, ratio, result), or why there are none.
type TexturePictures = Result<Vec<egui::TextureHandle>, String>;

/// Makes the four pictures' images.
type RatioTask = Task<(), Result<[image::RgbImage; 4], String>>;

impl Default for Teach {
    fn default() -> Self {
        let model = AsmModel::default_model();
        let n = model.shape.eigenvalues.len();
        Teach {
            open: false,
            tab: Tab::Asm,
            model,
            traces: None,
            frame_tex: None,
            step: [0, 0],
            landmark: 30,
            modes: vec![0.0; n],
            bases: 5,
            perspective: true,
            skull_anchor: false,
            builds: [None, None],
            build_count: 0,
            ratio: None,
            ratio_task: None,
        }
    }
}

impl Teach {
    /// The step shown on side `side` (0: the paper's search, 1: facetrace's).
    pub fn shown_step(&self, side: usize) -> Option<&TraceStep> {
        let (_, traces) = self.traces.as_ref()?;
        traces.get(side)?.steps.get(self.step[side])
    }

    /// The shape the mode sliders make (shape-model units, centred).
    pub fn mode_shape(&self) -> Shape {
        self.model.shape.instance(&self.modes)
    }

    /// Whether both NRSfM builds have finished (with a result or an error).
    pub fn builds_done(&self) -> bool {
        self.builds
            .iter()
            .all(|b| b.as_ref().is_some_and(Task::finished))
    }

    /// The traces of frame `key`, searched from a detector-like start (the mean shape filling
    /// the box of the tracked landmarks, or the detector's box where it ran).
    fn traces_for(
        &mut self,
        key: (usize, usize),
        e: &FrameRecord,
        image: Option<&Arc<image::RgbImage>>,
    ) -> Option<&[SearchTrace; 2]> {
        if self.traces.as_ref().is_none_or(|(k, _)| *k != key) {
            let image = image?;
            let init = match (&e.track.face_box, &e.track.shape) {
                (Some(b), _) => self.model.shape_in_box(b),
                (None, Some(s)) => {
                    let (lo, hi) = bounds(&s.0);
                    self.model.shape_in_bbox(lo, hi)
                }
                (None, None) => return None,
            };
            let gray = crate::gray::GrayImage::from_rgb(image);
            let run = |o: SearchOptions| search_traced(&self.model, &gray, &init, &o).1;
            let traces = [run(SearchOptions::paper()), run(SearchOptions::default())];
            self.step = [0, 0];
            self.traces = Some((key, traces));
            self.frame_tex = None;
        }
        self.traces.as_ref().map(|(_, t)| t)
    }

    /// Draws the window; returns bases the user chose to fit with, and what they are.
    pub fn ui(
        &mut self,
        ctx: &egui::Context,
        clip: &Clip,
        clip_id: usize,
        current: usize,
        wake: &Wake,
    ) -> Option<(ModelSource, crate::face3d::FaceModel3d)> {
        for b in self.builds.iter_mut().flatten() {
            b.poll();
        }
        let mut open = self.open;
        let mut chosen = None;
        egui::Window::new("Teaching views")
            .open(&mut open)
            .default_size([900.0, 560.0])
            .show(ctx, |ui| {
                ui.horizontal(|ui| {
                    ui.selectable_value(&mut self.tab, Tab::Asm, "ASM search");
                    ui.selectable_value(&mut self.tab, Tab::Modes, "Shape modes");
                    ui.selectable_value(&mut self.tab, Tab::Nrsfm, "NRSfM");
                    ui.selectable_value(&mut self.tab, Tab::Texture, "Texture");
                });
                ui.separator();
                match self.tab {
                    Tab::Asm => self.asm_ui(ui, clip, clip_id, current),
                    Tab::Modes => self.modes_ui(ui),
                    Tab::Nrsfm => chosen = self.nrsfm_ui(ui, clip, wake),
                    Tab::Texture => self.texture_ui(ui, clip, clip_id, current, wake),
                }
            });
        self.open = open;
        chosen
    }

    /// Whether the Texture tab's pictures are still being made.
    pub fn texture_pending(&self) -> bool {
        self.ratio_task.is_some()
    }

    /// The expression ratio image of frame `current`: neutral, current, ratio, result.
    fn texture_ui(
        &mut self,
        ui: &mut egui::Ui,
        clip: &Clip,
        clip_id: usize,
        current: usize,
        wake: &Wake,
    ) {
        let Some(images) = &clip.texture else {
            ui.label("the clip texture is gathered as the clip is tracked: no frame yet");
            return;
        };
        let key = [clip_id, current, images.frames];
        let shown = self.ratio.as_ref().is_some_and(|(k, _)| *k == key);
        let making = self.ratio_task.as_ref().is_some_and(|(k, _)| *k == key);
        if !shown && !making {
            let fit = clip.outcome(current).and_then(|o| o.fit.as_ref());
            match (fit, clip.images.get(current)) {
                (Some(fit), Some(image)) => {
                    let (images, frame) = (images.clone(), image.full.clone());
                    let (fit, camera) = (fit.clone(), clip.camera());
                    let task = Task::spawn("teaching ratio image", wake.clone(), move |_| {
                        texture::frame_atlas(&images.layout, &frame, &fit, &camera)
                            .and_then(|seen| {
                                texture::expression_ratio(&images.clip, &images.neutral, &seen)
                            })
                            .map(|r| [images.neutral.clone(), r.current, r.ratio, r.textured])
                            .map_err(|e| e.to_string())
                    });
                    self.ratio_task = Some((key, task));
                }
                _ => {
                    self.ratio_task = None;
                    let why = "no 3D fit on this frame (or its image is being decoded)";
                    self.ratio = Some((key, Err(why.into())));
                }
            }
        }
        if let Some((k, task)) = self.ratio_task.as_mut() {
            task.poll();
            if task.finished() {
                let k = *k;
                let made = task
                    .take_result()
                    .unwrap_or_else(|| Err("no ratio image".into()))
                    .and_then(|r| r);
                self.ratio_task = None;
                let pictures = made.map(|imgs| {
                    imgs.iter()
                        .enumerate()
                        .map(|(i, img)| {
                            ui.ctx().load_texture(
                                format!("teaching texture {i}"),
                                super::video_panel::color_image(img),
                                egui::TextureOptions::LINEAR,
                            )
                        })
                        .collect()
                });
                self.ratio = Some((k, pictures));
            }
        }
        ui.label(format!(
            "Liu, Shan & Zhang's expression ratio image over the clip texture ({} frames \
             gathered): this frame's texture, normalised for the light (a smooth quadratic of \
             its log ratio to the neutral face divided out), over the clip's neutral face; the \
             clip's texture times that ratio keeps the frame's creases, eyes and mouth where the \
             frame sees them, and the clip's texture where it does not.",
            images.frames
        ));
        match &self.ratio {
            Some((_, Ok(tex))) => {
                ui.columns(4, |cols| {
                    let names = [
                        "neutral (the clip's)",
                        "current (this frame, light normalised)",
                        "ratio (grey = 1, log scale)",
                        "the clip's texture × ratio",
                    ];
                    for ((col, t), name) in cols.iter_mut().zip(tex).zip(names) {
                        col.label(name);
                        let side = col.available_width().min(260.0);
                        col.image((t.id(), egui::vec2(side, side)));
                    }
                });
            }
            Some((_, Err(e))) => {
                ui.label(e.as_str());
            }
            None => {}
        }
    }

    fn asm_ui(&mut self, ui: &mut egui::Ui, clip: &Clip, clip_id: usize, current: usize) {
        let Some(e) = clip.frames.get(current) else {
            ui.label("no frame yet");
            return;
        };
        let image = clip.images.get(current).map(|i| &i.full);
        let Some(traces) = self.traces_for((clip_id, current), e, image).cloned() else {
            ui.label("no face on this frame (or its image is being decoded)");
            return;
        };
        if let (None, Some(img)) = (&self.frame_tex, image) {
            let ci = super::video_panel::color_image(img);
            self.frame_tex = Some(ui.ctx().load_texture(
                "teaching frame",
                ci,
                egui::TextureOptions::LINEAR,
            ));
        }
        let frame = self.frame_tex.clone().zip(image.map(|i| i.dimensions()));
        ui.add(egui::Slider::new(&mut self.landmark, 0..=67).text("landmark"));
        let (step, landmark) = (&mut self.step, self.landmark);
        ui.columns(2, |cols| {
            for (j, (col, trace)) in cols.iter_mut().zip(&traces).enumerate() {
                let title = match trace.method.as_str() {
                    "paper" => "the paper's ASM (edge-weighted profiles)",
                    "regression" => "facetrace (regression cascade)",
                    _ => "profile ASM",
                };
                col.strong(title);
                let last = trace.steps.len().saturating_sub(1);
                step[j] = step[j].min(last);
                col.horizontal(|ui| {
                    if ui.button("< back").clicked() {
                        step[j] = step[j].saturating_sub(1);
                    }
                    if ui.button("step >").clicked() {
                        step[j] = (step[j] + 1).min(last);
                    }
                    ui.add(egui::Slider::new(&mut step[j], 0..=last).text("step"));
                });
                let s = &trace.steps[step[j]];
                col.label(step_label(trace, s));
                if let Some((tex, size)) = &frame {
                    draw_step(col, tex, *size, s, landmark);
                }
                if let Some(l) = s.landmarks.get(landmark) {
                    let h = 110.0;
                    let pts = |v: &[f32]| -> PlotPoints {
                        l.offsets
                            .iter()
                            .zip(v)
                            .map(|(&o, &c)| [o as f64, c as f64])
                            .collect()
                    };
                    Plot::new(("costs", j))
                        .height(h)
                        .legend(Legend::default())
                        .x_axis_label("offset along the normal (px of the level)")
                        .show(col, |p| {
                            p.line(Line::new("Mahalanobis d", pts(&l.mahalanobis)));
                            if trace.method == "paper" {
                                let scaled: Vec<f32> = l.score.iter().map(|v| v / 400.0).collect();
                                p.line(Line::new("(C − K)·d / C", pts(&scaled)));
                            }
                            p.vline(VLine::new("chosen", l.offsets[l.chosen] as f64));
                        });
                    let series = |v: &[f32]| -> PlotPoints {
                        v.iter()
                            .enumerate()
                            .map(|(i, &y)| [i as f64 - (v.len() / 2) as f64, y as f64])
                            .collect()
                    };
                    Plot::new(("profile", j))
                        .height(h)
                        .legend(Legend::default())
                        .x_axis_label("profile sample")
                        .show(col, |p| {
                            p.line(Line::new("profile at the choice", series(&l.profile)));
                            p.line(Line::new("model mean", series(&l.mean_profile)));
                        });
                }
            }
        });
    }

    fn modes_ui(&mut self, ui: &mut egui::Ui) {
        let sm = &self.model.shape;
        let total: f32 = sm.eigenvalues.iter().sum();
        ui.horizontal(|ui| {
            ui.label("the 2D shape model: mean + Σ b_j φ_j, each b_j within ±3√λ_j");
            if ui.button("reset").clicked() {
                self.modes.iter_mut().for_each(|b| *b = 0.0);
            }
        });
        ui.columns(2, |cols| {
            egui::ScrollArea::vertical().show(&mut cols[0], |ui| {
                for (j, b) in self.modes.iter_mut().enumerate() {
                    let sd = sm.eigenvalues[j].max(0.0).sqrt();
                    ui.horizontal(|ui| {
                        ui.add(
                            egui::Slider::new(b, -3.0 * sd..=3.0 * sd)
                                .text(format!("mode {j}"))
                                .show_value(false),
                        );
                        ui.small(format!(
                            "{:.1} % of the variance",
                            100.0 * sm.eigenvalues[j] / total.max(1e-12)
                        ));
                    });
                }
            });
            let shape = sm.instance(&self.modes);
            let (rect, _) = cols[1].allocate_exact_size(
                egui::vec2(cols[1].available_width(), 320.0),
                egui::Sense::hover(),
            );
            draw_fitted(
                &cols[1].painter_at(rect),
                rect,
                &shape,
                Color32::LIGHT_GREEN,
            );
        });
    }

    fn nrsfm_ui(
        &mut self,
        ui: &mut egui::Ui,
        clip: &Clip,
        wake: &Wake,
    ) -> Option<(ModelSource, crate::face3d::FaceModel3d)> {
        let mut chosen = None;
        let shapes: Vec<Option<Shape>> = clip.shapes();
        let tracked = shapes.iter().flatten().count();
        ui.horizontal(|ui| {
            ui.label(format!(
                "this clip's own track: {tracked} tracked frames of {}",
                shapes.len()
            ));
            ui.add(egui::Slider::new(&mut self.bases, 0..=bases::PAPER_MAX_BASES).text("m"));
            ui.checkbox(&mut self.perspective, "correct for perspective")
                .on_hover_text(
                    "re-factorises with each point moved to where weak perspective would have put \
                     it, using the clip's camera (60° field of view); off: the paper's weak \
                     perspective",
                );
            ui.checkbox(&mut self.skull_anchor, "anchor on the skull")
                .on_hover_text(
                    "robust method: takes out of each basis the turn it gives the points fixed \
                     to the skull (contour by the ears, nose, eye corners) and gives it to the \
                     frame's rotation, so that expressions are not read as head turns. For \
                     landmarks fixed on the face; a tracked contour lies on the silhouette and \
                     its errors then go into the pose. Off: the bases as factorised (the paper)",
                );
            let running = self.builds.iter().flatten().any(|b| !b.finished());
            if running {
                if ui.button("cancel").clicked() {
                    // Dropping a task cancels it.
                    self.builds = [None, None];
                }
            } else if ui
                .button("build the bases from this track (paper and robust)")
                .clicked()
            {
                self.build_count += 1;
                for (k, method) in [Method::Paper, Method::Robust].into_iter().enumerate() {
                    let (shapes, bases) = (shapes.clone(), self.bases);
                    let (perspective, skull_anchor) = (self.perspective, self.skull_anchor);
                    let camera = clip.camera();
                    self.builds[k] = Some(Task::spawn("nrsfm", wake.clone(), move |rep| {
                        let options = bases::Options {
                            camera: perspective.then_some(camera),
                            skull_anchor,
                            cancel: rep.cancel_flag().into(),
                            ..bases::Options::default()
                        };
                        super::worker::factorize(&shapes, bases, method, &options, rep)
                    }));
                }
            }
        });
        let build = self.build_count;
        ui.columns(2, |cols| {
            for (k, (col, b)) in cols.iter_mut().zip(&self.builds).enumerate() {
                let method = if k == 0 { "paper" } else { "robust" };
                col.strong(method);
                let Some(b) = b else {
                    col.label("not built yet");
                    continue;
                };
                match b.result() {
                    None => {
                        let (f, stage) = b.progress().unwrap_or((0.0, "starting"));
                        col.add(egui::ProgressBar::new(f).text(stage));
                    }
                    Some(Err(e)) | Some(Ok(Err(e))) => {
                        col.colored_label(Color32::from_rgb(230, 90, 80), e);
                    }
                    Some(Ok(Ok(rec))) => {
                        if col
                            .add_enabled(
                                clip.tracking_done,
                                egui::Button::new("fit with these bases"),
                            )
                            .on_hover_text("refits every frame with these bases")
                            .on_disabled_hover_text("once tracking has ended")
                            .clicked()
                        {
                            let what = format!(
                                "{method} NRSfM, m = {} (build {build})",
                                rec.model.num_bases()
                            );
                            chosen = Some((ModelSource::Teaching(what), rec.model.clone()));
                        }
                        reconstruction_ui(col, rec, k);
                    }
                }
            }
        });
        chosen
    }
}

fn reconstruction_ui(ui: &mut egui::Ui, rec: &Reconstruction, k: usize) {
    let d = &rec.diagnostics;
    let m = rec.model.num_bases();
    let fit = match rec.method {
        Method::Paper => format!(
            "rank cut 3(m + 1) = {}; G-fit residual {:.2e}",
            3 * (m + 1),
            d.g_fit_residual
        ),
        Method::Robust => format!("m = {m}, 3(m + 1) = {}", 3 * (m + 1)),
    };
    ui.label(format!(
        "{fit}; reprojection RMS {:.2} px; {} iterations",
        d.reprojection_rms_px, d.iterations
    ));
    for note in &d.notes {
        ui.small(note);
    }
    let h = 120.0;
    Plot::new(("spectrum", k))
        .height(h)
        .legend(Legend::default())
        .x_axis_label("singular value index")
        .y_axis_label("log10 σ")
        .show(ui, |p| {
            let pts: PlotPoints = d
                .singular_values
                .iter()
                .enumerate()
                .map(|(i, s)| [i as f64, s.max(1e-12).log10()])
                .collect();
            p.line(Line::new("singular values of W", pts));
            p.vline(VLine::new("rank cut 3(m + 1)", (3 * (m + 1)) as f64 - 0.5));
        });
    Plot::new(("rotations", k))
        .height(h)
        .legend(Legend::default())
        .x_axis_label("frame")
        .y_axis_label("degrees")
        .show(ui, |p| {
            let angles: Vec<(usize, [f64; 3])> = rec
                .frames
                .iter()
                .zip(&rec.rotations)
                .map(|(&f, r)| {
                    let (a, b, g) = angles_of(&r.as_dmat3());
                    (f, [a, b, g].map(f64::to_degrees))
                })
                .collect();
            for (c, name) in ["pitch α", "yaw β", "roll γ"].into_iter().enumerate() {
                let pts: PlotPoints = angles.iter().map(|(f, a)| [*f as f64, a[c]]).collect();
                p.line(Line::new(name, pts));
            }
        });
    Plot::new(("coefficients", k))
        .height(h)
        .legend(Legend::default())
        .x_axis_label("frame")
        .show(ui, |p| {
            for j in 0..m.min(3) {
                let pts: PlotPoints = rec
                    .frames
                    .iter()
                    .zip(&rec.coefficients)
                    .map(|(&f, c)| [f as f64, c[j] as f64])
                    .collect();
                p.line(Line::new(format!("p{}", j + 1), pts));
            }
        });
    // S₀ from the front (x, y), the side (z, y) and above (x, z).
    let (rect, _) = ui.allocate_exact_size(
        egui::vec2(ui.available_width(), 110.0),
        egui::Sense::hover(),
    );
    let painter = ui.painter_at(rect);
    let w = rect.width() / 3.0;
    for (v, name) in ["front", "side", "top"].into_iter().enumerate() {
        let r = Rect::from_min_size(
            rect.min + egui::vec2(v as f32 * w, 0.0),
            egui::vec2(w, rect.height()),
        );
        let pts: Vec<glam::Vec2> = rec
            .model
            .mean
            .iter()
            .map(|p| match v {
                0 => glam::Vec2::new(p.x, p.y),
                1 => glam::Vec2::new(p.z, p.y),
                _ => glam::Vec2::new(p.x, p.z),
            })
            .collect();
        draw_points(&painter, r, &pts, Color32::from_rgb(120, 180, 255));
        painter.text(
            r.left_top(),
            egui::Align2::LEFT_TOP,
            name,
            egui::FontId::proportional(11.0),
            Color32::GRAY,
        );
    }
}

fn step_label(trace: &SearchTrace, s: &TraceStep) -> String {
    if trace.method == "regression" {
        let note = if s.level == 0 && trace.first_stage_mirrored {
            " (run on the image and on its mirror image, the two averaged)"
        } else if trace.local_step == Some(s.level) {
            ": the local step, each landmark moved by its own neighbourhood"
        } else {
            ""
        };
        return format!("stage {} of {}{note}", s.level + 1, trace.steps.len());
    }
    let limits = if s.clamped_modes.is_empty() {
        "no shape parameter at its limit".to_string()
    } else {
        format!("at their ±3√λ limit: modes {:?}", s.clamped_modes)
    };
    format!(
        "pyramid level {}, iteration {}; {limits}",
        s.level,
        s.iteration + 1
    )
}

/// The frame around the face with the step's shapes: before (orange), the candidates chosen
/// (red), after the projection (green), and the selected landmark's normal.
fn draw_step(
    ui: &mut egui::Ui,
    tex: &egui::TextureHandle,
    frame_size: (u32, u32),
    s: &TraceStep,
    landmark: usize,
) {
    let (Some(before), Some(targets), Some(after)) = (
        shape_of(&s.before),
        shape_of(&s.targets),
        shape_of(&s.after),
    ) else {
        return;
    };
    let (lo, hi) = bounds(&[after.0, before.0].concat());
    let pad = 0.15 * (hi - lo).max_element();
    let (lo, hi) = (lo - pad, hi + pad);
    let size = egui::vec2(ui.available_width(), 220.0);
    let (rect, _) = ui.allocate_exact_size(size, egui::Sense::hover());
    let scale = (rect.width() / (hi.x - lo.x)).min(rect.height() / (hi.y - lo.y));
    let to = |p: glam::Vec2| rect.min + egui::vec2((p.x - lo.x) * scale, (p.y - lo.y) * scale);
    let painter = ui.painter_at(rect);
    let (w, h) = (frame_size.0 as f32, frame_size.1 as f32);
    let full = Rect::from_min_max(
        to(glam::Vec2::splat(-0.5)),
        to(glam::Vec2::new(w - 0.5, h - 0.5)),
    );
    painter.image(
        tex.id(),
        full,
        Rect::from_min_max(Pos2::ZERO, Pos2::new(1.0, 1.0)),
        Color32::WHITE,
    );
    for (shape, colour) in [
        (&before, Color32::from_rgb(255, 160, 40)),
        (&targets, Color32::from_rgb(240, 60, 60)),
        (&after, Color32::from_rgb(60, 240, 120)),
    ] {
        for p in shape.0.iter() {
            painter.circle_filled(to(*p), 1.8, colour);
        }
    }
    if let Some(l) = s.landmarks.get(landmark) {
        let n = glam::Vec2::from(l.normal);
        let p = before[landmark];
        let reach = *l.offsets.last().unwrap_or(&1) as f32 * (1 << s.level) as f32;
        painter.line_segment(
            [to(p - n * reach), to(p + n * reach)],
            Stroke::new(1.5, Color32::YELLOW),
        );
    }
    painter.circle_stroke(to(after[landmark]), 4.0, Stroke::new(1.5, Color32::WHITE));
}

/// A shape drawn with its contours, fitted into `rect`.
fn draw_fitted(painter: &egui::Painter, rect: Rect, shape: &Shape, colour: Color32) {
    let pts: Vec<glam::Vec2> = shape.0.to_vec();
    let place = fit_into(rect, &pts);
    for c in CONTOURS {
        let mut line: Vec<Pos2> = c.indices().map(|i| place(pts[i])).collect();
        if c.closed {
            line.push(line[0]);
        }
        painter.line(line, Stroke::new(1.2, colour));
    }
}

fn draw_points(painter: &egui::Painter, rect: Rect, pts: &[glam::Vec2], colour: Color32) {
    let place = fit_into(rect, pts);
    for p in pts {
        painter.circle_filled(place(*p), 1.8, colour);
    }
}

/// Maps points into `rect` keeping their aspect, with a margin.
fn fit_into(rect: Rect, pts: &[glam::Vec2]) -> impl Fn(glam::Vec2) -> Pos2 {
    let (lo, hi) = bounds(pts);
    let span = (hi - lo).max(glam::Vec2::splat(1e-6));
    let scale = 0.9 * (rect.width() / span.x).min(rect.height() / span.y);
    let centre = 0.5 * (lo + hi);
    let c = rect.center();
    move |p: glam::Vec2| c + egui::vec2((p.x - centre.x) * scale, (p.y - centre.y) * scale)
}

/// The corners of the points' bounding box.
fn bounds(pts: &[glam::Vec2]) -> (glam::Vec2, glam::Vec2) {
    pts.iter().fold(
        (glam::Vec2::INFINITY, glam::Vec2::NEG_INFINITY),
        |(lo, hi), p| (lo.min(*p), hi.max(*p)),
    )
}
