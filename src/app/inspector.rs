//! The current frame's fit: k (0..m) refits this frame at once; a basis picker with its
//! coefficient (±3σ) to see what one basis does; pose, RMS and stage times.

use super::clip::{FitSet, FrameRecord};
use super::commands::{Command, Commands};
use super::state::{Mode3d, Settings};
use crate::camera::Camera;
use crate::eval::synth::score::pose_error;
use crate::face3d::FaceModel3d;
use crate::fit::{pose_and_coeffs, FitOptions, FrameFit};
use eframe::egui;

/// (clip, fit set, frame, k): which refit is cached.
type RefitKey = (usize, usize, usize, usize);

#[derive(Default)]
pub struct Inspector {
    /// The fit of one frame with k bases.
    refit: Option<(RefitKey, Result<FrameFit, String>)>,
    /// The basis coefficient set by hand: (basis, value); None shows the fitted value.
    pub coeff_override: Option<(usize, f32)>,
    /// Leave out the stage times (they change run to run: snapshots).
    pub hide_times: bool,
}

/// σ of basis `i`'s coefficient (1 where the model records no variance).
pub fn sigma(model: &FaceModel3d, i: usize) -> f32 {
    match model.variances.get(i) {
        Some(v) if *v > 0.0 => v.sqrt(),
        _ => 1.0,
    }
}

impl Inspector {
    /// The fit of `frame` with `k` bases of the fit set in use (`set`: clip and set ids): the
    /// set's own fit when k is its k, else a refit warm-started from it (cached per clip, set,
    /// frame and k).
    pub fn fit_for(
        &mut self,
        fits: &FitSet,
        set: (usize, usize),
        camera: &Camera,
        frame: &FrameRecord,
        k: usize,
    ) -> Option<Result<FrameFit, String>> {
        let shape = frame.track.shape.as_ref()?;
        let outcome = fits.frames.get(frame.index);
        let fitted = outcome.and_then(|o| o.fit.as_ref());
        if k == fits.k {
            match (fitted, outcome.and_then(|o| o.error.as_ref())) {
                (Some(f), _) => return Some(Ok(f.clone())),
                (None, Some(e)) => return Some(Err(e.to_string())),
                // Not refitted yet: fit it here.
                (None, None) => {}
            }
        }
        let k = k.min(fits.model.num_bases());
        let key = (set.0, set.1, frame.index, k);
        if self.refit.as_ref().is_none_or(|(kk, _)| *kk != key) {
            let r = pose_and_coeffs(
                &fits.model,
                camera,
                shape,
                k,
                &FitOptions::default(),
                fitted,
            )
            .map_err(|e| e.to_string());
            self.refit = Some((key, r));
        }
        self.refit.as_ref().map(|(_, r)| r.clone())
    }

    #[allow(clippy::too_many_arguments)]
    pub fn ui(
        &mut self,
        ui: &mut egui::Ui,
        fits: &FitSet,
        entry: Option<&FrameRecord>,
        fit: Option<&Result<FrameFit, String>>,
        busy: bool,
        s: &mut Settings,
        out: &mut Commands,
    ) {
        let model = &*fits.model;
        let m = model.num_bases();
        ui.heading("Fit");
        ui.small(format!("3D model: {}", fits.source.label()))
            .on_hover_text(&model.provenance);
        ui.add(egui::Slider::new(&mut s.k, 0..=m).text("k"))
            .on_hover_text("bases in the fit of this frame (refits at once)");
        if s.k.min(m) != fits.k
            && ui
                .add_enabled(
                    !busy,
                    egui::Button::new(format!("refit the clip with k = {}", s.k.min(m))),
                )
                .on_hover_text(format!("the plot's curves use k = {}", fits.k))
                .on_disabled_hover_text("once tracking and the model work have ended")
                .clicked()
        {
            out.push(Command::Refit);
        }
        match fit {
            Some(Ok(f)) => {
                ui.label(
                    egui::RichText::new(format!("RMS {:.3} px", f.rms_px))
                        .strong()
                        .size(16.0),
                );
                let [a, b, g] = f.pose.angles_deg;
                let t = f.pose.translation_cm;
                egui::Grid::new("pose").num_columns(2).show(ui, |ui| {
                    ui.label("rotation α β γ");
                    ui.monospace(format!("{a:6.1}° {b:6.1}° {g:6.1}°"));
                    ui.end_row();
                    ui.label("translation");
                    ui.monospace(format!("{:5.1} {:5.1} {:5.1} cm", t.x, t.y, t.z));
                    ui.end_row();
                    ui.label("iterations");
                    ui.monospace(format!(
                        "{}{}{}",
                        f.iterations,
                        if f.converged { "" } else { " (not converged)" },
                        if f.warm_started { ", warm" } else { ", cold" }
                    ));
                    ui.end_row();
                    if let Some(truth) = entry.and_then(|e| e.truth.as_ref()) {
                        let [a, b, g] = truth.pose.angles_deg;
                        let (rot, trans) = pose_error(f, truth);
                        ui.label("true rotation");
                        ui.monospace(format!("{a:6.1}° {b:6.1}° {g:6.1}°"));
                        ui.end_row();
                        ui.label("pose error");
                        ui.monospace(format!("{rot:5.2}°  {trans:4.2} cm"));
                        ui.end_row();
                        let nme = entry
                            .and_then(|e| e.track.shape.as_ref())
                            .zip(truth.landmarks.as_ref())
                            .map(|(s, t)| crate::eval::metrics::nme(s, t));
                        if let Some(nme) = nme {
                            ui.label("landmark NME");
                            ui.monospace(format!("{:5.2} %", 100.0 * nme));
                            ui.end_row();
                        }
                    }
                });
            }
            Some(Err(e)) => {
                ui.colored_label(
                    egui::Color32::from_rgb(230, 90, 80),
                    format!("fit failed: {e}"),
                );
            }
            None => {
                ui.label("no face on this frame");
            }
        }
        if let Some(e) = entry.filter(|_| !self.hide_times) {
            let t = &e.times;
            ui.small(format!(
                "decode {:.1} · detect {:.1} · ASM {:.1} · fit {:.2} ms",
                t.decode_ms, t.detect_ms, t.asm_ms, t.fit_ms
            ));
        }
        ui.separator();
        ui.heading("Basis");
        if m == 0 {
            ui.label("the model has no bases");
            return;
        }
        let before = s.basis;
        s.basis = s.basis.min(m - 1);
        ui.add(egui::Slider::new(&mut s.basis, 0..=m - 1).text("basis i"));
        if s.basis != before {
            self.coeff_override = None;
        }
        let sg = sigma(model, s.basis);
        let fitted = match fit {
            Some(Ok(f)) => f.coeffs.get(s.basis).copied().unwrap_or(0.0),
            _ => 0.0,
        };
        let mut v = match self.coeff_override {
            Some((i, v)) if i == s.basis => v,
            _ => fitted,
        };
        let slider = egui::Slider::new(&mut v, -3.0 * sg..=3.0 * sg).text("coefficient");
        if ui
            .add(slider)
            .on_hover_text("±3σ; moves the 3D face along this basis")
            .changed()
        {
            self.coeff_override = Some((s.basis, v));
        }
        ui.horizontal(|ui| {
            ui.label(format!("fitted {fitted:.3}, σ {sg:.3}"));
            if self.coeff_override.is_some() && ui.button("back to the fit").clicked() {
                self.coeff_override = None;
            }
        });
        let mut basis_mode = s.mode == Mode3d::Basis;
        if ui
            .checkbox(&mut basis_mode, "colour the 3D face by this basis")
            .changed()
        {
            s.mode = if basis_mode {
                Mode3d::Basis
            } else {
                Mode3d::Textured
            };
        }
    }
}
