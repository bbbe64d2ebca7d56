//! The 3D face: the fitted (or inspector-edited) shape as a mesh drawn by `crate::pictures::render`
//! offscreen and shown as a texture. Orbit by dragging, zoom by scrolling, double-click resets;
//! textured, shaded, wireframe or basis colour-map modes; the textured face wears this frame's
//! texture, the clip's gathered texture, or the clip's texture with this frame's expression
//! (the expression ratio image, `crate::pictures::texture`); optionally the video camera's view
//! over the frame.

use super::frames::FrameImage;
use super::state::{Mode3d, Settings};
use super::task::{Task, Wake};
use crate::camera::Camera;
use crate::face3d::{FaceModel3d, Shape3};
use crate::fit::FrameFit;
use crate::pictures::mesh::{self, MeshOptions};
use crate::pictures::render::{
    FaceRenderer, Gpu, GraphicsApi, Mode, Offscreen, Scene, View, OFFSCREEN_FORMAT,
};
use crate::pictures::texture::{self, TextureChoice, TextureImages};
use crate::shape::Shape;
use eframe::{egui, egui_wgpu};
use egui::{Color32, TextureHandle, TextureOptions};
use std::borrow::Cow;
use std::sync::Arc;

/// What the 3D view needs of the current frame.
pub struct Face3dInput<'a> {
    /// The frame, in whose full image's pixels `shape2d` is.
    pub image: &'a FrameImage,
    pub shape2d: &'a Shape,
    pub fit: &'a FrameFit,
    /// The clip's camera (the camera view draws through it).
    pub camera: Camera,
    /// Basis `i` with coefficient value `v` replacing the fitted one (inspector).
    pub coeff_override: Option<(usize, f32)>,
    /// Tells clips, fit sets and frames apart for the render cache.
    pub key: [usize; 3],
    /// The clip's texture, once some frames are gathered.
    pub texture: Option<&'a TextureImages>,
}

/// A face mesh and the texture it wears, shared rather than copied (a 4K frame is 25 MB).
struct Worn {
    mesh: crate::pictures::mesh::Mesh,
    texture: Arc<image::RgbImage>,
    choice: TextureChoice,
}

/// Makes one frame's expression ratio image.
type RatioTask = Task<(), Result<image::RgbImage, String>>;

struct Target {
    gpu: Gpu,
    renderer: FaceRenderer,
    offscreen: Option<Offscreen>,
}

#[derive(Default)]
pub struct View3d {
    target: Option<Result<Target, String>>,
    texture: Option<TextureHandle>,
    /// The texture's size in pixels (the camera view keeps the frame's aspect).
    tex_size: (u32, u32),
    last_key: Vec<u64>,
    basis_scalars: Option<(usize, Vec<f32>)>,
    /// The mesh and its texture for the frame shown, and what they were made for (orbiting
    /// only moves the camera: the ratio image is not made again).
    dressed: Option<(Vec<u64>, Worn)>,
    /// The expression ratio image of the frame shown, made in the background (a few ms, too
    /// long for the UI's frame) for the dressing of that key; meanwhile the face wears
    /// `last_ratio` (or, with none yet, the view keeps its last picture).
    ratio: Option<(Vec<u64>, RatioTask)>,
    /// The last ratio image made and its clip: what a new frame wears until its own comes, so
    /// that a face played faster than its ratio images are made still follows the frames.
    last_ratio: Option<(u64, Arc<image::RgbImage>)>,
    /// Time of the last render + read-back, ms.
    pub render_ms: f32,
    /// The mesh, its texture (the full frame when the face wears the frame) and the picture
    /// of the last render (what the exports write).
    pub last_mesh: Option<crate::pictures::mesh::Mesh>,
    pub last_texture: Option<Arc<image::RgbImage>>,
    pub last_image: Option<image::RgbaImage>,
    pub error: Option<String>,
}

/// The 3D landmarks to draw: the fit's, or with one coefficient replaced.
pub fn shape3(model: &FaceModel3d, fit: &FrameFit, over: Option<(usize, f32)>) -> Shape3 {
    match over {
        Some((i, v)) if i < model.num_bases() => {
            let mut c = fit.coeffs.clone();
            if c.len() <= i {
                c.resize(i + 1, 0.0);
            }
            c[i] = v;
            model.shape(&c)
        }
        _ => fit.landmarks3d,
    }
}

impl View3d {
    /// Whether an expression ratio image is still being made.
    pub fn ratio_pending(&self) -> bool {
        self.ratio.is_some()
    }

    /// Puts a finished ratio image on the face it was made for (and has the view drawn again).
    fn take_ratio(&mut self) -> Result<(), String> {
        let Some((key, task)) = self.ratio.as_mut() else {
            return Ok(());
        };
        task.poll();
        if !task.finished() {
            return Ok(());
        }
        let made = task.take_result();
        let key = std::mem::take(key);
        self.ratio = None;
        let image = Arc::new(made.unwrap_or_else(|| Err("no ratio image".into()))??);
        self.last_ratio = Some((key[0], image.clone()));
        if let Some((_, d)) = self.dressed.as_mut().filter(|(k, _)| *k == key) {
            d.texture = image;
            d.choice = TextureChoice::Ratio;
            self.last_key.clear();
        }
        Ok(())
    }

    /// Uses eframe's device when there is one (else opens an adapter of its own).
    pub fn new(render_state: Option<&egui_wgpu::RenderState>) -> View3d {
        let gpu = match render_state {
            Some(rs) => Ok(Gpu {
                device: rs.device.clone(),
                queue: rs.queue.clone(),
                info: rs.adapter.get_info(),
                adapter: rs.adapter.clone(),
            }),
            None => Gpu::new(GraphicsApi::Auto).map_err(|e| e.to_string()),
        };
        View3d {
            target: Some(gpu.map(|gpu| Target {
                renderer: FaceRenderer::new(&gpu.device, OFFSCREEN_FORMAT),
                gpu,
                offscreen: None,
            })),
            ..Default::default()
        }
    }

    /// Draws the view; returns whether it shows this frame's 3D face.
    pub fn ui(
        &mut self,
        ui: &mut egui::Ui,
        model: &FaceModel3d,
        input: Option<Face3dInput<'_>>,
        s: &mut Settings,
    ) -> bool {
        ui.horizontal_wrapped(|ui| {
            ui.selectable_value(&mut s.mode, Mode3d::Textured, "textured");
            ui.selectable_value(&mut s.mode, Mode3d::Shaded, "shaded");
            ui.selectable_value(&mut s.mode, Mode3d::Wire, "wire");
            ui.selectable_value(&mut s.mode, Mode3d::Basis, format!("basis {}", s.basis));
            ui.separator();
            ui.checkbox(&mut s.wireframe, "edges");
            ui.checkbox(&mut s.landmarks3d, "landmarks");
            ui.checkbox(&mut s.camera_view, "camera view");
        });
        if s.mode == Mode3d::Textured {
            ui.horizontal_wrapped(|ui| {
                for (choice, label, hover) in [
                    (TextureChoice::Frame, "this frame's texture", "the frame itself, through the tracked landmarks"),
                    (TextureChoice::Clip, "the clip's texture", "gathered over the tracked frames: each texel from the frames that saw it best, the unseen from the mirror side"),
                    (TextureChoice::Ratio, "with this frame's expression", "the clip's texture times this frame's expression ratio image (the paper's rendering)"),
                ] {
                    ui.selectable_value(&mut s.texture, choice, label).on_hover_text(hover);
                }
            });
        }
        let avail = ui.available_size();
        let (rect, response) = ui.allocate_exact_size(avail, egui::Sense::click_and_drag());
        if !s.camera_view {
            if response.dragged() {
                let d = response.drag_delta();
                s.yaw_deg = (s.yaw_deg - 0.4 * d.x).rem_euclid(360.0);
                if s.yaw_deg > 180.0 {
                    s.yaw_deg -= 360.0;
                }
                s.pitch_deg = (s.pitch_deg + 0.4 * d.y).clamp(-85.0, 85.0);
            }
            if response.hovered() {
                let scroll = ui.input(|i| i.smooth_scroll_delta.y);
                if scroll != 0.0 {
                    s.zoom = (s.zoom * (-0.002 * scroll).exp()).clamp(0.3, 3.0);
                }
            }
            if response.double_clicked() {
                let d = Settings::default();
                (s.yaw_deg, s.pitch_deg, s.zoom) = (d.yaw_deg, d.pitch_deg, d.zoom);
            }
        }
        let painter = ui.painter_at(rect);
        painter.rect_filled(rect, 0.0, Color32::from_rgb(5, 5, 8));
        // A ratio image that came for a frame no longer drawn is dropped here.
        if let Err(e) = self.take_ratio() {
            self.error = Some(e);
        }
        let Some(input) = input else {
            painter.text(
                rect.center(),
                egui::Align2::CENTER_CENTER,
                "no 3D fit on this frame",
                egui::FontId::proportional(14.0),
                Color32::GRAY,
            );
            return false;
        };
        let ppp = ui.ctx().pixels_per_point();
        // Whole multiples of 8 px, so resizing the panel does not re-create the target often.
        let px = |v: f32| (((v * ppp) as u32).clamp(16, 1024) / 8) * 8;
        let (w, h) = (px(rect.width()), px(rect.height()));
        if let Err(e) = self.render(model, &input, s, w, h, ui.ctx()) {
            self.error = Some(e);
        } else {
            self.error = None;
        }
        // The picture kept while the first ratio image is made is of another frame.
        let of_this_frame = self.last_key.get(..3) == Some(&input.key.map(|k| k as u64)[..]);
        let shown = self.error.is_none() && self.texture.is_some() && of_this_frame;
        match (&self.texture, &self.error) {
            (_, Some(e)) => {
                painter.text(
                    rect.center(),
                    egui::Align2::CENTER_CENTER,
                    format!("3D view unavailable: {e}"),
                    egui::FontId::proportional(13.0),
                    Color32::from_rgb(230, 90, 80),
                );
            }
            (Some(tex), None) => {
                let (tw, th) = self.tex_size;
                let scale = (rect.width() / tw.max(1) as f32).min(rect.height() / th.max(1) as f32);
                let shown = egui::Rect::from_center_size(
                    rect.center(),
                    egui::vec2(tw as f32 * scale, th as f32 * scale),
                );
                painter.image(
                    tex.id(),
                    shown,
                    egui::Rect::from_min_max(egui::Pos2::ZERO, egui::pos2(1.0, 1.0)),
                    Color32::WHITE,
                );
            }
            _ => {}
        }
        if !s.camera_view {
            painter.text(
                rect.left_bottom() + egui::vec2(6.0, -6.0),
                egui::Align2::LEFT_BOTTOM,
                format!(
                    "yaw {:.0}°  pitch {:.0}°  (drag to orbit, scroll to zoom, double-click resets)",
                    s.yaw_deg, s.pitch_deg
                ),
                egui::FontId::proportional(11.0),
                Color32::from_gray(160),
            );
        }
        shown
    }

    fn render(
        &mut self,
        model: &FaceModel3d,
        input: &Face3dInput<'_>,
        s: &Settings,
        w: u32,
        h: u32,
        ctx: &egui::Context,
    ) -> Result<(), String> {
        let key: Vec<u64> = vec![
            input.key[0] as u64,
            input.key[1] as u64,
            input.key[2] as u64,
            s.mode as u64 | (s.texture as u64) << 8,
            s.basis as u64,
            s.wireframe as u64,
            s.landmarks3d as u64,
            s.camera_view as u64,
            s.yaw_deg.to_bits() as u64,
            s.pitch_deg.to_bits() as u64,
            s.zoom.to_bits() as u64,
            input.fit.coeffs.len() as u64,
            input.fit.rms_px.to_bits() as u64,
            input
                .coeff_override
                .map_or(u64::MAX, |(i, v)| ((i as u64) << 32) | v.to_bits() as u64),
            w as u64,
            h as u64,
            input.texture.map_or(0, |t| t.frames as u64),
        ];
        if key == self.last_key && self.texture.is_some() {
            return Ok(());
        }
        let target = match self.target.as_mut() {
            Some(Ok(t)) => t,
            Some(Err(e)) => return Err(e.clone()),
            None => return Err("no renderer".into()),
        };
        let t0 = std::time::Instant::now();
        let opts = MeshOptions::default();
        let model_shape = shape3(model, input.fit, input.coeff_override);
        let frame_size = input.image.size();
        let (shape, view_size) = if s.camera_view {
            let r = input.fit.pose.rotation();
            let t = input.fit.pose.translation_cm;
            // The camera view keeps the frame's aspect inside the panel.
            let scale = (w as f32 / frame_size.0 as f32).min(h as f32 / frame_size.1 as f32);
            let vw = ((frame_size.0 as f32 * scale) as u32).max(16);
            let vh = ((frame_size.1 as f32 * scale) as u32).max(16);
            (model_shape.map(|p| r * p + t), (vw, vh))
        } else {
            (model_shape, (w, h))
        };
        let choice = if s.mode == Mode3d::Textured {
            s.texture
        } else {
            TextureChoice::Frame
        };
        let dress_key = vec![
            key[0],
            key[1],
            key[2],
            key[7],
            key[11],
            key[12],
            key[13],
            choice as u64,
            input.texture.map_or(0, |t| t.frames as u64),
        ];
        if self.dressed.as_ref().is_none_or(|(k, _)| *k != dress_key) {
            let ratio_images = input
                .texture
                .filter(|t| choice == TextureChoice::Ratio && t.frames > 0);
            // The ratio image comes from the background; till then, the last one made for
            // this clip, or the clip's texture.
            let interim = self
                .last_ratio
                .as_ref()
                .filter(|(clip, _)| ratio_images.is_some() && *clip == dress_key[0])
                .map(|(_, image)| image.clone());
            let worn = if ratio_images.is_some() {
                TextureChoice::Clip
            } else {
                choice
            };
            self.ratio = ratio_images.map(|images| {
                let (images, frame) = (images.clone(), input.image.full.clone());
                let (fit, camera) = (input.fit.clone(), input.camera);
                let ctx = ctx.clone();
                let wake: Wake = Arc::new(move || ctx.request_repaint());
                let task = Task::spawn("ratio image", wake, move |_| {
                    texture::ratio_texture(&images, &frame, &fit, &camera)
                        .map_err(|e| e.to_string())
                });
                (dress_key.clone(), task)
            });
            let d = texture::dress(
                worn,
                &shape,
                input.shape2d,
                &input.image.full,
                input.fit,
                &input.camera,
                input.texture,
                &opts,
            )
            .map_err(|e| e.to_string())?;
            // The frame itself is drawn from the copy the video panel shows (at most a
            // screen's pixels; the uvs are normalised): a 4K texture per frame is too slow.
            let texture = match d.texture {
                Cow::Borrowed(_) => input.image.shown.clone(),
                Cow::Owned(t) => Arc::new(t),
            };
            let (texture, choice) = match interim {
                Some(image) => (image, TextureChoice::Ratio),
                None => (texture, d.choice),
            };
            let owned = Worn {
                mesh: d.mesh,
                texture,
                choice,
            };
            self.dressed = Some((dress_key.clone(), owned));
        }
        // While the first ratio image is being made the view keeps its last picture (a UI
        // frame or so) rather than drawing the clip's texture first; later frames wear the
        // last ratio image meanwhile.
        let (_, dressed) = self.dressed.as_ref().expect("made above");
        if self.texture.is_some()
            && dressed.choice != TextureChoice::Ratio
            && self.ratio.as_ref().is_some_and(|(k, _)| *k == dress_key)
        {
            return Ok(());
        }
        let m = &dressed.mesh;
        let view = if s.camera_view {
            View::Camera {
                camera: input.camera,
                frame_size,
            }
        } else {
            match View::orbit_around(m, s.yaw_deg, s.pitch_deg) {
                View::Orbit(mut o) => {
                    o.distance_cm *= s.zoom;
                    View::Orbit(o)
                }
                v => v,
            }
        };
        let scalars = if s.mode == Mode3d::Basis {
            let stale = self
                .basis_scalars
                .as_ref()
                .is_none_or(|(i, _)| *i != s.basis);
            if stale {
                let v =
                    mesh::basis_displacement(model, s.basis, &opts).map_err(|e| e.to_string())?;
                self.basis_scalars = Some((s.basis, v));
            }
            self.basis_scalars.as_ref().map(|(_, v)| v.as_slice())
        } else {
            None
        };
        let mode = match s.mode {
            Mode3d::Textured => Mode::Textured,
            Mode3d::Shaded => Mode::Shaded,
            Mode3d::Wire => Mode::Wire,
            Mode3d::Basis => Mode::Basis(s.basis),
        };
        let scene = Scene {
            scalars,
            mode,
            wireframe: s.wireframe,
            landmarks: s.landmarks3d,
            // The renderer holds one texture: with the atlas bound there is no frame to show.
            background: s.camera_view && dressed.choice == TextureChoice::Frame,
            ..Scene::new(m, Some(&*dressed.texture), view)
        };
        let (vw, vh) = view_size;
        if target
            .offscreen
            .as_ref()
            .is_none_or(|o| o.size() != (vw, vh))
        {
            target.offscreen =
                Some(Offscreen::new(&target.gpu, vw, vh).map_err(|e| e.to_string())?);
        }
        let off = target.offscreen.as_ref().expect("created above");
        let img = off
            .render(&target.gpu, &mut target.renderer, &scene)
            .map_err(|e| e.to_string())?;
        let ci = egui::ColorImage::from_rgba_unmultiplied([vw as usize, vh as usize], img.as_raw());
        match &mut self.texture {
            Some(t) => t.set(ci, TextureOptions::LINEAR),
            None => self.texture = Some(ctx.load_texture("3d face", ci, TextureOptions::LINEAR)),
        }
        self.tex_size = (vw, vh);
        self.last_key = key;
        self.last_mesh = Some(m.clone());
        self.last_texture = Some(if dressed.choice == TextureChoice::Frame {
            input.image.full.clone()
        } else {
            dressed.texture.clone()
        });
        self.last_image = Some(img);
        self.render_ms = t0.elapsed().as_secs_f32() * 1e3;
        Ok(())
    }
}
