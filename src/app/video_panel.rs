//! The frame with what the tracker found: landmarks, contours, the detector box, the raw
//! (unsmoothed) shape, the truth of a synthetic clip, and whether the face was tracked, lost or
//! re-detected.

use super::clip::FrameRecord;
use super::state::Settings;
use crate::shape::{Shape, CONTOURS};
use eframe::egui;
use egui::{Color32, Pos2, Rect, Stroke, TextureHandle, TextureOptions};

/// The frame's texture, re-uploaded only when the frame changes.
#[derive(Default)]
pub struct VideoPanel {
    texture: Option<(usize, usize, TextureHandle)>,
    /// The last frame size seen (a frame not decoded yet keeps the layout).
    size: (u32, u32),
}

/// An RGB image as egui's colour image.
pub fn color_image(img: &image::RgbImage) -> egui::ColorImage {
    egui::ColorImage::from_rgb([img.width() as usize, img.height() as usize], img.as_raw())
}

impl VideoPanel {
    /// `clip_id` tells clips apart (a new clip's frame 0 is a different image).
    pub fn ui(
        &mut self,
        ui: &mut egui::Ui,
        entry: Option<&FrameRecord>,
        image: Option<&super::frames::FrameImage>,
        failure: Option<&str>,
        clip_id: usize,
        s: &mut Settings,
    ) {
        ui.horizontal_wrapped(|ui| {
            ui.checkbox(&mut s.show_points, "points");
            ui.checkbox(&mut s.show_contours, "contours");
            ui.checkbox(&mut s.show_box, "detector box");
            ui.checkbox(&mut s.show_raw, "raw shape");
            if entry.is_some_and(|e| e.truth.is_some()) {
                ui.checkbox(&mut s.show_truth, "truth")
                    .on_hover_text("the exact landmarks the synthetic clip was drawn with");
            }
            if let Some(e) = entry {
                let t = &e.track;
                let (text, colour) = match (&t.shape, t.detected) {
                    (None, _) if e.damage.is_some() => (
                        "DAMAGED: not decoded".to_string(),
                        Color32::from_rgb(240, 160, 60),
                    ),
                    (None, _) => ("LOST: no face".to_string(), Color32::from_rgb(230, 70, 60)),
                    (Some(_), true) => (
                        format!("re-detected (conf {:.2})", t.confidence),
                        Color32::from_rgb(240, 200, 60),
                    ),
                    (Some(_), false) => (
                        format!("tracking (conf {:.2})", t.confidence),
                        Color32::from_rgb(90, 200, 110),
                    ),
                };
                ui.colored_label(colour, text);
            }
        });
        let Some(e) = entry else {
            ui.centered_and_justified(|ui| ui.label("waiting for the first frame…"));
            return;
        };
        let index = e.index;
        let stale = self
            .texture
            .as_ref()
            .is_none_or(|(c, i, _)| *c != clip_id || *i != index);
        if let (true, Some(image)) = (stale, image) {
            let img = color_image(&image.shown);
            match &mut self.texture {
                Some((c, i, tex)) => {
                    tex.set(img, TextureOptions::LINEAR);
                    (*c, *i) = (clip_id, index);
                }
                None => {
                    let tex = ui
                        .ctx()
                        .load_texture("video frame", img, TextureOptions::LINEAR);
                    self.texture = Some((clip_id, index, tex));
                }
            }
        }
        if let Some(i) = image {
            self.size = i.size();
        }
        let size = (self.size.0 as f32, self.size.1 as f32);
        let (w, h) = (size.0.max(1.0), size.1.max(1.0));
        let avail = ui.available_size();
        let scale = (avail.x / w).min(avail.y / h).max(0.05);
        let size = egui::vec2(w * scale, h * scale);
        let (rect, _) = ui.allocate_exact_size(avail, egui::Sense::hover());
        let rect = Rect::from_center_size(rect.center(), size);
        let painter = ui.painter_at(rect);
        match (&self.texture, image.is_some() || !stale) {
            (Some((_, _, tex)), true) => {
                painter.image(
                    tex.id(),
                    rect,
                    Rect::from_min_max(Pos2::ZERO, Pos2::new(1.0, 1.0)),
                    Color32::WHITE,
                );
            }
            // Not decoded yet (the frame server is on it), or it cannot be: say why.
            _ => {
                painter.rect_filled(rect, 0.0, Color32::from_gray(20));
                let (text, colour) = match failure {
                    Some(why) => (
                        format!("frame {index} cannot be decoded: {why}"),
                        Color32::from_rgb(230, 90, 80),
                    ),
                    None => ("decoding the frame…".to_string(), Color32::GRAY),
                };
                painter.text(
                    rect.center(),
                    egui::Align2::CENTER_CENTER,
                    text,
                    egui::FontId::proportional(14.0),
                    colour,
                );
            }
        }
        // Pixel centres (0-based) to screen.
        let to_screen =
            |p: glam::Vec2| rect.min + egui::vec2((p.x + 0.5) * scale, (p.y + 0.5) * scale);
        let t = &e.track;
        if s.show_box {
            if let Some(b) = &t.face_box {
                let r = Rect::from_min_size(
                    rect.min + egui::vec2(b.x * scale, b.y * scale),
                    egui::vec2(b.width * scale, b.height * scale),
                );
                painter.rect_stroke(
                    r,
                    0.0,
                    Stroke::new(1.5, Color32::from_rgb(80, 160, 255)),
                    egui::StrokeKind::Middle,
                );
            }
        }
        if s.show_raw {
            if let Some(raw) = &t.raw {
                draw_shape(
                    &painter,
                    raw,
                    &to_screen,
                    s.show_contours,
                    true,
                    Color32::from_rgb(255, 140, 40),
                );
            }
        }
        if let Some(truth) = e.truth.as_ref().and_then(|t| t.landmarks.as_ref()) {
            if s.show_truth {
                draw_shape(
                    &painter,
                    truth,
                    &to_screen,
                    false,
                    true,
                    Color32::from_rgb(255, 80, 220),
                );
            }
        }
        if let Some(shape) = &t.shape {
            if s.show_contours || s.show_points {
                draw_shape(
                    &painter,
                    shape,
                    &to_screen,
                    s.show_contours,
                    s.show_points,
                    Color32::from_rgb(60, 255, 120),
                );
            }
        }
    }
}

fn draw_shape(
    painter: &egui::Painter,
    shape: &Shape,
    to_screen: &dyn Fn(glam::Vec2) -> Pos2,
    contours: bool,
    points: bool,
    colour: Color32,
) {
    let p = shape.points();
    if contours {
        for c in CONTOURS {
            let mut line: Vec<Pos2> = c.indices().map(|i| to_screen(p[i])).collect();
            if c.closed {
                line.push(line[0]);
            }
            painter.line(line, Stroke::new(1.0, colour.gamma_multiply(0.8)));
        }
    }
    if points {
        for &q in p {
            painter.circle_filled(to_screen(q), 2.0, colour);
        }
    }
}
