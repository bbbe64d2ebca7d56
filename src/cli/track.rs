use facetrace::face3d::FaceModel3d;
use facetrace::fit::FitOptions;
use facetrace::io::track_csv::{FitColumns, TrackWriter};
use facetrace::io::video::Damage;
use facetrace::landmarks::asm::AsmModel;
use facetrace::landmarks::track::{OneEuroParams, Tracker, TrackerOptions};
use facetrace::pipeline::{FitStage, FrameResult, Item, Pipeline, Times};
use std::path::PathBuf;

/// How to track, shared by `track`, `eval-track` and `rms-vs-k`.
#[derive(clap::Args, Clone)]
pub struct TrackerArgs {
    /// `default`: the regression cascade restarted from the previous frame, smoothed;
    /// `paper`: the paper's profile search from the previous frame's shape, unsmoothed.
    #[arg(long, default_value = "default")]
    pub mode: TrackMode,
    /// Turn the One-Euro smoothing off (default mode only).
    #[arg(long)]
    pub no_smooth: bool,
    /// One-Euro smoothing: the cutoff at rest, Hz.
    #[arg(long, default_value_t = OneEuroParams::default().min_cutoff)]
    pub smooth_cutoff: f32,
    /// One-Euro smoothing: how fast the cutoff rises with speed, per px/s.
    #[arg(long, default_value_t = OneEuroParams::default().beta)]
    pub smooth_beta: f32,
    /// Check the track with the face detector every N frames.
    #[arg(long, default_value_t = 5)]
    pub verify_every: usize,
    /// An ASM model file (default: the embedded one).
    #[arg(long)]
    pub asm_model: Option<PathBuf>,
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum TrackMode {
    Default,
    Paper,
}

impl TrackerArgs {
    pub fn tracker(&self) -> anyhow::Result<Tracker> {
        let model = match &self.asm_model {
            Some(p) => AsmModel::load(p)?,
            None => AsmModel::default_model(),
        };
        let mut opts = match self.mode {
            TrackMode::Default => TrackerOptions::default(),
            TrackMode::Paper => TrackerOptions::paper(),
        };
        if self.no_smooth {
            opts.smoothing = None;
        } else if let Some(p) = opts.smoothing.as_mut() {
            p.min_cutoff = self.smooth_cutoff;
            p.beta = self.smooth_beta;
        }
        opts.verify_every = self.verify_every.max(1);
        Ok(Tracker::new(model, opts))
    }
}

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
    /// The 3D model (default: the embedded one).
    #[arg(long)]
    bases: Option<PathBuf>,
    /// Tikhonov weight of the coefficient prior (0: the paper's unregularised fit).
    #[arg(long, default_value_t = 0.0)]
    lambda: f32,
    /// Focal length in pixels (default: a 60° horizontal field of view).
    #[arg(long)]
    focal: Option<f32>,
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
    decoder: super::DecoderArgs,
}

/// Sums of per-stage times and counts over a run.
#[derive(Default)]
pub struct Tally {
    /// Frames decoded (the per-frame times are over these).
    pub frames: usize,
    /// Frames that could not be decoded.
    pub damaged: usize,
    pub tracked: usize,
    pub detections: usize,
    pub fit_failures: usize,
    pub times: Times,
}

impl Tally {
    pub fn add(&mut self, r: &FrameResult) {
        self.frames += 1;
        self.tracked += r.track.shape.is_some() as usize;
        self.detections += r.track.detected as usize;
        self.fit_failures += r.fit_error.is_some() as usize;
        self.times.decode_ms += r.times.decode_ms;
        self.times.detect_ms += r.times.detect_ms;
        self.times.asm_ms += r.times.asm_ms;
        self.times.fit_ms += r.times.fit_ms;
    }

    /// Every frame of the run, decoded or not.
    pub fn total(&self) -> usize {
        self.frames + self.damaged
    }

    /// Frames per second of a stage that took `ms` in all.
    pub fn fps(&self, ms: f64) -> f64 {
        self.frames as f64 / (ms / 1e3).max(1e-9)
    }

    pub fn print(&self) {
        let t = &self.times;
        let damaged = match self.damaged {
            0 => String::new(),
            n => format!(" ({n} could not be decoded)"),
        };
        println!(
            "frames {}{damaged}  tracked {} ({:.1} %)  detections {} (first frame and re-detections)",
            self.total(),
            self.tracked,
            100.0 * self.tracked as f64 / self.total().max(1) as f64,
            self.detections
        );
        let n = self.frames.max(1) as f64;
        let decode = if t.decode_ms > 0.0 {
            format!(", decode {:.0} fps", self.fps(t.decode_ms))
        } else {
            String::new()
        };
        println!(
            "per frame: decode {:.2} ms, detect {:.2} ms, asm {:.2} ms, fit {:.3} ms; tracking (detect + asm) {:.0} fps{decode}",
            t.decode_ms / n,
            t.detect_ms / n,
            t.asm_ms / n,
            t.fit_ms / n,
            self.fps(t.detect_ms + t.asm_ms),
        );
        if self.fit_failures > 0 {
            println!(
                "3D fit failed on {} frames (previous pose kept)",
                self.fit_failures
            );
        }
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
        Some(k) => {
            let model = match &a.bases {
                Some(p) => FaceModel3d::load(p)?,
                None => facetrace::face3d::default_model(),
            };
            if k > model.num_bases() {
                anyhow::bail!("--k {k}: the model has only {} bases", model.num_bases());
            }
            let options = FitOptions {
                lambda: a.lambda,
                ..FitOptions::default()
            };
            Some(FitStage::new(model, k, options, a.focal))
        }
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
    let mut bar = super::progress::Progress::new("tracking");
    let mut failure: Option<anyhow::Error> = None;
    let summary =
        facetrace::pipeline::run(source.as_mut(), &mut pipeline, a.frames, &mut |item| {
            let written = match item {
                Item::Frame(_, r) => {
                    tally.add(r);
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
                // --strict: the run stops here and the damage is the error.
                Item::Damaged { .. } if a.strict => return false,
                Item::Damaged {
                    index,
                    timestamp_s,
                    reason,
                } => {
                    tally.damaged += 1;
                    writer
                        .write_damaged(index, timestamp_s, reason)
                        .map_err(|e| anyhow::anyhow!("{}: {e}", a.out.display()))
                }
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
            "fps_track": tally.fps(tally.times.detect_ms + tally.times.asm_ms),
            "error": summary.error,
        });
        println!("{j}");
    } else {
        if tally.total() > 0 && total > 0 && tally.total() < total {
            eprintln!();
        }
        tally.print();
        warn_damage(&video, &summary.damage);
        println!("wrote {}", a.out.display());
    }
    if let Some(e) = summary.error {
        anyhow::bail!("stopped after {} frames: {e}", tally.total());
    }
    Ok(())
}
