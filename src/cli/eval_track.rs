//! `facetrace eval-track`: tracking rate, agreement with a reference track, jitter and speed.

use super::args::{DecoderArgs, TrackerArgs};
use super::track::{damage_json, print_tally, warn_damage};
use facetrace::eval::metrics::{jitter, nme, summarise};
use facetrace::pipeline::{Item, Pipeline, Tally};
use facetrace::shape::Shape;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    video: PathBuf,
    /// A reference track (dlib `frame,x0,y0,..` or facetrace CSV), row i = frame i. Without it
    /// only tracking rate, jitter and speed are reported.
    #[arg(long)]
    reference: Option<PathBuf>,
    /// Only the first N frames.
    #[arg(long)]
    frames: Option<usize>,
    /// Print the summary as one JSON object.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    tracker: TrackerArgs,
    #[command(flatten)]
    decoder: DecoderArgs,
}

#[derive(serde::Serialize)]
struct Summary {
    /// Every frame, decoded or not.
    frames: usize,
    tracked: usize,
    frames_damaged: usize,
    damage_spans: serde_json::Value,
    redetections: usize,
    nme_mean: Option<f32>,
    nme_median: Option<f32>,
    nme_p95: Option<f32>,
    jitter_px: Option<f32>,
    jitter_px_smoothed: Option<f32>,
    reference_jitter_px: Option<f32>,
    fps_track: f64,
    fps_decode: f64,
    ms_detect: f64,
    ms_asm: f64,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let reference = match &a.reference {
        Some(p) => Some(facetrace::io::track_csv::read_track(p)?.shapes()),
        None => None,
    };
    let mut source = a.decoder.open(&a.video)?;
    let total = a.frames.or(source.frame_count()).unwrap_or(0);
    let mut pipeline = Pipeline {
        tracker: a.tracker.tracker()?,
        fit: None,
    };
    let mut raw: Vec<Option<Shape>> = Vec::new();
    let mut smoothed: Vec<Option<Shape>> = Vec::new();
    let mut tally = Tally::default();
    let mut bar = super::progress::ProgressBar::new("tracking");
    let summary =
        facetrace::pipeline::run(source.as_mut(), &mut pipeline, a.frames, &mut |item| {
            // Row i stays frame i (the reference's layout): a damaged frame is a lost one.
            tally.add(&item);
            let (r, s) = match item {
                Item::Frame(_, r) => (r.track.raw, r.track.shape),
                Item::Damaged { .. } => (None, None),
            };
            raw.push(r);
            smoothed.push(s);
            if !a.json {
                bar.update(tally.total(), total);
            }
            true
        })?;
    if let Some(e) = &summary.error {
        eprintln!("warning: the video ended early: {e}");
    }
    if !a.json {
        warn_damage(&a.video, &summary.damage);
    }
    let errors: Vec<f32> = match &reference {
        Some(reference) => smoothed
            .iter()
            .zip(reference)
            .filter_map(|(s, r)| Some(nme(s.as_ref()?, r.as_ref()?)))
            .collect(),
        None => Vec::new(),
    };
    let s = (!errors.is_empty()).then(|| summarise(&errors));
    let n = tally.frames.max(1) as f64;
    let out = Summary {
        frames: tally.total(),
        tracked: tally.tracked,
        frames_damaged: summary.frames_damaged(),
        damage_spans: damage_json(&summary.damage),
        // The first frame's detection is not a re-detection.
        redetections: tally.detections.saturating_sub(1),
        nme_mean: s.as_ref().map(|s| s.mean),
        nme_median: s.as_ref().map(|s| s.median),
        nme_p95: s.as_ref().map(|s| s.p95),
        jitter_px: jitter(&raw),
        jitter_px_smoothed: pipeline
            .tracker_smoothing()
            .then(|| jitter(&smoothed))
            .flatten(),
        reference_jitter_px: reference
            .as_ref()
            .and_then(|r| jitter(&r[..r.len().min(tally.total())])),
        fps_track: tally.fps_track(),
        fps_decode: tally.fps(tally.times.decode_ms),
        ms_detect: tally.times.detect_ms / n,
        ms_asm: tally.times.asm_ms / n,
    };
    if a.json {
        println!("{}", serde_json::to_string(&out)?);
        return Ok(());
    }
    print_tally(&tally);
    let pct = |v: Option<f32>| v.map_or("-".to_string(), |v| format!("{:.2} %", 100.0 * v));
    let px = |v: Option<f32>| v.map_or("-".to_string(), |v| format!("{v:.2} px"));
    println!(
        "agreement with the reference: NME mean {}, median {}, 95th percentile {}",
        pct(out.nme_mean),
        pct(out.nme_median),
        pct(out.nme_p95)
    );
    println!(
        "jitter: raw {}, smoothed {}, reference {}",
        px(out.jitter_px),
        px(out.jitter_px_smoothed),
        px(out.reference_jitter_px)
    );
    Ok(())
}
