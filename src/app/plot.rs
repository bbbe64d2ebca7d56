//! RMS reprojection error per frame with the 3D model in use, one curve per basis count
//! fitted, with a cursor at the current frame; clicking the plot seeks there. On a synthetic
//! clip, beside it, the errors against the truth: landmark NME and head-pose error. The curves
//! are made once per change (at most every 250 ms while a clip grows) and thinned to about
//! 2,000 points each, keeping each stretch's highest and lowest value, so a long clip
//! costs the UI frame no more than a short one.

use super::clip::Clip;
use super::commands::{Command, Commands};
use crate::eval::synth::score::pose_error;
use eframe::egui;
use egui_plot::{Legend, Line, Plot, PlotPoints, VLine};
use std::time::{Duration, Instant};

/// How often the curves of a clip being tracked are remade.
const REFRESH: Duration = Duration::from_millis(250);

/// About the most points drawn per curve.
const MAX_POINTS: usize = 2000;

/// A live camera's plot scrolls over this many seconds, the newest frame at its right.
pub const LIVE_WINDOW_S: f64 = 10.0;

/// Named curves, each split into runs where it has values.
type Series = Vec<(String, Vec<Vec<[f64; 2]>>)>;

/// What the curves were made from: (clip, fit set, frames tracked, frames fitted).
type Key = (usize, usize, usize, usize);

/// The curves last made: for what, when, the RMS curves and the errors against the truth.
#[derive(Default)]
pub struct RmsPlot {
    made: Option<(Key, Instant, Series, Option<Series>)>,
}

const PALETTE: [egui::Color32; 5] = [
    egui::Color32::from_rgb(230, 90, 80),
    egui::Color32::from_rgb(240, 190, 60),
    egui::Color32::from_rgb(90, 150, 240),
    egui::Color32::from_rgb(120, 210, 100),
    egui::Color32::from_rgb(200, 120, 230),
];

/// Points of a per-frame series from frame `first` on, split into runs where it has values
/// (gaps stay gaps). Beyond [`MAX_POINTS`] frames, each stretch of frames gives its lowest and
/// highest point.
fn runs(values: impl Iterator<Item = Option<f64>>, first: usize) -> Vec<Vec<[f64; 2]>> {
    let values: Vec<Option<f64>> = values.collect();
    let stretch = values.len().div_ceil(MAX_POINTS / 2).max(1);
    let mut runs: Vec<Vec<[f64; 2]>> = vec![Vec::new()];
    for (s, chunk) in values.chunks(stretch).enumerate() {
        let pts: Vec<[f64; 2]> = chunk
            .iter()
            .enumerate()
            .filter_map(|(i, v)| v.map(|v| [(first + s * stretch + i) as f64, v]))
            .collect();
        let run = runs.last_mut().expect("never empty");
        match (pts.is_empty(), stretch) {
            (true, _) if !run.is_empty() => runs.push(Vec::new()),
            (true, _) => {}
            (false, 1) => run.extend(pts),
            (false, _) => {
                let lo = pts
                    .iter()
                    .min_by(|a, b| a[1].total_cmp(&b[1]))
                    .expect("not empty");
                let hi = pts
                    .iter()
                    .max_by(|a, b| a[1].total_cmp(&b[1]))
                    .expect("not empty");
                run.extend(if lo[0] <= hi[0] {
                    [*lo, *hi]
                } else {
                    [*hi, *lo]
                });
            }
        }
    }
    runs.retain(|r| !r.is_empty());
    runs
}

/// A per-frame plot of frames `frames` with one colour per named series, the cursor, and
/// click-to-seek.
fn series_plot(
    ui: &mut egui::Ui,
    id: &str,
    y_label: &str,
    series: &Series,
    frames: std::ops::Range<usize>,
    current: usize,
    out: &mut Commands,
) {
    let response = Plot::new(id)
        .legend(Legend::default())
        .include_x(frames.start as f64)
        .include_x(frames.end as f64)
        .include_y(0.0)
        .x_axis_label("frame")
        .y_axis_label(y_label)
        .allow_scroll(false)
        .show(ui, |p| {
            for (j, (name, runs)) in series.iter().enumerate() {
                let colour = PALETTE[j % PALETTE.len()];
                for pts in runs {
                    p.line(Line::new(name.clone(), PlotPoints::from(pts.clone())).color(colour));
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

impl RmsPlot {
    /// `clip_id` tells clips apart.
    pub fn ui(
        &mut self,
        ui: &mut egui::Ui,
        clip: &Clip,
        clip_id: usize,
        current: usize,
        out: &mut Commands,
    ) {
        let key = (
            clip_id,
            clip.active,
            clip.frames.len(),
            clip.fit_set().frames.len(),
        );
        // A live camera's plot shows its last seconds only.
        let first = match &clip.live {
            Some(_) => clip
                .frames
                .len()
                .saturating_sub((LIVE_WINDOW_S * clip.fps.max(1.0)) as usize),
            None => 0,
        };
        let stale = self.made.as_ref().is_none_or(|(k, made, ..)| {
            (k.0, k.1) != (key.0, key.1) || (*k != key && made.elapsed() >= REFRESH)
        });
        if stale {
            let (rms, truth) = curves(clip, first);
            self.made = Some((key, Instant::now(), rms, truth));
        }
        let (_, _, rms, truth) = self.made.as_ref().expect("made above");
        let n = first..clip.total.unwrap_or(clip.frames.len()).max(first + 1);
        let Some(truth) = truth else {
            series_plot(ui, "rms per frame", "RMS px", rms, n.clone(), current, out);
            return;
        };
        ui.columns(2, |cols| {
            series_plot(
                &mut cols[0],
                "rms per frame",
                "RMS px",
                rms,
                n.clone(),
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
}

/// The RMS curves of the fit set in use from frame `first` on, and for a synthetic clip the
/// errors against its truth.
fn curves(clip: &Clip, first: usize) -> (Series, Option<Series>) {
    let fits = clip.fit_set();
    let mut order: Vec<usize> = (0..fits.curve_ks.len()).collect();
    order.sort_by_key(|&j| fits.curve_ks[j]);
    let rms = order
        .into_iter()
        .map(|j| {
            let k = fits.curve_ks[j];
            let name = if k == fits.k {
                format!("k = {k} (in use)")
            } else {
                format!("k = {k}")
            };
            let values = fits.frames[first.min(fits.frames.len())..]
                .iter()
                .map(|o| o.curve_rms.get(j).copied().flatten().map(f64::from));
            (name, runs(values, first))
        })
        .collect();
    if clip.frames.first().is_none_or(|f| f.truth.is_none()) {
        return (rms, None);
    }
    let nme = runs(
        clip.frames.iter().map(|f| {
            let truth = f.truth.as_ref()?.landmarks.as_ref()?;
            Some(100.0 * crate::eval::metrics::nme(f.track.shape.as_ref()?, truth) as f64)
        }),
        0,
    );
    let pose = runs(
        clip.frames
            .iter()
            .zip(&fits.frames)
            .map(|(f, o)| Some(pose_error(o.fit.as_ref()?, f.truth.as_ref()?).0 as f64)),
        0,
    );
    let truth = vec![
        ("landmark NME %".to_string(), nme),
        ("pose error °".to_string(), pose),
    ];
    (rms, Some(truth))
}
