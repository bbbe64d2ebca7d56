//! Play / pause / step / scrub, with the keyboard: space plays or pauses, left and right step,
//! Home and End jump to the ends.

use super::clip::Clip;
use super::commands::{Command, Commands};
use eframe::egui;
use egui::Key;

/// Playback position and clock.
#[derive(Debug, Default)]
pub struct Playback {
    pub current: usize,
    pub playing: bool,
    /// Frames owed to the clock (fractional), advanced by the UI's frame time.
    clock: f64,
}

impl Playback {
    /// Advances by `dt` seconds at `fps`, never past the last of `available` frames; at the end
    /// of a finished clip playback stops. Returns whether the frame changed.
    pub fn tick(&mut self, dt: f64, fps: f64, available: usize, finished: bool) -> bool {
        if !self.playing || available == 0 {
            return false;
        }
        self.clock += dt * fps.max(1.0);
        let mut moved = false;
        while self.clock >= 1.0 {
            if self.current + 1 >= available {
                // Waiting for the worker (or at the end).
                self.clock = 0.0;
                if finished {
                    self.playing = false;
                }
                break;
            }
            self.clock -= 1.0;
            self.current += 1;
            moved = true;
        }
        moved
    }

    pub fn apply(&mut self, c: &Command, available: usize) {
        let last = available.saturating_sub(1);
        match *c {
            Command::TogglePlay => {
                self.playing = !self.playing;
                if self.playing && self.current >= last {
                    self.current = 0;
                }
                self.clock = 0.0;
            }
            Command::Pause => self.playing = false,
            Command::Step(d) => {
                self.playing = false;
                self.current = (self.current as i64 + d).clamp(0, last as i64) as usize;
            }
            Command::Seek(i) => self.current = i.min(last),
            Command::First => self.current = 0,
            Command::Last => self.current = last,
            _ => {}
        }
    }
}

/// Keyboard shortcuts (when no text field has focus).
pub fn keys(ctx: &egui::Context, out: &mut Commands) {
    if ctx.egui_wants_keyboard_input() {
        return;
    }
    ctx.input(|i| {
        if i.key_pressed(Key::Space) {
            out.push(Command::TogglePlay);
        }
        if i.key_pressed(Key::ArrowRight) {
            out.push(Command::Step(1));
        }
        if i.key_pressed(Key::ArrowLeft) {
            out.push(Command::Step(-1));
        }
        if i.key_pressed(Key::Home) {
            out.push(Command::First);
        }
        if i.key_pressed(Key::End) {
            out.push(Command::Last);
        }
    });
}

/// The transport bar: buttons, the scrub slider over the tracked frames, time and progress.
pub fn ui(
    ui: &mut egui::Ui,
    play: &Playback,
    clip: &Clip,
    shown_fps: Option<f64>,
    out: &mut Commands,
) {
    let (available, total, fps) = (clip.frames.len(), clip.total, clip.fps);
    ui.horizontal(|ui| {
        if ui
            .button("|<")
            .on_hover_text("first frame (Home)")
            .clicked()
        {
            out.push(Command::First);
        }
        if ui.button("<").on_hover_text("previous frame (←)").clicked() {
            out.push(Command::Step(-1));
        }
        let label = if play.playing { "Pause" } else { "Play" };
        if ui.button(label).on_hover_text("space").clicked() {
            out.push(Command::TogglePlay);
        }
        if ui.button(">").on_hover_text("next frame (→)").clicked() {
            out.push(Command::Step(1));
        }
        if ui
            .button(">|")
            .on_hover_text("last tracked frame (End)")
            .clicked()
        {
            out.push(Command::Last);
        }
        let mut f = play.current;
        let max = available.saturating_sub(1);
        let slider = egui::Slider::new(&mut f, 0..=max.max(1))
            .text("frame")
            .clamping(egui::SliderClamping::Always);
        ui.spacing_mut().slider_width = (ui.available_width() - 420.0).max(80.0);
        let response = ui.add_enabled(available > 0, slider);
        if response.changed() {
            out.push(Command::Seek(f.min(max)));
        }
        // Frames that could not be decoded, as red marks under the slider's track.
        let track = response.rect;
        let width = ui.spacing().slider_width;
        let x = |i: usize| track.left() + width * i as f32 / max.max(1) as f32;
        for span in clip.damage_spans() {
            let mark = egui::Rect::from_min_max(
                egui::pos2(x(span.start), track.bottom() - 3.0),
                egui::pos2(x(span.end).max(x(span.start) + 1.0), track.bottom()),
            );
            ui.painter()
                .rect_filled(mark, 0.0, egui::Color32::from_rgb(230, 70, 60));
        }
        let t = play.current as f64 / fps.max(1.0);
        let of = total.map_or_else(|| format!("{available}+"), |t| t.to_string());
        ui.monospace(format!("{t:6.2} s  {}/{of}", play.current));
        if let Some(f) = shown_fps {
            ui.small(format!("playing at {f:.1} fps (clip {fps:.1})"))
                .on_hover_text("frames shown per second over the last second");
        }
    });
}
