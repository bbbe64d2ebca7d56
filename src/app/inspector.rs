//! The current frame's fit: k (0..m) refits this frame at once; a basis picker with its
//! coefficient (±3σ) to see what one basis does; pose, RMS and stage times.

use super::commands::{Command, Commands};
use super::state::{Entry, Mode3d, Settings};
use crate::camera::Camera;
use crate::face3d::FaceModel3d;
use crate::fit::{pose_and_coeffs, FitOptions, FrameFit};
use crate::synth::score::pose_error;
use eframe::egui;

/// (clip, frame, k): which refit is cached.
type RefitKey = (usize, usize, usize);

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
    /// The fit of `entry` with `k` bases: the tracked fit when k is the pipeline's, else a refit
    /// warm-started from it (cached per clip, frame and k).
    pub fn fit_for(
        &mut self,
        model: &FaceModel3d,
        clip_id: usize,
        pipeline_k: usize,
        entry: &Entry,
        k: usize,
    ) -> Option<Result<FrameFit, String>> {
        let shape = entry.result.track.shape.as_ref()?;
        if k == pipeline_k {
            if let Some(f) = &entry.result.fit {
                return Some(Ok(f.clone()));
            }
        }
        let key = (clip_id, entry.result.index, k);
        if self.refit.as_ref().is_none_or(|(kk, _)| *kk != key) {
            let (w, h) = entry.size;
            let camera = Camera::from_frame_size(w, h);
            let r = pose_and_coeffs(
                model,
                &camera,
                shape,
                k,
                &FitOptions::default(),
                entry.result.fit.as_ref(),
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
        model: &FaceModel3d,
        pipeline_k: usize,
        entry: Option<&Entry>,
        fit: Option<&Result<FrameFit, String>>,
        s: &mut Settings,
        out: &mut Commands,
    ) {
        let m = model.num_bases();
        ui.heading("Fit");
        ui.add(egui::Slider::new(&mut s.k, 0..=m).text("k"))
            .on_hover_text("bases in the fit of this frame (refits at once)");
        if s.k != pipeline_k
            && ui
                .button(format!("re-track the clip with k = {}", s.k))
                .on_hover_text(format!("the plot's tracked curve uses k = {pipeline_k}"))
                .clicked()
        {
            out.push(Command::Retrack);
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
                    if let Some((truth, err)) = entry.and_then(|e| e.truth.as_ref()) {
                        let [a, b, g] = truth.pose.angles_deg;
                        let (rot, trans) = pose_error(f, truth);
                        ui.label("true rotation");
                        ui.monospace(format!("{a:6.1}° {b:6.1}° {g:6.1}°"));
                        ui.end_row();
                        ui.label("pose error");
                        ui.monospace(format!("{rot:5.2}°  {trans:4.2} cm"));
                        ui.end_row();
                        if let Some(nme) = err.nme {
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
            let t = &e.result.times;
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
