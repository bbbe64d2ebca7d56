use facetrace::eval::metrics::{nme, nme_by_group, summarise, GROUPS};
use facetrace::landmarks::asm::train::{list_faces, load_gray};
use facetrace::landmarks::asm::{Mirror, SearchOptions};
use facetrace::landmarks::detect::Detector;
use std::path::PathBuf;
use std::time::Instant;

/// Which search configuration to run.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum Mode {
    /// The paper's: grey profiles scored by `(C − K)·d`, 3 levels.
    Paper,
    /// The classic profile search, Mahalanobis distance alone.
    Profiles,
    /// facetrace's default: the learned regression cascade.
    Default,
    /// The cascade, then the ensemble of regression trees.
    Trees,
}

impl Mode {
    pub fn options(self) -> SearchOptions {
        match self {
            Mode::Paper => SearchOptions::paper(),
            Mode::Profiles => SearchOptions::profiles(),
            Mode::Default => SearchOptions::default(),
            Mode::Trees => SearchOptions::trees(),
        }
    }
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
enum Init {
    Detector,
    Truth,
}

/// `NAME=FILE`: a named curve of per-face errors read from FILE.
fn parse_curve(arg: &str) -> Result<(String, Vec<f32>), String> {
    let (name, path) = arg
        .split_once('=')
        .ok_or_else(|| format!("{arg:?}: expected NAME=FILE"))?;
    let text = std::fs::read_to_string(path).map_err(|e| format!("{path}: {e}"))?;
    let errors = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            l.trim()
                .parse::<f32>()
                .ok()
                .filter(|e| e.is_finite() && *e >= 0.0)
                .ok_or_else(|| format!("{path} line {}: {l:?} is not an error (a fraction)", i + 1))
        })
        .collect::<Result<Vec<f32>, String>>()?;
    if errors.is_empty() {
        return Err(format!("{path}: no errors in it"));
    }
    Ok((name.to_string(), errors))
}

#[derive(clap::Args)]
pub struct Args {
    /// Folders of annotated faces (.pts + image).
    #[arg(required = true)]
    dirs: Vec<PathBuf>,
    #[arg(long, default_value = "default")]
    mode: Mode,
    #[command(flatten)]
    asm: super::args::AsmArgs,
    /// Write the cumulative error curve as a PNG.
    #[arg(long)]
    ced_png: Option<PathBuf>,
    /// Add another curve to the PNG: `NAME=FILE`, FILE one face's NME per line (as `--errors`
    /// writes them, or a peer's on the same faces). Repeatable.
    #[arg(long, value_name = "NAME=FILE", value_parser = parse_curve)]
    ced_with: Vec<(String, Vec<f32>)>,
    /// Write each face's NME (a fraction, one per line, faces in file-name order).
    #[arg(long, value_name = "FILE")]
    errors: Option<PathBuf>,
    /// Where the search starts: the detector's box (the real task), or the annotation itself
    /// (how far the profile models pull a correct shape away: a diagnostic).
    #[arg(long, default_value = "detector")]
    init: Init,
    /// Report the error of the initial shape, without searching.
    #[arg(long)]
    no_search: bool,
    /// Override the search's candidates per side of each point.
    #[arg(long)]
    search_half: Option<usize>,
    /// Override the iterations per level.
    #[arg(long)]
    iters: Option<usize>,
    /// Override the pyramid levels searched.
    #[arg(long)]
    levels: Option<usize>,
    /// How much of each search also runs on the face's mirror image, averaged with it; default:
    /// the mode's (the cascade's first stage in the cascade's modes).
    /// `off`, `first-stage` or `whole`.
    #[arg(long)]
    mirror: Option<Mirror>,
    /// Search each face this many times and time the fastest (the others absorb the noise of
    /// a busy machine).
    #[arg(long, default_value_t = 1)]
    repeats: usize,
    /// Print the summary as one JSON object.
    #[arg(long)]
    json: bool,
}

#[derive(serde::Serialize)]
struct Summary {
    faces: usize,
    detected: usize,
    nme_mean: f32,
    nme_median: f32,
    failure_rate: f32,
    auc_08: f32,
    ms_search: f64,
    ms_detect_search: f64,
    /// Mean NME of each landmark group over the faces ([`GROUPS`]).
    nme_by_group: std::collections::BTreeMap<&'static str, f32>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let model = a.asm.load()?;
    let mut opts = a.mode.options();
    opts.search_half = a.search_half.unwrap_or(opts.search_half);
    opts.max_iters_per_level = a.iters.unwrap_or(opts.max_iters_per_level);
    opts.levels = a.levels.unwrap_or(opts.levels);
    opts.mirror = a.mirror.unwrap_or(opts.mirror);
    let faces = list_faces(&a.dirs)?;
    let mut detector = Detector::new();
    let mut errors = Vec::with_capacity(faces.len());
    let (mut t_search, mut t_detect, mut detected) = (0.0, 0.0, 0);
    let (mut group_sums, mut grouped) = ([0.0f64; GROUPS.len()], 0usize);
    let mut bar = super::progress::ProgressBar::new("evaluating");
    for (i, face) in faces.iter().enumerate() {
        let img = load_gray(&face.image)?;
        let t0 = Instant::now();
        let centre = face.shape.centroid();
        let boxes = detector.detect(&img);
        t_detect += t0.elapsed().as_secs_f64();
        // As peer_dlib.py: the largest detection holding the landmarks' centre, else the
        // landmarks' bounding box.
        let init = match boxes
            .iter()
            .filter(|b| b.contains(centre))
            .max_by(|x, y| x.area().total_cmp(&y.area()))
        {
            Some(b) => {
                detected += 1;
                model.shape_in_box(b)
            }
            None => {
                let (min, max) = face.shape.bbox();
                model.shape_in_bbox(min, max)
            }
        };
        let init = match a.init {
            Init::Detector => init,
            Init::Truth => face.shape,
        };
        let mut found = init;
        let mut fastest = f64::INFINITY;
        for _ in 0..a.repeats.max(1) {
            let t1 = Instant::now();
            if !a.no_search {
                found = facetrace::landmarks::asm::search(&model, &img, &init, &opts).shape;
            }
            fastest = fastest.min(t1.elapsed().as_secs_f64());
        }
        t_search += fastest;
        errors.push(nme(&found, &face.shape));
        let groups = nme_by_group(&found, &face.shape);
        if groups.iter().all(|g| g.is_finite()) {
            for (sum, g) in group_sums.iter_mut().zip(groups) {
                *sum += g as f64;
            }
            grouped += 1;
        }
        if !a.json {
            bar.update(i + 1, faces.len());
        }
    }
    let s = summarise(&errors);
    if s.non_finite > 0 {
        eprintln!(
            "warning: {} faces gave a non-finite error and are left out of the statistics",
            s.non_finite
        );
    }
    let n = faces.len() as f64;
    let summary = Summary {
        faces: faces.len(),
        detected,
        nme_mean: s.mean,
        nme_median: s.median,
        failure_rate: s.failure_rate,
        auc_08: s.auc_08,
        ms_search: 1e3 * t_search / n,
        ms_detect_search: 1e3 * (t_search + t_detect) / n,
        nme_by_group: GROUPS
            .iter()
            .zip(group_sums)
            .map(|((name, _), sum)| (*name, (sum / grouped.max(1) as f64) as f32))
            .collect(),
    };
    if let Some(p) = &a.errors {
        let text: String = errors.iter().map(|e| format!("{e}\n")).collect();
        std::fs::write(p, text).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
    }
    let label = match opts.mirror {
        Mirror::Whole => format!("{:?}, mirror-averaged", a.mode),
        _ => format!("{:?}", a.mode),
    };
    if let Some(p) = &a.ced_png {
        let mut curves = vec![(format!("facetrace ({label})"), errors.clone())];
        curves.extend(a.ced_with.iter().cloned());
        super::plots::cumulative_error_png(p, &curves)?;
    }
    if a.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        println!(
            "faces {}  detected {}  NME mean {:.2}%  median {:.2}%  failure(>8%) {:.1}%  AUC0.08 {:.3}  search {:.2} ms/face  detect+search {:.2} ms/face  ({label} mode)",
            summary.faces,
            summary.detected,
            100.0 * summary.nme_mean,
            100.0 * summary.nme_median,
            100.0 * summary.failure_rate,
            summary.auc_08,
            summary.ms_search,
            summary.ms_detect_search,
        );
        let groups: Vec<String> = GROUPS
            .iter()
            .map(|(name, _)| format!("{name} {:.2}%", 100.0 * summary.nme_by_group[name]))
            .collect();
        println!("NME by landmark group: {}", groups.join("  "));
    }
    Ok(())
}
