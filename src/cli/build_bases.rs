//! `facetrace build-bases`: 3D deformation bases from 2D landmarks (a track CSV or folders of
//! `.pts` stills) by non-rigid structure from motion.

use facetrace::bases::{self, Measurements, Method, Options, PaperCompletion};
use facetrace::camera::Camera;
use facetrace::io::track_csv::read_track;
use facetrace::pictures::chart::{LinePlot, Series};
use facetrace::shape::read_pts_dirs;
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
#[command(group(clap::ArgGroup::new("input").required(true).args(["track", "pts"])))]
pub struct Args {
    /// A track CSV (`frame,timestamp,success,confidence,x_0..,y_0..` or dlib's `frame,x0,y0,..`).
    #[arg(long)]
    track: Option<PathBuf>,
    /// Folders of 300-W `.pts` files; each face is one "frame".
    #[arg(long, num_args = 1..)]
    pts: Vec<PathBuf>,
    /// Number of deformation bases m.
    #[arg(long, default_value_t = 20)]
    m: usize,
    /// `paper` (SVD + corrective matrix) or `robust` (rigid start + EM-PPCA).
    #[arg(long, default_value = "robust")]
    method: Method,
    /// Paper's method: how G is completed past its rotation triple, `rotations-first` (the
    /// coefficient series and the shapes by least squares given the rotations) or `null-space`
    /// (every triple from a null space; ill-conditioned with noise).
    #[arg(long, default_value = "rotations-first")]
    completion: PaperCompletion,
    /// Add each face's mirror image too (left-right flipped, point order mirrored; about the
    /// principal point's column with --perspective).
    #[arg(long)]
    mirror: bool,
    /// The track's frame size `WxH`: corrects W for perspective with the camera of that frame
    /// (a 60° horizontal field of view unless --focal) before factorising. Without it, weak
    /// perspective is assumed, as in the paper. Only with --track (stills have no common camera).
    #[arg(long, conflicts_with = "pts", value_parser = super::synth::parse_size)]
    perspective: Option<(u32, u32)>,
    /// Robust method: `on` anchors the bases on the skull points, so that the head's turn is
    /// the turn of those points (for landmarks fixed on the face, not silhouette contours; see
    /// `bases::Options::skull_anchor`); `off`: the bases as factorised, as in the paper.
    #[arg(long, default_value = "off", value_parser = super::args::switch(), action = clap::ArgAction::Set)]
    skull_anchor: bool,
    /// Focal length in pixels for --perspective.
    #[arg(long, requires = "perspective")]
    focal: Option<f32>,
    /// Where to write the model (.ftb).
    #[arg(long)]
    out: PathBuf,
    /// Where to draw the singular-value spectrum (default: the model path with `.spectrum.png`).
    #[arg(long)]
    spectrum_png: Option<PathBuf>,
    /// Most EM (robust) or G-fit (paper) iterations.
    #[arg(long, default_value_t = Options::default().max_iterations)]
    max_iterations: usize,
    /// Provenance text stored in the model (default: the data and method, in words).
    #[arg(long)]
    provenance: Option<String>,
    /// Print the spectrum, the residuals, the variances and the notes as one JSON object
    /// instead of the table.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let start = std::time::Instant::now();
    let (shapes, source) = if let Some(track) = &a.track {
        let t = read_track(track)?;
        let lost = t.rows.iter().filter(|r| r.shape.is_none()).count();
        eprintln!(
            "{}: {} frames, {} lost",
            track.display(),
            t.rows.len(),
            lost
        );
        if lost == t.rows.len() {
            anyhow::bail!("{}: the track has no tracked frame", track.display());
        }
        let mirrored = if a.mirror {
            " and its mirror image"
        } else {
            ""
        };
        (
            t.shapes(),
            format!("the track {}{mirrored}", file_name(track)),
        )
    } else {
        let shapes: Vec<_> = read_pts_dirs(&a.pts)?.into_iter().map(Some).collect();
        let files = shapes.len();
        eprintln!(
            "{} faces from {} folders{}",
            files,
            a.pts.len(),
            if a.mirror { " (+ mirror images)" } else { "" }
        );
        let dirs: Vec<String> = a.pts.iter().map(|d| d.display().to_string()).collect();
        (
            shapes,
            format!(
                "{} 300-W .pts annotations from {}{}",
                files,
                dirs.join(", "),
                if a.mirror {
                    " and their mirror images"
                } else {
                    ""
                }
            ),
        )
    };
    let camera = a.perspective.map(|(w, h)| match a.focal {
        Some(f) => Camera::with_focal(f, w, h),
        None => Camera::from_frame_size(w, h),
    });
    let shapes = if a.mirror {
        bases::with_mirror_images(&shapes, camera.map(|c| c.cx))
    } else {
        shapes
    };
    let w = Measurements::from_shapes(&shapes)?;
    let completion = a.completion_flag();
    let provenance = a.provenance.clone().unwrap_or_else(|| {
        format!(
            "built by `facetrace build-bases --method {}{completion} --m {}` (non-rigid structure from motion) from {} ({} frames)",
            a.method,
            a.m,
            source,
            w.num_frames()
        )
    });
    let opts = Options {
        max_iterations: a.max_iterations,
        provenance,
        camera,
        skull_anchor: a.skull_anchor,
        paper_completion: a.completion,
        ..Options::default()
    };
    let mut last = String::new();
    let rec = bases::factorize_with(&w, a.m, a.method, &opts, &mut |p| {
        // One line per stage change; EM iterations overwrite each other.
        let key: String = p
            .stage
            .chars()
            .take_while(|c| !c.is_ascii_digit())
            .collect();
        if key != last {
            eprintln!();
            last = key;
        }
        eprint!("\r[{:3.0}%] {:<70}", 100.0 * p.fraction, p.stage);
    })?;
    eprintln!();
    rec.model.save(&a.out)?;
    let d = &rec.diagnostics;
    let sv = &d.singular_values;
    if a.json {
        let out = serde_json::json!({
            "method": a.method.name(),
            "completion": (a.method == Method::Paper).then(|| a.completion.name()),
            "m": a.m,
            "frames": w.num_frames(),
            "singular_values": sv,
            "rank": d.rank,
            "g_fit_residual": d.g_fit_residual,
            "completion_eigenvalues": d.completion_eigenvalues,
            "g_condition": d.g_condition,
            "reprojection_rms_px": d.reprojection_rms_px,
            "variances": rec.model.variances,
            "variance_share": d.variance_share,
            "notes": d.notes,
            "seconds": start.elapsed().as_secs_f64(),
        });
        println!("{out}");
    } else {
        report(&a, &w, &rec, start);
    }
    let png = a
        .spectrum_png
        .clone()
        .unwrap_or_else(|| a.out.with_extension("spectrum.png"));
    let mut plot = LinePlot::new(
        format!("Singular values of W ({} frames)", w.num_frames()),
        "index",
        "singular value",
    );
    plot.log_y = true;
    plot.series.push(Series::new(
        "W",
        sv.iter()
            .enumerate()
            .map(|(i, &s)| ((i + 1) as f64, s))
            .collect(),
    ));
    plot.vlines
        .push((d.rank as f64, format!("rank {}", d.rank)));
    plot.save_png(&png)?;
    if !a.json {
        println!("spectrum plot: {}", png.display());
    }
    Ok(())
}

impl Args {
    /// ` --completion C` for the paper's method, else nothing.
    fn completion_flag(&self) -> String {
        match self.method {
            Method::Paper => format!(" --completion {}", self.completion),
            Method::Robust => String::new(),
        }
    }
}

/// The factorisation's numbers as a table, for `build-bases` without `--json`.
fn report(a: &Args, w: &Measurements, rec: &bases::Reconstruction, start: std::time::Instant) {
    let d = &rec.diagnostics;
    let sv = &d.singular_values;
    let energy: f64 = sv.iter().map(|s| s * s).sum();
    println!(
        "singular values of W ({} x {}), with the cumulative share of energy:",
        w.w.nrows(),
        w.w.ncols()
    );
    let mut cum = 0.0;
    for (i, s) in sv.iter().enumerate() {
        cum += s * s / energy;
        let mark = if i + 1 == d.rank {
            "   <- rank used"
        } else {
            ""
        };
        println!("  {:2} {:12.4} {:8.5}{mark}", i + 1, s, cum);
    }
    println!(
        "method {}{}  bases m = {}  frames {}",
        a.method,
        a.completion_flag(),
        a.m,
        w.num_frames()
    );
    println!(
        "G fit (rotation constraint) residual: {:.3e}",
        d.g_fit_residual
    );
    if a.method == Method::Paper {
        println!(
            "G completion eigenvalues (first {} should be ~0, the next not): {}",
            a.m + 1,
            d.completion_eigenvalues
                .iter()
                .map(|v| format!("{v:.2e}"))
                .collect::<Vec<_>>()
                .join(" ")
        );
        println!("G condition number: {:.3e}", d.g_condition);
    }
    if d.q_clipped {
        println!("note: the rigid start's Q was not positive definite and was clipped");
    }
    println!("reprojection RMS: {:.3} px", d.reprojection_rms_px);
    if a.method == Method::Robust {
        println!(
            "estimated noise: {:.3} px over {} iterations",
            d.noise_px, d.iterations
        );
    }
    println!("mirrored in depth to face the camera: {}", d.reflected);
    println!("variance share per basis (variance in cm²):");
    for (k, (share, var)) in d
        .variance_share
        .iter()
        .zip(&rec.model.variances)
        .enumerate()
    {
        println!("  S{:<2} {:6.2} %  {:.4}", k + 1, 100.0 * share, var);
    }
    for n in &d.notes {
        println!("note: {n}");
    }
    println!(
        "wrote {} in {:.2} s",
        a.out.display(),
        start.elapsed().as_secs_f64()
    );
}

fn file_name(p: &Path) -> String {
    p.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| p.display().to_string())
}
