//! `facetrace eval-fit`: the per-frame fit against 3D truth. ICT-68 sequences (people the model
//! never saw) are projected through a known full-perspective camera with Gaussian landmark noise;
//! each is fitted frame by frame, warm-started, and scored by pose error and e3D per k and λ.

use super::args::{switch, ModelArgs};
use anyhow::{bail, Context};
use facetrace::bases::Recipe;
use facetrace::eval::ict::{self, IctModel, Projection, SequenceConfig};
use facetrace::eval::metrics;
use facetrace::face3d::FaceModel3d;
use facetrace::fit::{self, ContourRule, FitOptions};
use glam::Mat3;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// The ICT-68 landmark model (ict68.json).
    #[arg(long, default_value = "../shared/data/ict68/ict68.json")]
    pub ict: PathBuf,
    /// Numbers of bases to fit.
    #[arg(long, value_delimiter = ',', default_value = "0,5,10,20")]
    pub k: Vec<usize>,
    /// Tikhonov weights λ (px²).
    #[arg(long, value_delimiter = ',', default_value = "0,1")]
    pub lambda: Vec<f32>,
    /// Landmark noise levels σ, pixels per coordinate.
    #[arg(long, value_delimiter = ',', default_value = "0,0.5,1,2")]
    pub sigma: Vec<f32>,
    /// Test sequences (people), each a different seed from the training people.
    #[arg(long, default_value_t = 3)]
    pub sequences: usize,
    /// Frames per test sequence (300, as `eval-nrsfm` and about the paper's 340-frame clip).
    #[arg(long, default_value_t = 300)]
    pub frames: usize,
    /// The 3D models to evaluate, comma-separated: `own` (robust NRSfM of the test sequence's
    /// own 2D track, 20 bases: the paper's protocol, bases from the video they are fitted to),
    /// `own-truth` (PCA of the test sequence's own 3D truth, 20 bases: the best the `own`
    /// protocol could get from this person's expressions, an oracle),
    /// `nrsfm` (robust NRSfM of 2D tracks of 4 other ICT people, 300 frames each), `pca` (PCA of
    /// the 3D truth of 20 other ICT people: an oracle-quality reference), `default` (the
    /// embedded model, from 300-W), `file` (the model of --bases). For all but `pca` the
    /// model's fixed axes rotation is calibrated on the first NRSfM training person.
    #[arg(long, value_delimiter = ',', default_value = "own,nrsfm,pca")]
    pub models: Vec<String>,
    /// NRSfM for `own` and `nrsfm`: `on` corrects for perspective with the known camera
    /// (`bases::Options::camera`), `off` assumes weak perspective as the paper does.
    #[arg(long, default_value = "on", value_parser = switch(), action = clap::ArgAction::Set)]
    pub correction: bool,
    /// NRSfM for `own` and `nrsfm`: `on` adds every 2D shape's mirror image (mirrored about
    /// the principal point's column), as the shipped model's build does; `off` does not.
    #[arg(long, default_value = "on", value_parser = switch(), action = clap::ArgAction::Set)]
    pub mirror: bool,
    /// NRSfM for `own` and `nrsfm`: `on` anchors the bases on the skull points
    /// (`bases::Options::skull_anchor`), `off` leaves them as factorised (the paper).
    #[arg(long, default_value = "off", value_parser = switch(), action = clap::ArgAction::Set)]
    pub skull_anchor: bool,
    /// The model of `--models file`.
    #[command(flatten)]
    pub model: ModelArgs,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// Training people use seeds from these up; test sequences use seeds 1..=sequences.
const TRAIN_SEED: u64 = 10_000;
const NRSFM_SEED: u64 = 20_000;
/// Bases of the `own` model.
const OWN_BASES: usize = 20;

#[derive(serde::Serialize)]
struct Row {
    model: String,
    sigma: f32,
    k: usize,
    lambda: f32,
    pose_err_deg_mean: f64,
    pose_err_deg_median: f64,
    /// The mean pose error with each sequence's axes offset fitted on that sequence's own
    /// truth (as `eval-nrsfm` scores rotations): the per-frame error without the constant
    /// offset, which 2D data cannot fix.
    pose_err_deg_sequence_gauge: f64,
    e3d_mean: f64,
    rms_px_mean: f64,
    us_per_frame: f64,
    iterations_mean: f64,
    frames: usize,
    failed: usize,
}

/// Where a model comes from: one for every test sequence, or each sequence's own.
enum Source {
    /// The model and its axes rotation (see [`axes_rotation`]).
    Shared(Box<FaceModel3d>, Mat3),
    /// NRSfM of the test sequence itself.
    Own,
    /// PCA of the test sequence's own 3D truth (in ICT's axes).
    OwnTruth,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let (ks, lambdas, sigmas) = (&args.k, &args.lambda, &args.sigma);
    let correct = args.correction;
    let recipe = Recipe {
        mirror: args.mirror,
        skull_anchor: args.skull_anchor,
        ..Recipe::default()
    };
    let ict_model = IctModel::load(&args.ict)?;
    let models = load_models(&args, &ict_model, recipe)?;
    let mut rows = Vec::new();
    let mut own_axes = Vec::new();
    for &sigma in sigmas {
        let seqs: Vec<ict::Sequence> = (1..=args.sequences as u64)
            .map(|seed| {
                ict::sample_sequence(
                    &ict_model,
                    &SequenceConfig {
                        frames: args.frames,
                        seed,
                        projection: Projection::Perspective,
                        noise_px: sigma,
                        ..SequenceConfig::default()
                    },
                )
            })
            .collect::<facetrace::Result<_>>()?;
        for (name, source) in &models {
            // The sequences' own models, built here; then, per test sequence, the model fitted
            // to it and its axes rotation.
            let own: Vec<(FaceModel3d, Mat3)> = match source {
                Source::Shared(..) => Vec::new(),
                Source::Own => seqs
                    .iter()
                    .enumerate()
                    .map(|(i, seq)| {
                        let what = format!("test sequence {} (σ {sigma} px)", i + 1);
                        let camera = correct.then_some(seq.camera);
                        let m = recipe.model(&seq.shapes2d(), OWN_BASES, &what, camera)?;
                        let a = axes_rotation(&ict_model, &m)?;
                        own_axes.push(metrics::rotation_error_deg(&Mat3::IDENTITY, &a));
                        Ok((m, a))
                    })
                    .collect::<anyhow::Result<_>>()?,
                Source::OwnTruth => seqs
                    .iter()
                    .enumerate()
                    .map(|(i, seq)| {
                        let truth: Vec<_> = seq.frames.iter().map(|f| f.truth).collect();
                        let what = format!("PCA of test sequence {}'s 3D truth", i + 1);
                        (FaceModel3d::pca(&truth, OWN_BASES, what), Mat3::IDENTITY)
                    })
                    .collect(),
            };
            let per_seq: Vec<(&FaceModel3d, Mat3)> = match source {
                Source::Shared(m, a) => seqs.iter().map(|_| (&**m, *a)).collect(),
                Source::Own | Source::OwnTruth => own.iter().map(|(m, a)| (m, *a)).collect(),
            };
            for &lambda in lambdas {
                for &k in ks {
                    if per_seq.iter().any(|(m, _)| k > m.num_bases()) {
                        continue;
                    }
                    rows.push(score(name, sigma, k, lambda, &seqs, &per_seq)?);
                }
            }
        }
    }
    let describe =
        |source: &Source| -> (String, usize, f32) {
            match source {
                Source::Shared(m, a) => (
                    m.provenance.clone(),
                    m.num_bases(),
                    metrics::rotation_error_deg(&Mat3::IDENTITY, a),
                ),
                Source::Own => (
                    format!(
                    "NRSfM (robust{}{}{}) of each test sequence's own 2D track, {OWN_BASES} bases",
                    if correct { ", perspective-corrected" } else { "" },
                    if recipe.mirror { ", with mirror images" } else { "" },
                    if recipe.skull_anchor { ", skull-anchored" } else { "" }
                ),
                    OWN_BASES,
                    own_axes.iter().sum::<f32>() / own_axes.len().max(1) as f32,
                ),
                Source::OwnTruth => (
                    format!("PCA of each test sequence's own 3D truth, {OWN_BASES} bases"),
                    OWN_BASES,
                    0.0,
                ),
            }
        };
    let test = format!(
        "{} ICT people (seeds 1..={}), {} frames each, full perspective, 640x480, face ~200 px \
         wide; warm-started per sequence",
        args.sequences, args.sequences, args.frames
    );
    if args.json {
        let about: Vec<serde_json::Value> = models
            .iter()
            .map(|(name, source)| {
                let (provenance, bases, axes) = describe(source);
                serde_json::json!({
                    "name": name,
                    "provenance": provenance,
                    "bases": bases,
                    "axes_vs_ict_deg": axes,
                })
            })
            .collect();
        let out = serde_json::json!({ "models": about, "test": test, "rows": rows });
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    for (name, source) in &models {
        let (provenance, _, axes) = describe(source);
        println!(
            "model {name}: {provenance} (axes {axes:.2}° from ICT's, calibrated on a training \
             person)"
        );
    }
    println!("test: {test}");
    print_table(&rows);
    Ok(())
}

/// The models of `--models`: a model not built from 3D truth sits in its own axes (a
/// factorisation fixes them only up to a rotation). That fixed rotation is estimated from fits
/// to a *training* person (never a test one) whose true rotations are known; the PCA model is
/// in ICT's axes already.
fn load_models(
    args: &Args,
    ict_model: &IctModel,
    recipe: Recipe,
) -> anyhow::Result<Vec<(String, Source)>> {
    let mut models = Vec::new();
    for name in &args.models {
        let m = match name.as_str() {
            "own" => {
                models.push((name.clone(), Source::Own));
                continue;
            }
            "own-truth" => {
                models.push((name.clone(), Source::OwnTruth));
                continue;
            }
            "pca" => ict::pca_model(ict_model, 20, 100, 24, TRAIN_SEED)?,
            "nrsfm" => {
                ict::nrsfm_model(ict_model, 4, 300, 20, NRSFM_SEED, args.correction, recipe)?
            }
            "default" => facetrace::face3d::default_model(),
            "file" => {
                let path = args
                    .model
                    .bases
                    .as_ref()
                    .context("--models file needs --bases FILE")?;
                FaceModel3d::load(path)?
            }
            other => bail!(
                "--models: unknown model {other:?} (own, own-truth, nrsfm, pca, default, file)"
            ),
        };
        let align = if name == "pca" {
            Mat3::IDENTITY
        } else {
            axes_rotation(ict_model, &m)?
        };
        models.push((name.clone(), Source::Shared(Box::new(m), align)));
    }
    Ok(models)
}

/// One row: every test sequence fitted frame by frame (warm-started) with its model and axes
/// rotation, k bases and prior weight λ, scored against its truth.
fn score(
    name: &str,
    sigma: f32,
    k: usize,
    lambda: f32,
    seqs: &[ict::Sequence],
    per_seq: &[(&FaceModel3d, Mat3)],
) -> anyhow::Result<Row> {
    // ICT's landmarks are a scan's vertices, fixed on the face: its contour does not slide.
    let opts = FitOptions {
        lambda,
        contour: ContourRule::Fixed,
        ..FitOptions::default()
    };
    let mut pose_errs = Vec::new();
    let mut gauge_errs = Vec::new();
    let mut e3ds = Vec::new();
    let (mut rms, mut us, mut iters, mut failed, mut fitted) = (0.0, 0.0, 0.0, 0, 0);
    for (seq, (model, align)) in seqs.iter().zip(per_seq) {
        let out = fit::sequence(model, &seq.camera, &seq.shapes2d(), k, &opts)?;
        let s = out.summary();
        rms += s.mean_rms * s.fitted as f64;
        us += s.mean_micros * s.fitted as f64;
        iters += s.mean_iterations * s.fitted as f64;
        failed += s.failed;
        fitted += s.fitted;
        let mut pairs = Vec::new();
        for (frame, f) in seq.frames.iter().zip(&out.frames) {
            let Some(f) = f else { continue };
            let est = f.pose.rotation() * *align;
            pose_errs.push(metrics::rotation_error_deg(&frame.rotation, &est) as f64);
            e3ds.push(metrics::e3d(&frame.truth, &f.landmarks3d) as f64);
            pairs.push((f.pose.rotation(), frame.rotation));
        }
        let q = nearest_offset(&pairs);
        gauge_errs.extend(
            pairs
                .iter()
                .map(|(est, truth)| metrics::rotation_error_deg(truth, &(*est * q)) as f64),
        );
    }
    let n = fitted.max(1) as f64;
    Ok(Row {
        model: name.to_string(),
        sigma,
        k,
        lambda,
        pose_err_deg_mean: mean(&pose_errs),
        pose_err_deg_median: median(&mut pose_errs),
        pose_err_deg_sequence_gauge: mean(&gauge_errs),
        e3d_mean: mean(&e3ds),
        rms_px_mean: rms / n,
        us_per_frame: us / n,
        iterations_mean: iters / n,
        frames: fitted,
        failed,
    })
}

fn print_table(rows: &[Row]) {
    println!(
        "{:>9} {:>6} {:>4} {:>7} | {:>9} {:>9} {:>9} {:>7} {:>7} {:>8} {:>6} {:>6}",
        "model",
        "σ px",
        "k",
        "λ",
        "pose° mn",
        "pose° md",
        "seq-gauge",
        "e3D",
        "RMS px",
        "µs/frame",
        "iters",
        "fail"
    );
    for r in rows {
        println!(
            "{:>9} {:>6.2} {:>4} {:>7.2} | {:>9.3} {:>9.3} {:>9.3} {:>7.4} {:>7.3} {:>8.1} {:>6.2} {:>6}",
            r.model,
            r.sigma,
            r.k,
            r.lambda,
            r.pose_err_deg_mean,
            r.pose_err_deg_median,
            r.pose_err_deg_sequence_gauge,
            r.e3d_mean,
            r.rms_px_mean,
            r.us_per_frame,
            r.iterations_mean,
            r.failed
        );
    }
}

/// The fixed rotation Q with `R_true ≈ R_est · Q` for a model in its own axes, from the
/// warm-started fits (k = min(10, m)) of the first NRSfM training person's sequence.
fn axes_rotation(ict_model: &IctModel, model: &FaceModel3d) -> anyhow::Result<Mat3> {
    let seq = ict::sample_sequence(
        ict_model,
        &SequenceConfig {
            frames: 300,
            seed: NRSFM_SEED,
            projection: Projection::Perspective,
            noise_px: 0.5,
            ..SequenceConfig::default()
        },
    )?;
    let k = model.num_bases().min(10);
    let out = fit::sequence(
        model,
        &seq.camera,
        &seq.shapes2d(),
        k,
        &FitOptions::default(),
    )?;
    let pairs: Vec<(Mat3, Mat3)> = seq
        .frames
        .iter()
        .zip(&out.frames)
        .filter_map(|(frame, f)| Some((f.as_ref()?.pose.rotation(), frame.rotation)))
        .collect();
    Ok(nearest_offset(&pairs))
}

/// The rotation Q minimising Σ ‖R_est Q − R_true‖²_F over `(R_est, R_true)` pairs: the polar
/// factor of Σ R_estᵀ R_true.
fn nearest_offset(pairs: &[(Mat3, Mat3)]) -> Mat3 {
    let sum = pairs.iter().fold(glam::DMat3::ZERO, |acc, (est, truth)| {
        acc + est.as_dmat3().transpose() * truth.as_dmat3()
    });
    metrics::polar_rotation(&sum).as_mat3()
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}
