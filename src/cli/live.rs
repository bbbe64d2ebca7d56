//! `track --camera [N]` (a live camera, or `synthetic`: the stand-in camera) and `cameras`.

use facetrace::io::record::Recorder;
use facetrace::io::track_csv::{FitColumns, TrackWriter};
use facetrace::io::video::camera::{self, CameraMode, PixelFormat};
use facetrace::io::video::live::{Capture, LiveSource};
use facetrace::pipeline::{self, Pipeline};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

/// Which camera `--camera` names.
#[derive(Clone, Debug)]
pub enum CameraArg {
    /// Its number in `facetrace cameras`.
    Device(usize),
    /// The synthetic stand-in: a talking head delivered in real time (640 x 480, 30 fps, one
    /// frame in 50 late).
    Synthetic,
}

impl std::str::FromStr for CameraArg {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "synthetic" => Ok(CameraArg::Synthetic),
            n => n.parse().map(CameraArg::Device).map_err(|_| {
                format!("`{n}`: a camera number (`facetrace cameras` lists them) or `synthetic`")
            }),
        }
    }
}

impl CameraArg {
    /// Opens the camera (the stand-in renders its frames first).
    pub fn open(&self, mode: Option<CameraMode>) -> anyhow::Result<Box<dyn LiveSource>> {
        Ok(match self {
            CameraArg::Device(n) => camera::open(*n, mode)?,
            CameraArg::Synthetic => {
                let mut o = facetrace::eval::synth::live::LiveOptions::default();
                if let Some(m) = mode {
                    (o.clip.size, o.clip.fps) = ((m.width, m.height), m.fps as f64);
                }
                Box::new(facetrace::eval::synth::live::SynthLive::new(o)?)
            }
        })
    }
}

/// `WxH@FPS[:FORMAT]`, e.g. `640x480@30:mjpeg`.
pub fn parse_mode(s: &str) -> Result<CameraMode, String> {
    let bad =
        || format!("`{s}`: a camera mode is WxH@FPS or WxH@FPS:FORMAT, e.g. 640x480@30:mjpeg");
    let (size, rest) = s.split_once('@').ok_or_else(bad)?;
    let (w, h) = size.split_once('x').ok_or_else(bad)?;
    let (fps, format) = match rest.split_once(':') {
        Some((f, fmt)) => (f, Some(fmt)),
        None => (rest, None),
    };
    let format = match format.map(str::to_ascii_lowercase).as_deref() {
        None | Some("mjpeg") => PixelFormat::Mjpeg,
        Some("yuyv") => PixelFormat::Yuyv,
        Some("nv12") => PixelFormat::Nv12,
        Some("gray") => PixelFormat::Gray,
        Some("rgb") => PixelFormat::Rgb,
        Some("bgr") => PixelFormat::Bgr,
        Some(other) => {
            return Err(format!(
                "`{other}`: the formats are mjpeg, yuyv, nv12, gray, rgb, bgr"
            ))
        }
    };
    Ok(CameraMode {
        width: w.parse().map_err(|_| bad())?,
        height: h.parse().map_err(|_| bad())?,
        fps: fps.parse().map_err(|_| bad())?,
        format,
    })
}

/// Set by Ctrl-C: the live run stops and writes out what it has.
static STOP: AtomicBool = AtomicBool::new(false);

#[cfg(unix)]
extern "C" fn on_interrupt(_: libc::c_int) {
    STOP.store(true, Ordering::Relaxed);
}

/// Ctrl-C ends a live run cleanly (the CSV and the recording are written out).
fn stop_on_interrupt() {
    #[cfg(unix)]
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(
            libc::SIGINT,
            on_interrupt as extern "C" fn(libc::c_int) as libc::sighandler_t,
        );
    }
}

/// What `track --camera` was asked.
pub struct LiveArgs {
    pub camera: CameraArg,
    pub mode: Option<CameraMode>,
    pub out: PathBuf,
    pub record: Option<PathBuf>,
    pub seconds: Option<f64>,
    pub k: Option<usize>,
    pub json: bool,
}

/// Tracks a camera until `--seconds`, Ctrl-C or the camera's end, writing the track (and the
/// recording) as it goes; prints the frames dropped and the latency.
pub fn track(a: LiveArgs, mut pipeline: Pipeline) -> anyhow::Result<()> {
    if let Some(s) = a.seconds.filter(|s| !(s.is_finite() && *s > 0.0)) {
        anyhow::bail!("--seconds {s}: must be a positive number");
    }
    let source = a.camera.open(a.mode)?;
    let info = source.info().clone();
    let file =
        std::fs::File::create(&a.out).map_err(|e| anyhow::anyhow!("{}: {e}", a.out.display()))?;
    let mut writer = TrackWriter::new(std::io::BufWriter::new(file), a.k)?;
    let mut recorder = match &a.record {
        Some(p) => Some(Recorder::start(p, info.width, info.height, info.fps, a.k)?),
        None => None,
    };
    if !a.json {
        eprintln!(
            "live: {} x {} at {} fps ({}) from {}; Ctrl-C stops",
            info.width, info.height, info.fps, info.format, info.name
        );
    }
    stop_on_interrupt();
    let capture = Capture::start(source)?;
    let started = Instant::now();
    let mut last_report = Instant::now();
    let mut tracked_faces = 0;
    let mut failure: Option<anyhow::Error> = None;
    let summary = pipeline::run_live(&capture, &mut pipeline, &mut |item| {
        let r = item.result;
        tracked_faces += r.track.shape.is_some() as usize;
        let fit = r.fit.as_ref().map(FitColumns::from);
        if let Err(e) = writer.write(
            r.index,
            r.timestamp_s,
            r.track.shape.as_ref(),
            r.track.confidence,
            fit.as_ref(),
        ) {
            failure = Some(anyhow::anyhow!("{}: {e}", a.out.display()));
            return false;
        }
        if let Some(rec) = recorder.as_mut() {
            if !rec.add(Arc::new(item.frame.rgb), r) {
                return false;
            }
        }
        if !a.json && last_report.elapsed().as_secs_f64() >= 1.0 {
            last_report = Instant::now();
            eprint!(
                "\rlive: {:.0} s, {} frames tracked, {} dropped   ",
                r.timestamp_s, item.counts.delivered, item.counts.dropped
            );
        }
        !STOP.load(Ordering::Relaxed) && a.seconds.is_none_or(|s| r.timestamp_s < s)
    });
    drop(capture);
    let wall_s = started.elapsed().as_secs_f64();
    writer.finish()?;
    let recorded = recorder.map(Recorder::finish).transpose()?;
    if let Some(e) = failure {
        return Err(e);
    }
    let l = &summary.latency;
    let span = summary.last_timestamp_s.max(1e-9);
    let memory = super::demo::memory_mb();
    if a.json {
        let j = serde_json::json!({
            "camera": info.name,
            "size": [info.width, info.height],
            "frames_delivered": summary.counts.delivered,
            "frames_tracked": summary.tracked,
            "frames_dropped": summary.counts.dropped,
            "frames_with_face": tracked_faces,
            "seconds": span,
            "camera_fps": summary.counts.delivered as f64 / span,
            "tracking_fps": summary.tracked as f64 / wall_s,
            "latency_ms": {
                "mean": l.mean_ms(), "p50": l.quantile_ms(0.5), "p95": l.quantile_ms(0.95),
                "p99": l.quantile_ms(0.99), "max": l.max_ms(),
            },
            "frame_interval_ms": 1e3 / info.fps,
            "peak_rss_mb": memory.map(|m| m.1),
            "recorded": recorded.as_ref().map(|r| r.frames),
            "error": summary.error,
        });
        println!("{j}");
    } else {
        eprintln!();
        println!(
            "{} frames from the camera in {span:.1} s ({:.1} fps): {} tracked ({tracked_faces} \
             with a face), {} dropped while tracking was busy",
            summary.counts.delivered,
            summary.counts.delivered as f64 / span,
            summary.tracked,
            summary.counts.dropped
        );
        println!(
            "latency, arrival to tracked and fitted: mean {:.1} ms, p95 {:.1} ms, max {:.1} ms \
             (a frame interval is {:.1} ms)",
            l.mean_ms(),
            l.quantile_ms(0.95),
            l.max_ms(),
            1e3 / info.fps
        );
        println!("wrote {}", a.out.display());
        if let Some(r) = &recorded {
            println!(
                "recorded {} frames to {} and {}",
                r.frames,
                r.mp4.display(),
                r.csv.display()
            );
        }
    }
    if let Some(e) = summary.error {
        anyhow::bail!("the camera stopped after {} frames: {e}", summary.tracked);
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct CamerasArgs {
    /// Print the list as JSON.
    #[arg(long)]
    json: bool,
}

/// `facetrace cameras`: each camera with its modes.
pub fn cameras(a: CamerasArgs) -> anyhow::Result<()> {
    let list = camera::list()?;
    if a.json {
        let j: Vec<serde_json::Value> = list
            .iter()
            .map(|d| {
                serde_json::json!({
                    "index": d.index,
                    "name": d.name,
                    "description": d.description,
                    "modes": d.modes.iter().map(|m| m.to_string()).collect::<Vec<_>>(),
                    "modes_error": d.modes_error,
                })
            })
            .collect();
        println!("{}", serde_json::Value::from(j));
        return Ok(());
    }
    if list.is_empty() {
        anyhow::bail!("{}", camera::not_found(0, 0));
    }
    for d in &list {
        println!("{}: {} ({})", d.index, d.name, d.description);
        if let Some(e) = &d.modes_error {
            println!("   modes unknown: {e}");
        }
        for m in &d.modes {
            println!("   {m}");
        }
    }
    Ok(())
}
