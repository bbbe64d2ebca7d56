//! RMS reprojection error per frame, one curve per basis count the worker fits, with a cursor
//! at the current frame; clicking the plot seeks there. On a synthetic clip, beside it, the
//! errors against the truth: landmark NME and head-pose error.

use super::commands::{Command, Commands};
use super::state::ClipCache;
use crate::synth::score::FrameError;
use eframe::egui;
use egui_plot::{Legend, Line, Plot, PlotPoints, VLine};

const PALETTE: [egui::Color32; 5] = [
    egui::Color32::from_rgb(230, 90, 80),
    egui::Color32::from_rgb(240, 190, 60),
    egui::Color32::from_rgb(90, 150, 240),
    egui::Color32::from_rgb(120, 210, 100),
    egui::Color32::from_rgb(200, 120, 230),
];

/// Points of a per-frame series, split into runs where it has values (gaps stay gaps).
fn runs(values: impl Iterator<Item = Option<f64>>) -> Vec<Vec<[f64; 2]>> {
    let mut runs: Vec<Vec<[f64; 2]>> = vec![Vec::new()];
    for (i, v) in values.enumerate() {
        match v {
            Some(v) => runs.last_mut().expect("never empty").push([i as f64, v]),
            None if !runs.last().expect("never empty").is_empty() => runs.push(Vec::new()),
            None => {}
        }
    }
    runs.retain(|r| !r.is_empty());
    runs
}

/// A per-frame plot with one colour per named series, the cursor, and click-to-seek.
fn series_plot(
    ui: &mut egui::Ui,
    id: &str,
    y_label: &str,
    series: Vec<(String, Vec<Vec<[f64; 2]>>)>,
    frames: usize,
    current: usize,
    out: &mut Commands,
) {
    let response = Plot::new(id)
        .legend(Legend::default())
        .include_x(0.0)
        .include_x(frames as f64)
        .include_y(0.0)
        .x_axis_label("frame")
        .y_axis_label(y_label)
        .allow_scroll(false)
        .show(ui, |p| {
            for (j, (name, runs)) in series.into_iter().enumerate() {
                let colour = PALETTE[j % PALETTE.len()];
                for pts in runs {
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

pub fn ui(ui: &mut egui::Ui, clip: &ClipCache, current: usize, out: &mut Commands) {
    let rms: Vec<(String, Vec<Vec<[f64; 2]>>)> = clip
        .curve_ks
        .iter()
        .enumerate()
        .map(|(j, &k)| {
            let name = if k == clip.k {
                format!("k = {k} (tracked)")
            } else {
                format!("k = {k}")
            };
            let values = clip
                .frames
                .iter()
                .map(|e| e.curve_rms.get(j).copied().flatten().map(f64::from));
            (name, runs(values))
        })
        .collect();
    let n = clip.total.unwrap_or(clip.frames.len()).max(1);
    if clip.frames.first().is_none_or(|e| e.truth.is_none()) {
        series_plot(ui, "rms per frame", "RMS px", rms, n, current, out);
        return;
    }
    let series = |f: fn(&FrameError) -> Option<f32>, scale: f64| {
        runs(clip.frames.iter().map(|e| {
            e.truth
                .as_ref()
                .and_then(|(_, err)| f(err))
                .map(|v| scale * v as f64)
        }))
    };
    let truth = vec![
        ("landmark NME %".to_string(), series(|e| e.nme, 100.0)),
        ("pose error °".to_string(), series(|e| e.rotation_deg, 1.0)),
    ];
    ui.columns(2, |cols| {
        series_plot(
            &mut cols[0],
            "rms per frame",
            "RMS px",
            rms,
            n,
            current,
            out,
        );
        series_plot(
            &mut cols[1],
            "error against the truth",
            "error vs truth",
            truth,
            n,
            current,
            out,
        );
    });
}
