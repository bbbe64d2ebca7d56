//! `facetrace rms-vs-k`: the paper's figure 7. Each frame of a 2D track is fitted with the first
//! k bases for several k; per-frame RMS reprojection error as CSV and PNG (time on x, one curve
//! per k), the mean per k, and a held-out error: the fit on 58 points, the error on the 10 left
//! out ([`facetrace::eval::metrics::HELDOUT_POINTS`]), which tells a better face from mere overfitting.

use super::args::{FitContour, ModelArgs, TrackerArgs};
use anyhow::{bail, Context};
use facetrace::bases::Recipe;
use facetrace::camera::Camera;
use facetrace::face3d::FaceModel3d;
use facetrace::fit::{self, FitOptions, SequenceFit};
use facetrace::io::track_csv::{read_frame_track, FrameTrack};
use facetrace::pictures::chart::{LinePlot, Series};
use facetrace::pipeline::Item;
use facetrace::shape::Shape;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct Args {
    /// A video to track first (with the tracker options below); its frame size sets the camera.
    #[arg(required_unless_present = "track", conflicts_with = "track")]
    pub video: Option<PathBuf>,
    /// A 2D track CSV instead of a video: dlib's `frame,x0,y0,...,x67,y67` or facetrace's
    /// `frame,timestamp,success,confidence,x_0..x_67,y_0..y_67`.
    #[arg(long)]
    pub track: Option<PathBuf>,
    #[command(flatten)]
    pub tracker: TrackerArgs,
    /// Numbers of bases to compare.
    #[arg(long, value_delimiter = ',', default_value = "0,5,10,15,20")]
    pub k: Vec<usize>,
    /// Only the first N frames.
    #[arg(long)]
    pub frames: Option<usize>,
    /// Tikhonov weights λ (px²), comma-separated; 0 is the paper's fit.
    #[arg(long, value_delimiter = ',', default_value = "0")]
    pub lambda: Vec<f32>,
    /// The jaw contour's points: `fixed` (the paper's fit, and this figure's) or `silhouette`
    /// (those the head turns away are left out of the fit, as `track` does by default). Fixed by
    /// default here: bases factorised from a track learn its contour's slide as a deformation,
    /// and two of the held-out points are on the contour.
    #[arg(long, value_enum, default_value = "fixed")]
    pub fit_contour: FitContour,
    #[command(flatten)]
    pub model: ModelArgs,
    /// Factorise the model (NRSfM by --train-method, max k bases) from this 2D track instead
    /// (same layouts as --track); pick frames the evaluation does not use with --train-frames.
    #[arg(long)]
    pub train_track: Option<PathBuf>,
    /// Frame range `A:B` (0-based, B exclusive) of --train-track.
    #[arg(long)]
    pub train_frames: Option<String>,
    /// The factorisation of --train-track: `robust` or `paper`.
    #[arg(long, default_value = "robust")]
    pub train_method: facetrace::bases::Method,
    /// Factorise --train-track under weak perspective, as the paper does, instead of
    /// correcting it for perspective with this command's camera (`bases::Options::camera`).
    #[arg(long)]
    pub weak_nrsfm: bool,
    /// Add every --train-track shape's mirror image before factorising (see build-bases
    /// --mirror).
    #[arg(long)]
    pub train_mirror: bool,
    /// Factorise the model from the 300-W `.pts` files under these folders instead (still
    /// faces of many people, like the paper's training set).
    #[arg(long, num_args = 1..)]
    pub train_pts: Vec<PathBuf>,
    /// Use a PCA model of ICT 3D faces (from --ict) instead of the embedded default model.
    #[arg(long)]
    pub ict_pca: bool,
    /// The ICT-68 landmarks for --ict-pca.
    #[arg(long, default_value = "../shared/data/ict68/ict68.json")]
    pub ict: PathBuf,
    /// Focal length in pixels (default: a 60° horizontal field of view).
    #[arg(long)]
    pub focal: Option<f32>,
    /// Frame width in pixels (sets the principal point and the default focal length).
    #[arg(long)]
    pub width: Option<u32>,
    /// Frame height in pixels.
    #[arg(long)]
    pub height: Option<u32>,
    /// Frame rate for the time axis when the track has no timestamps.
    #[arg(long, default_value_t = 25.0)]
    pub fps: f64,
    /// Per-frame RMS per k (and λ) as CSV.
    #[arg(long)]
    pub out_csv: Option<PathBuf>,
    /// The figure: RMS over time, one curve per k (the first λ).
    #[arg(long)]
    pub out_png: Option<PathBuf>,
    /// Print `{k, rms_mean, heldout_rms_mean, ms_per_frame, ...}` as JSON instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// One (k, λ) run.
struct Run {
    k: usize,
    lambda: f32,
    all: SequenceFit,
    heldout: SequenceFit,
    heldout_rms: Vec<Option<f32>>,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let (ks, lambdas) = (&args.k, &args.lambda);
    let (mut track, source, size) = match (&args.video, &args.track) {
        (Some(v), _) => {
            let (track, size) = track_video(v, &args.tracker, args.frames)?;
            (track, v.clone(), Some(size))
        }
        (None, Some(t)) => (read_frame_track(t, args.fps)?, t.clone(), None),
        (None, None) => bail!("give a VIDEO or --track CSV"),
    };
    if let Some(n) = args.frames {
        track.truncate(n);
    }
    let (Some(w), Some(h)) = (
        args.width.or(size.map(|s| s.0)),
        args.height.or(size.map(|s| s.1)),
    ) else {
        bail!("give the track's frame size with --width and --height (the principal point is its centre)");
    };
    let camera = match args.focal {
        Some(f) => Camera::with_focal(f, w, h),
        None => Camera::from_frame_size(w, h),
    };
    let m = ks.iter().copied().max().unwrap_or(0);
    let model = load_model(&args, m, &camera)?;
    let runs = fit_all(
        &model,
        &camera,
        &track.shapes,
        ks,
        lambdas,
        args.fit_contour,
    )?;
    if let Some(path) = &args.out_csv {
        std::fs::write(path, csv(&track, &runs, lambdas.len() > 1))
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = &args.out_png {
        figure(&track, &runs, lambdas[0]).save_png(path)?;
    }
    let mean = |v: &mut dyn Iterator<Item = f32>| {
        let (s, n) = v.fold((0.0f64, 0usize), |(s, n), x| (s + x as f64, n + 1));
        s / n.max(1) as f64
    };
    let rms_mean: Vec<f64> = runs
        .iter()
        .map(|r| mean(&mut r.all.frames.iter().flatten().map(|f| f.rms_px)))
        .collect();
    let heldout_mean: Vec<f64> = runs
        .iter()
        .map(|r| mean(&mut r.heldout_rms.iter().flatten().copied()))
        .collect();
    let ms: Vec<f64> = runs
        .iter()
        .map(|r| mean(&mut r.all.frames.iter().flatten().map(|f| f.micros)) / 1000.0)
        .collect();
    let present = track.shapes.iter().filter(|s| s.is_some()).count();
    if args.json {
        let out = serde_json::json!({
            "k": runs.iter().map(|r| r.k).collect::<Vec<_>>(),
            "lambda": runs.iter().map(|r| r.lambda).collect::<Vec<_>>(),
            "rms_mean": rms_mean,
            "heldout_rms_mean": heldout_mean,
            "ms_per_frame": ms,
            "failed": runs.iter().map(|r| r.all.failures.len()).collect::<Vec<_>>(),
            "frames": track.shapes.len(),
            "frames_with_shape": present,
            "heldout_points": facetrace::eval::metrics::HELDOUT_POINTS,
            "model": model.provenance,
            "camera": camera,
        });
        println!("{out}");
        return Ok(());
    }
    println!(
        "track: {} ({} frames, {present} with a shape)",
        source.display(),
        track.shapes.len()
    );
    println!("model: {}", model.provenance);
    println!(
        "camera: f = {:.1} px ({:.1}° horizontal), principal point ({:.1}, {:.1})",
        camera.fx,
        camera.hfov_deg(w),
        camera.cx,
        camera.cy
    );
    println!(
        "held-out points (fit on the other 58): {:?}",
        facetrace::eval::metrics::HELDOUT_POINTS
    );
    println!(
        "{:>4} {:>7} | {:>8} {:>12} {:>9} {:>6} {:>6}",
        "k", "λ", "RMS px", "held-out px", "ms/frame", "conv%", "fail"
    );
    for (i, r) in runs.iter().enumerate() {
        let fits: Vec<_> = r.all.frames.iter().flatten().collect();
        let conv =
            100.0 * fits.iter().filter(|f| f.converged).count() as f64 / fits.len().max(1) as f64;
        println!(
            "{:>4} {:>7.2} | {:>8.3} {:>12.3} {:>9.4} {:>6.1} {:>6}",
            r.k,
            r.lambda,
            rms_mean[i],
            heldout_mean[i],
            ms[i],
            conv,
            r.all.failures.len() + r.heldout.failures.len()
        );
    }
    Ok(())
}

/// The model to fit with: a face3d file, an NRSfM factorisation of a training track or of 300-W
/// `.pts` files, a PCA model of ICT faces, else the embedded default model.
fn load_model(args: &Args, m: usize, camera: &Camera) -> anyhow::Result<FaceModel3d> {
    if args.model.bases.is_some() {
        return Ok(args.model.load()?);
    }
    if let Some(p) = &args.train_track {
        let mut shapes = read_frame_track(p, args.fps)?.shapes;
        let mut what = p.display().to_string();
        if let Some(range) = &args.train_frames {
            let (a, b) = range
                .split_once(':')
                .and_then(|(a, b)| Some((a.parse::<usize>().ok()?, b.parse::<usize>().ok()?)))
                .with_context(|| format!("--train-frames {range:?}: expected A:B"))?;
            let b = b.min(shapes.len());
            if a >= b {
                bail!(
                    "--train-frames {range:?}: empty range for a {}-frame track",
                    shapes.len()
                );
            }
            shapes = shapes[a..b].to_vec();
            what = format!("{what} frames {a}..{b}");
        }
        let camera = (!args.weak_nrsfm).then_some(*camera);
        let recipe = Recipe {
            method: args.train_method,
            mirror: args.train_mirror,
            ..Recipe::default()
        };
        return recipe
            .model(&shapes, m, &what, camera)
            .with_context(|| format!("factorising {what}"));
    }
    if !args.train_pts.is_empty() {
        let shapes: Vec<_> = facetrace::shape::read_pts_dirs(&args.train_pts)?
            .into_iter()
            .map(Some)
            .collect();
        let dirs: Vec<String> = args
            .train_pts
            .iter()
            .map(|d| d.display().to_string())
            .collect();
        let what = format!("{} .pts faces in {}", shapes.len(), dirs.join(", "));
        return Recipe::default()
            .model(&shapes, m, &what, None)
            .with_context(|| format!("factorising {what}"));
    }
    if args.ict_pca {
        let ict = facetrace::eval::ict::IctModel::load(&args.ict)?;
        return Ok(facetrace::eval::ict::pca_model(&ict, 20, 100, 24, 10_000)?);
    }
    Ok(facetrace::face3d::default_model())
}

/// The per-frame fitting loop over a track for every (λ, k): once on all 68 points, once on the
/// 58 of [`facetrace::eval::metrics::heldout_fit_mask`] with the error measured on the other 10. A `None` frame is a
/// lost face (the next fit starts cold).
fn fit_all(
    model: &FaceModel3d,
    camera: &Camera,
    shapes: &[Option<Shape>],
    ks: &[usize],
    lambdas: &[f32],
    contour: FitContour,
) -> anyhow::Result<Vec<Run>> {
    let eval_mask = facetrace::eval::metrics::heldout_eval_mask();
    let mut runs = Vec::new();
    for &lambda in lambdas {
        for &k in ks {
            let opts = FitOptions {
                lambda,
                contour: contour.into(),
                ..FitOptions::default()
            };
            let all = fit::sequence(model, camera, shapes, k, &opts)?;
            let held_opts = FitOptions {
                mask: Some(facetrace::eval::metrics::heldout_fit_mask()),
                ..opts
            };
            let heldout = fit::sequence(model, camera, shapes, k, &held_opts)?;
            let heldout_rms = heldout
                .frames
                .iter()
                .zip(shapes)
                .map(|(f, s)| match (f, s) {
                    (Some(f), Some(s)) => {
                        Some(fit::rms_px(&f.project(camera), s, Some(&eval_mask)))
                    }
                    _ => None,
                })
                .collect();
            runs.push(Run {
                k,
                lambda,
                all,
                heldout,
                heldout_rms,
            });
        }
    }
    Ok(runs)
}

fn column_suffix(r: &Run, with_lambda: bool) -> String {
    if with_lambda {
        format!("k{}_lambda{}", r.k, r.lambda)
    } else {
        format!("k{}", r.k)
    }
}

/// `frame,time_s,rms_k0,..,heldout_k0,..`: empty cells where a frame has no fit.
fn csv(track: &FrameTrack, runs: &[Run], with_lambda: bool) -> String {
    let mut s = String::from("frame,time_s");
    for r in runs {
        let _ = write!(s, ",rms_{}", column_suffix(r, with_lambda));
    }
    for r in runs {
        let _ = write!(s, ",heldout_{}", column_suffix(r, with_lambda));
    }
    s.push('\n');
    let cell = |v: Option<f32>| v.map_or(String::new(), |x| format!("{x:.4}"));
    for f in 0..track.shapes.len() {
        let _ = write!(s, "{f},{:.4}", track.times[f]);
        for r in runs {
            let _ = write!(s, ",{}", cell(r.all.frames[f].as_ref().map(|x| x.rms_px)));
        }
        for r in runs {
            let _ = write!(s, ",{}", cell(r.heldout_rms[f]));
        }
        s.push('\n');
    }
    s
}

fn figure(track: &FrameTrack, runs: &[Run], lambda: f32) -> LinePlot {
    let series = runs
        .iter()
        .filter(|r| r.lambda == lambda)
        .map(|r| {
            // A lost or failed frame breaks the line (NaN).
            let pts = r
                .all
                .frames
                .iter()
                .zip(&track.times)
                .map(|(f, t)| (*t, f.as_ref().map_or(f64::NAN, |f| f.rms_px as f64)))
                .collect();
            Series::new(format!("k = {}", r.k), pts)
        })
        .collect();
    LinePlot {
        title: format!("RMS reprojection error per frame (λ = {lambda})"),
        x_label: "time (s)".into(),
        y_label: "RMS (px)".into(),
        series,
        width: 1000,
        height: 500,
        ..LinePlot::default()
    }
}

/// Tracks the first `frames` frames of a video; returns the track and the frame size.
fn track_video(
    path: &Path,
    tracker: &TrackerArgs,
    frames: Option<usize>,
) -> anyhow::Result<(FrameTrack, (u32, u32))> {
    let mut source = facetrace::io::video::open(path)?;
    let size = source.size();
    let total = frames.or(source.frame_count()).unwrap_or(0);
    let mut pipeline = facetrace::pipeline::Pipeline {
        tracker: tracker.tracker()?,
        fit: None,
    };
    let mut track = FrameTrack::default();
    let mut bar = super::progress::ProgressBar::new("tracking");
    let summary = facetrace::pipeline::run(source.as_mut(), &mut pipeline, frames, &mut |item| {
        // A frame that could not be decoded is a lost one, in its place.
        let (shape, t) = match item {
            Item::Frame(_, r) => (r.track.shape, r.timestamp_s),
            Item::Damaged { timestamp_s, .. } => (None, timestamp_s),
        };
        track.push(shape, t);
        bar.update(track.shapes.len(), total);
        true
    })?;
    if let Some(e) = summary.error {
        eprintln!("warning: the video ended early: {e}");
    }
    super::track::warn_damage(path, &summary.damage);
    Ok((track, size))
}
