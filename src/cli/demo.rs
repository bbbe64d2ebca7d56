//! `facetrace demo`, the headless twin of the app's embedded default (and what `facetrace` runs
//! without the `gui` feature or a display): the whole method (detect, track, fit) on a
//! synthetic talking head, scored against its exact truth.

use super::args::{FitArgs, TrackerArgs};
use super::synth::SynthArgs;
use super::track::{damage_json, print_tally};
use facetrace::eval::synth::score::Scorecard;
use facetrace::eval::synth::texture::{
    FrameScore, TextureReport, TextureScore, BACKGROUND_YAW_DEG, SCORED_YAW_DEG,
};
use facetrace::eval::synth::{Synth, SynthSource};
use facetrace::pipeline::{Item, Pipeline, Tally};
use std::path::PathBuf;
use std::sync::Arc;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    clip: SynthArgs,
    /// Basis count of the 3D fit.
    #[arg(long, default_value_t = 10)]
    k: usize,
    /// The fit (its --bases: e.g. bases built from this clip's own track instead of the
    /// embedded model the head is made from; their axes may differ from the truth's by a fixed
    /// rotation, which the rotation error then includes).
    #[command(flatten)]
    fit: FitArgs,
    #[command(flatten)]
    tracker: TrackerArgs,
    /// Write every frame with its landmarks drawn (PNG) into this folder.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write the per-frame errors (and the true head angles) as CSV.
    #[arg(long)]
    errors: Option<PathBuf>,
    /// Print the scores as one JSON object instead of text.
    #[arg(long)]
    json: bool,
    /// Also gather the clip texture and score it against the true texture: its error and each
    /// turned frame's single-frame texture's, and background on the face (keeps 64 KB per frame
    /// turned 20° or more, so at most 5,000 frames).
    #[arg(long)]
    texture: bool,
    /// With --texture: write the atlases at the clip's end into this folder (clip.png, the
    /// clip texture; truth.png; error.png, its error per texel, 4 levels per grey level;
    /// weight.png, its summed weight per texel; background.png, in red the texels closer to the
    /// background than to the skin on turned frames).
    #[arg(long, requires = "texture")]
    texture_out: Option<PathBuf>,
}

/// Mean, median and 95th percentile of a set of errors that are not NME (degrees, cm).
fn spread(s: &facetrace::eval::metrics::ErrorSummary) -> serde_json::Value {
    serde_json::json!({"count": s.count, "mean": s.mean, "median": s.median, "p95": s.p95})
}

/// Resident and peak memory of this process in MB (Linux; None elsewhere).
pub fn memory_mb() -> Option<(f64, f64)> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let field = |name: &str| -> Option<f64> {
        let line = status.lines().find(|l| l.starts_with(name))?;
        let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
        Some(kb / 1024.0)
    };
    Some((field("VmRSS:")?, field("VmHWM:")?))
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let start = std::time::Instant::now();
    let synth = Arc::new(Synth::new(a.clip.options())?);
    let model = match &a.fit.model.bases {
        Some(_) => a.fit.model.load()?,
        None => synth.model.clone(),
    };
    let mut pipeline = Pipeline {
        tracker: a.tracker.tracker()?,
        fit: Some(a.fit.stage(model, a.k)?),
    };
    if let Some(d) = &a.out {
        std::fs::create_dir_all(d).map_err(|e| anyhow::anyhow!("{}: {e}", d.display()))?;
    }
    let o = &synth.options;
    if !a.json {
        println!(
            "facetrace demo: {} frames ({} x {}) of a synthetic talking head, the face away for {}; detect, track, fit with k = {}",
            o.frames,
            o.size.0,
            o.size.1,
            o.absent.as_ref().map_or("none".into(), |r| format!("frames {}..{}", r.start, r.end)),
            a.k
        );
        for e in &synth.expressions {
            println!(
                "  expression {:>10}: the bases carry {:.0} % of its intended motion",
                e.name,
                100.0 * e.carried
            );
        }
    }
    if a.texture && o.frames > 5000 {
        anyhow::bail!("--texture: at most 5,000 frames (asked for {})", o.frames);
    }
    let mut texture = a.texture.then(|| TextureScore::new(&synth)).transpose()?;
    let mut tally = Tally::default();
    let mut score = Scorecard::default();
    let (mut rms, mut render_ms, mut first_frame_s) = (Vec::new(), 0.0, None);
    let mut rss_samples = Vec::new();
    let mut bar = super::progress::ProgressBar::new("demo");
    // Per-frame rows only when asked for: a long clip would otherwise grow them in memory.
    let mut errors_csv = a.errors.as_ref().map(|_| {
        String::from(
            "frame,pitch_deg,yaw_deg,roll_deg,tracked,nme,rotation_deg,translation_cm,rms_px\n",
        )
    });
    // Through the same run as a video file (the clip renders itself as its frames are read).
    let mut source = SynthSource::new(synth.clone());
    let mut failure: Option<anyhow::Error> = None;
    let summary = facetrace::pipeline::run(&mut source, &mut pipeline, None, &mut |item| {
        tally.add(&item);
        let Item::Frame(frame, r) = item else {
            return true;
        };
        let t = frame.index;
        let truth = synth.truth(t);
        render_ms += r.times.decode_ms;
        first_frame_s.get_or_insert(start.elapsed().as_secs_f64());
        score.add(r, &truth);
        if let Some(ts) = texture.as_mut() {
            if let Err(e) = ts.add(&frame.rgb, r, &truth) {
                failure = Some(e.into());
                return false;
            }
        }
        if let Some(csv) = errors_csv.as_mut() {
            let e = score.errors.last().copied().unwrap_or_default();
            let opt = |v: Option<f32>| v.map_or(String::new(), |v| format!("{v:.4}"));
            let [pitch, yaw, roll] = truth.pose.angles_deg;
            csv.push_str(&format!(
                "{t},{pitch:.2},{yaw:.2},{roll:.2},{},{},{},{},{}\n",
                r.track.shape.is_some() as u8,
                opt(e.nme),
                opt(e.rotation_deg),
                opt(e.translation_cm),
                opt(r.fit.as_ref().map(|f| f.rms_px))
            ));
        }
        if let Some(f) = &r.fit {
            rms.push(f.rms_px);
        }
        if t % 500 == 0 {
            rss_samples.extend(memory_mb().map(|m| m.0));
        }
        if let Some(d) = &a.out {
            let mut canvas = frame.rgb;
            if let Some(s) = &r.track.shape {
                facetrace::pictures::overlay::draw_shape(&mut canvas, s, [0, 255, 0]);
            }
            let p = d.join(format!("{t:04}.png"));
            if let Err(e) = canvas.save(&p) {
                failure = Some(anyhow::anyhow!("{}: {e}", p.display()));
                return false;
            }
        }
        if !a.json {
            bar.update(t + 1, o.frames);
        }
        true
    })?;
    if let Some(e) = failure {
        return Err(e);
    }
    if let Some(e) = summary.error {
        anyhow::bail!("the synthetic clip stopped: {e}");
    }
    if let (Some(p), Some(csv)) = (&a.errors, &errors_csv) {
        std::fs::write(p, csv).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
    }
    let (nme, rot, trans) = (score.nme(), score.rotation(), score.translation());
    let mean_rms = rms.iter().sum::<f32>() / rms.len().max(1) as f32;
    let memory = memory_mb();
    if let (Some(d), Some(t)) = (&a.texture_out, &texture) {
        std::fs::create_dir_all(d).map_err(|e| anyhow::anyhow!("{}: {e}", d.display()))?;
        for (name, img) in t.pictures() {
            let p = d.join(format!("{name}.png"));
            img.save(&p)
                .map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
        }
    }
    let texture = texture.map(|t| t.report());
    if a.json {
        let j = serde_json::json!({
            "frames": o.frames,
            "tracked": tally.tracked,
            "absent": score.absent,
            "false_tracks": score.false_tracks(),
            "missed": score.missed(),
            "reacquired_after": score.reacquired_after,
            "frames_damaged": summary.frames_damaged(),
            "damage_spans": damage_json(&summary.damage),
            "nme": nme,
            "rotation_deg": spread(&rot),
            "translation_cm": spread(&trans),
            "rms_px_mean": mean_rms,
            "render_ms_per_frame": render_ms / o.frames.max(1) as f64,
            "first_frame_s": first_frame_s,
            "rss_mb_samples": rss_samples,
            "peak_rss_mb": memory.map(|m| m.1),
            "texture": texture.as_ref().map(texture_json),
        });
        println!("{j}");
        return Ok(());
    }
    print_tally(&tally);
    println!(
        "landmarks against the truth: NME mean {:.2} %, median {:.2} %, p95 {:.2} %, failures (> 8 %) {:.1} %",
        100.0 * nme.mean,
        100.0 * nme.median,
        100.0 * nme.p95,
        100.0 * nme.failure_rate
    );
    println!(
        "head pose against the truth: rotation error mean {:.2}°, median {:.2}°, p95 {:.2}°; translation error mean {:.2} cm",
        rot.mean, rot.median, rot.p95, trans.mean
    );
    println!(
        "frames without a face: {} of {} reported lost; face missed on {} frames where it was; re-acquired {} after it returned",
        score.absent - score.false_tracks(),
        score.absent,
        score.missed(),
        score
            .reacquired_after
            .iter()
            .map(|d| d.map_or("never".to_string(), |d| format!("{d} frame(s)")))
            .collect::<Vec<_>>()
            .join(", ")
    );
    println!(
        "3D fit: mean RMS reprojection error {mean_rms:.2} px over {} frames; rendering {:.2} ms per frame; first frame after {:.2} s",
        rms.len(),
        render_ms / o.frames.max(1) as f64,
        first_frame_s.unwrap_or(0.0)
    );
    if let Some((rss, peak)) = memory {
        println!("memory: resident {rss:.0} MB, peak {peak:.0} MB");
    }
    if let Some(t) = &texture {
        print_texture(t);
    }
    Ok(())
}

fn texture_json(t: &TextureReport) -> serde_json::Value {
    let single: Vec<f32> = t.frames.iter().map(|f| f.single_mae).collect();
    serde_json::json!({
        "texels": t.texels,
        "clip_mae": t.clip_mae,
        "frames_scored": t.frames.len(),
        "single_mae_min": single.iter().copied().reduce(f32::min),
        "single_mae_mean": single.iter().sum::<f32>() / single.len().max(1) as f32,
        "worst_ratio": t.worst_ratio(),
        "background_texels": t.frames.iter().map(|f| f.background_texels).sum::<usize>(),
    })
}

/// The clip texture's error against the truth beside the single-frame texture's, by |yaw|.
fn print_texture(t: &TextureReport) {
    println!(
        "clip texture against the true texture ({} texels of the face): MAE {:.2} grey levels",
        t.texels, t.clip_mae
    );
    let edges = [SCORED_YAW_DEG, 25.0, BACKGROUND_YAW_DEG, 35.0, 90.0];
    for w in edges.windows(2) {
        let f: Vec<&FrameScore> = t
            .frames
            .iter()
            .filter(|f| (w[0]..w[1]).contains(&f.yaw_deg.abs()))
            .collect();
        if f.is_empty() {
            continue;
        }
        let maes: Vec<f32> = f.iter().map(|f| f.single_mae).collect();
        let min = maes.iter().copied().fold(f32::INFINITY, f32::min);
        println!(
            "  |yaw| {:>2.0}-{:<2.0}°: {:>3} frames, single-frame texture MAE mean {:.2}, min {:.2}; clip / single at most {:.2}; texels closer to the background than to the skin {}",
            w[0],
            w[1].min(90.0),
            f.len(),
            maes.iter().sum::<f32>() / f.len() as f32,
            min,
            t.clip_mae / min.max(1e-6),
            f.iter().map(|f| f.background_texels).sum::<usize>()
        );
    }
    if let Some(r) = t.worst_ratio() {
        println!("  worst clip / single-frame error ratio at |yaw| ≥ {SCORED_YAW_DEG:.0}°: {r:.2} (target ≤ 0.5)");
    }
}
