//! `facetrace track`: the landmarks (and with --k the 3D fit) of every frame of a video, as CSV.

use super::args::{DecoderArgs, FitArgs, TrackerArgs};
use facetrace::io::track_csv::{FitColumns, TrackWriter};
use facetrace::io::video::Damage;
use facetrace::pipeline::{Item, Pipeline, Tally};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// The video (MP4/H.264, GIF, Y4M, a folder of images; anything FFmpeg reads in an
    /// `ffmpeg` build).
    #[arg(required_unless_present = "camera", conflicts_with = "camera")]
    video: Option<PathBuf>,
    /// Track a live camera instead: its number in `facetrace cameras` (default 0), or
    /// `synthetic`, a stand-in camera (a synthetic talking head delivered in real time).
    #[arg(long, num_args = 0..=1, default_missing_value = "0", value_name = "N")]
    camera: Option<super::live::CameraArg>,
    /// With --camera: the mode, WxH@FPS[:FORMAT] (e.g. 640x480@30:yuyv; default: the one
    /// closest to 640 x 480 at 30 fps).
    #[arg(long, requires = "camera", value_parser = super::live::parse_mode)]
    camera_mode: Option<facetrace::io::video::camera::CameraMode>,
    /// With --camera: also record the frames tracked to this MP4, their track beside it
    /// (clip.mp4, clip.csv), to replay later like any file.
    #[arg(long, requires = "camera")]
    record: Option<PathBuf>,
    /// With --camera: stop after this many seconds (default: at Ctrl-C).
    #[arg(long, requires = "camera")]
    seconds: Option<f64>,
    /// The per-frame CSV to write.
    #[arg(long)]
    out: PathBuf,
    /// Also write one 300-W .pts per tracked frame into this folder.
    #[arg(long)]
    pts_dir: Option<PathBuf>,
    /// Fit the 3D face with the first K bases and add the pose, 3D and coefficient columns.
    #[arg(long)]
    k: Option<usize>,
    #[command(flatten)]
    fit: FitArgs,
    /// Only the first N frames.
    #[arg(long)]
    frames: Option<usize>,
    /// Stop at the first frame that cannot be decoded (exit 1), instead of writing its row with
    /// `success = 0` and the reason, and going on.
    #[arg(long)]
    strict: bool,
    /// Print the summary as one JSON object.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    tracker: TrackerArgs,
    #[command(flatten)]
    decoder: DecoderArgs,
}

/// Prints a run's counts and per-stage times.
pub fn print_tally(tally: &Tally) {
    let t = &tally.times;
    let damaged = match tally.damaged {
        0 => String::new(),
        n => format!(" ({n} could not be decoded)"),
    };
    println!(
        "frames {}{damaged}  tracked {} ({:.1} %)  detections {} (first frame and re-detections)",
        tally.total(),
        tally.tracked,
        100.0 * tally.tracked as f64 / tally.total().max(1) as f64,
        tally.detections
    );
    let n = tally.frames.max(1) as f64;
    let decode = if t.decode_ms > 0.0 {
        format!(", decode {:.0} fps", tally.fps(t.decode_ms))
    } else {
        String::new()
    };
    println!(
        "per frame: decode {:.2} ms, detect {:.2} ms, asm {:.2} ms, fit {:.3} ms; tracking (detect + asm) {:.0} fps{decode}",
        t.decode_ms / n,
        t.detect_ms / n,
        t.asm_ms / n,
        t.fit_ms / n,
        tally.fps_track(),
    );
    if tally.fit_failures > 0 {
        println!(
            "3D fit failed on {} frames (previous pose kept)",
            tally.fit_failures
        );
    }
}

/// The damaged spans of a run for a JSON summary: first and last frame (inclusive), and why.
pub fn damage_json(spans: &[Damage]) -> serde_json::Value {
    spans
        .iter()
        .map(|d| {
            serde_json::json!({
                "first": d.frames.start,
                "last": d.frames.end - 1,
                "reason": d.reason,
            })
        })
        .collect()
}

/// Tells of the damaged spans on stderr, the first few in full.
pub fn warn_damage(video: &std::path::Path, spans: &[Damage]) {
    const SHOWN: usize = 10;
    for d in spans.iter().take(SHOWN) {
        eprintln!("damaged: {}: {d}", video.display());
    }
    if spans.len() > SHOWN {
        eprintln!("damaged: ... and {} more spans", spans.len() - SHOWN);
    }
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let fit = match a.k {
        Some(k) => Some(a.fit.stage(a.fit.model.load()?, k)?),
        None => None,
    };
    let mut pipeline = Pipeline {
        tracker: a.tracker.tracker()?,
        fit,
    };
    let video = match (a.video.clone(), a.camera.clone()) {
        (Some(v), _) => v,
        (None, Some(camera)) => {
            let live = super::live::LiveArgs {
                camera,
                mode: a.camera_mode,
                out: a.out,
                record: a.record,
                seconds: a.seconds,
                k: a.k,
                json: a.json,
            };
            return super::live::track(live, pipeline);
        }
        (None, None) => anyhow::bail!("a video or --camera is needed"),
    };
    let mut source = a.decoder.open(&video)?;
    let total = a.frames.or(source.frame_count()).unwrap_or(0);
    if let Some(d) = &a.pts_dir {
        std::fs::create_dir_all(d).map_err(|e| anyhow::anyhow!("{}: {e}", d.display()))?;
    }
    let file =
        std::fs::File::create(&a.out).map_err(|e| anyhow::anyhow!("{}: {e}", a.out.display()))?;
    let mut writer = TrackWriter::with_reason(std::io::BufWriter::new(file), a.k)?;
    let mut tally = Tally::default();
    let mut bar = super::progress::ProgressBar::new("tracking");
    let mut failure: Option<anyhow::Error> = None;
    let summary =
        facetrace::pipeline::run(source.as_mut(), &mut pipeline, a.frames, &mut |item| {
            // --strict: the run stops at the damage, which is the error.
            if a.strict && matches!(item, Item::Damaged { .. }) {
                return false;
            }
            tally.add(&item);
            let written = match item {
                Item::Frame(_, r) => {
                    let fit = r.fit.as_ref().map(FitColumns::from);
                    writer
                        .write(
                            r.index,
                            r.timestamp_s,
                            r.track.shape.as_ref(),
                            r.track.confidence,
                            fit.as_ref(),
                        )
                        .map_err(|e| anyhow::anyhow!("{}: {e}", a.out.display()))
                        .and_then(|_| match (&a.pts_dir, &r.track.shape) {
                            (Some(d), Some(s)) => {
                                let p = d.join(format!("{:06}.pts", r.index));
                                facetrace::shape::write_pts(&p, s)?;
                                Ok(())
                            }
                            _ => Ok(()),
                        })
                }
                Item::Damaged {
                    index,
                    timestamp_s,
                    reason,
                } => writer
                    .write_damaged(index, timestamp_s, reason)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", a.out.display())),
            };
            if !a.json {
                bar.update(tally.total(), total);
            }
            match written {
                Ok(()) => true,
                Err(e) => {
                    failure = Some(e);
                    false
                }
            }
        })?;
    writer.finish()?;
    if let Some(e) = failure {
        return Err(e);
    }
    if a.strict {
        if let Some(d) = summary.damage.first() {
            anyhow::bail!(
                "stopped after {} frames: {}: {d}",
                summary.frames,
                video.display()
            );
        }
    }
    if a.json {
        let j = serde_json::json!({
            "frames": tally.total(),
            "tracked": tally.tracked,
            "detections": tally.detections,
            "frames_damaged": summary.frames_damaged(),
            "damage_spans": damage_json(&summary.damage),
            "fps_track": tally.fps_track(),
            "error": summary.error,
        });
        println!("{j}");
    } else {
        if tally.total() > 0 && total > 0 && tally.total() < total {
            eprintln!();
        }
        print_tally(&tally);
        warn_damage(&video, &summary.damage);
        println!("wrote {}", a.out.display());
    }
    if let Some(e) = summary.error {
        anyhow::bail!("stopped after {} frames: {e}", tally.total());
    }
    Ok(())
}
