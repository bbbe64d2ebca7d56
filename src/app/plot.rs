//! RMS reprojection error per frame with the 3D model in use, one curve per basis count fitted, with a cursor
//! at the current frame; clicking the plot seeks there. On a synthetic clip, beside it, the
//! errors against the truth: landmark NME and head-pose error.

use super::clip::Clip;
use super::commands::{Command, Commands};
use crate::synth::score::pose_error;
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

pub fn ui(ui: &mut egui::Ui, clip: &Clip, current: usize, out: &mut Commands) {
    let fits = clip.fit_set();
    let mut order: Vec<usize> = (0..fits.curve_ks.len()).collect();
    order.sort_by_key(|&j| fits.curve_ks[j]);
    let rms: Vec<(String, Vec<Vec<[f64; 2]>>)> = order
        .into_iter()
        .map(|j| {
            let k = fits.curve_ks[j];
            let name = if k == fits.k {
                format!("k = {k} (in use)")
            } else {
                format!("k = {k}")
            };
            let values = fits
                .frames
                .iter()
                .map(|o| o.curve_rms.get(j).copied().flatten().map(f64::from));
            (name, runs(values))
        })
        .collect();
    let n = clip.total.unwrap_or(clip.frames.len()).max(1);
    if clip.frames.first().is_none_or(|f| f.truth.is_none()) {
        series_plot(ui, "rms per frame", "RMS px", rms, n, current, out);
        return;
    }
    let nme = runs(clip.frames.iter().map(|f| {
        let truth = f.truth.as_ref()?.landmarks.as_ref()?;
        Some(100.0 * crate::metrics::nme(f.track.shape.as_ref()?, truth) as f64)
    }));
    let pose = runs(
        clip.frames
            .iter()
            .zip(&fits.frames)
            .map(|(f, o)| Some(pose_error(o.fit.as_ref()?, f.truth.as_ref()?).0 as f64)),
    );
    let truth = vec![
        ("landmark NME %".to_string(), nme),
        ("pose error °".to_string(), pose),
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
