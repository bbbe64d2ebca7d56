//! RMS reprojection error per frame, one curve per basis count the worker fits, with a cursor
//! at the current frame; clicking the plot seeks there.

use super::commands::{Command, Commands};
use super::state::ClipCache;
use eframe::egui;
use egui_plot::{Legend, Line, Plot, PlotPoints, VLine};

const PALETTE: [egui::Color32; 5] = [
    egui::Color32::from_rgb(230, 90, 80),
    egui::Color32::from_rgb(240, 190, 60),
    egui::Color32::from_rgb(90, 150, 240),
    egui::Color32::from_rgb(120, 210, 100),
    egui::Color32::from_rgb(200, 120, 230),
];

pub fn ui(ui: &mut egui::Ui, clip: &ClipCache, current: usize, out: &mut Commands) {
    // One line per run of frames with a fit, so frames without a face leave a gap.
    let curves: Vec<(String, Vec<Vec<[f64; 2]>>)> = clip
        .curve_ks
        .iter()
        .enumerate()
        .map(|(j, &k)| {
            let name = if k == clip.k {
                format!("k = {k} (tracked)")
            } else {
                format!("k = {k}")
            };
            let mut runs: Vec<Vec<[f64; 2]>> = vec![Vec::new()];
            for (i, e) in clip.frames.iter().enumerate() {
                match e.curve_rms.get(j).copied().flatten() {
                    Some(r) => runs
                        .last_mut()
                        .expect("never empty")
                        .push([i as f64, r as f64]),
                    None if !runs.last().expect("never empty").is_empty() => runs.push(Vec::new()),
                    None => {}
                }
            }
            (name, runs)
        })
        .collect();
    let n = clip.total.unwrap_or(clip.frames.len()).max(1);
    let response = Plot::new("rms per frame")
        .legend(Legend::default())
        .include_x(0.0)
        .include_x(n as f64)
        .include_y(0.0)
        .x_axis_label("frame")
        .y_axis_label("RMS px")
        .allow_scroll(false)
        .show(ui, |p| {
            for (j, (name, runs)) in curves.into_iter().enumerate() {
                let colour = PALETTE[j % PALETTE.len()];
                for pts in runs.into_iter().filter(|r| !r.is_empty()) {
                    p.line(Line::new(name.clone(), PlotPoints::from(pts)).color(colour));
                }
            }
            p.vline(VLine::new("current frame", current as f64).color(egui::Color32::WHITE));
            p.pointer_coordinate()
        });
    if response.response.clicked() {
        if let Some(c) = response.inner {
            out.push(Command::Seek(c.x.round().max(0.0) as usize));
        }
    }
}
