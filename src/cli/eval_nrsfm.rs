//! `facetrace eval-nrsfm`: NRSfM against 3D truth nobody here designed. Sequences sampled from
//! the ICT face model (one person, smooth expressions and head motion) are projected, noised,
//! reconstructed by each method for each m, and scored by e3D and pose error (DESIGN.md §3;
//! the gauge rotation is fitted once per sequence, see `bases::score`).

use super::args::switch;
use facetrace::bases::{self, Measurements, Method, PaperCompletion};
use facetrace::eval::ict::{sample_sequence, IctModel, Projection, SequenceConfig};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// The ICT landmark model (`ict68.json`).
    #[arg(long)]
    ict: PathBuf,
    /// Print one JSON array of rows instead of a table.
    #[arg(long)]
    json: bool,
    /// Methods to run.
    #[arg(long, value_delimiter = ',', default_value = "paper,robust")]
    methods: Vec<Method>,
    /// Paper's method: how G is completed past its rotation triple (`rotations-first` or
    /// `null-space`, see build-bases).
    #[arg(long, default_value = "rotations-first")]
    completion: PaperCompletion,
    /// Sequence lengths F.
    #[arg(long, value_delimiter = ',', default_value = "300,2000")]
    frames: Vec<usize>,
    /// Numbers of bases m.
    #[arg(long, value_delimiter = ',', default_value = "0,5,10,20")]
    m: Vec<usize>,
    /// Gaussian noise levels, pixels (on a face about 200 px wide).
    #[arg(long, value_delimiter = ',', default_value = "0,0.5,1,2")]
    noise: Vec<f32>,
    /// Projections: `weak` and/or `perspective` (`full` is accepted too).
    #[arg(long, value_delimiter = ',', default_value = "weak,perspective")]
    projections: Vec<String>,
    /// For perspective sequences: run without (`off`, the paper's weak perspective) and/or with
    /// (`on`) the perspective correction from the known camera.
    #[arg(long, value_delimiter = ',', default_value = "off,on", value_parser = switch())]
    correction: Vec<bool>,
    /// Robust method: anchor the bases on the skull points (`on`, see
    /// `bases::Options::skull_anchor`) and/or leave them as factorised (`off`). The paper's
    /// method is never anchored.
    #[arg(long, value_delimiter = ',', default_value = "off", value_parser = switch())]
    skull_anchor: Vec<bool>,
    /// Seed of the first sequence (each grid cell's sequence derives from it).
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

#[derive(serde::Serialize)]
struct Row {
    method: String,
    frames: usize,
    m: usize,
    noise_px: f32,
    projection: String,
    /// Corrected for perspective with the known camera (see `bases::Options::camera`).
    perspective_corrected: bool,
    /// The bases anchored on the skull points (see `bases::Options::skull_anchor`).
    skull_anchor: bool,
    e3d: Option<f32>,
    rotation_deg: Option<f32>,
    /// The pose error under the gauge fitted to the shapes instead of the rotations (see
    /// `bases::score`), for comparison.
    rotation_shape_gauge_deg: Option<f32>,
    seconds: f64,
    /// Why there is no result (an error of the method), else absent.
    #[serde(skip_serializing_if = "Option::is_none")]
    error: Option<String>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let model = IctModel::load(&a.ict)?;
    let mut projections = Vec::new();
    for p in &a.projections {
        projections.push(match p.as_str() {
            "weak" => Projection::Weak,
            "perspective" | "full" => Projection::Perspective,
            other => anyhow::bail!("unknown projection {other:?} (expected weak or perspective)"),
        });
    }
    let (corrections, anchors) = (&a.correction, &a.skull_anchor);
    let mut rows = Vec::new();
    if !a.json {
        println!(
            "{:<7} {:>6} {:>4} {:>6} {:<27} {:>8} {:>8} {:>9} {:>8}",
            "method", "frames", "m", "noise", "projection", "e3D", "rot°", "rot°shape", "seconds"
        );
    }
    let mut cell = 0u64;
    for &frames in &a.frames {
        for &proj in &projections {
            for &noise in &a.noise {
                // One sequence per (F, projection, noise); the seed keeps the person and motion
                // the same across noise levels and projections of a given F.
                let cfg = SequenceConfig {
                    frames,
                    seed: a.seed.wrapping_add(frames as u64),
                    noise_px: noise,
                    projection: proj,
                    ..SequenceConfig::default()
                };
                cell += 1;
                let seq = sample_sequence(&model, &cfg)?;
                let truth: Vec<_> = seq.frames.iter().map(|f| f.truth).collect();
                let rots: Vec<_> = seq.frames.iter().map(|f| f.rotation).collect();
                let w = Measurements::from_shapes(&seq.shapes2d())?;
                let corrected: &[bool] = match proj {
                    Projection::Weak => &[false],
                    Projection::Perspective => corrections,
                };
                for &method in &a.methods {
                    // The paper's method is never anchored.
                    let anchors: &[bool] = if method == Method::Paper {
                        &[false]
                    } else {
                        anchors
                    };
                    let mut grid = Vec::new();
                    for &m in &a.m {
                        for &correct in corrected {
                            grid.extend(anchors.iter().map(|&anchor| (m, correct, anchor)));
                        }
                    }
                    for (m, correct, anchor) in grid {
                        let projection = format!(
                            "{}{}{}",
                            proj.name(),
                            if correct { "+corr" } else { "" },
                            if anchor { "+anchor" } else { "" }
                        );
                        eprint!(
                            "\r[{cell}] {method} F={frames} m={m} σ={noise} {projection}        "
                        );
                        let opts = bases::Options {
                            camera: correct.then_some(seq.camera),
                            skull_anchor: anchor,
                            paper_completion: a.completion,
                            ..bases::Options::default()
                        };
                        let t = std::time::Instant::now();
                        let result = bases::factorize_with(&w, m, method, &opts, &mut |_| {});
                        let seconds = t.elapsed().as_secs_f64();
                        let (e3d, rotation_deg, rotation_shape_gauge_deg, error) = match result {
                            Ok(rec) => {
                                let s = bases::score(&rec, &truth, &rots);
                                (
                                    Some(s.e3d),
                                    Some(s.rotation_deg),
                                    Some(s.rotation_shape_gauge_deg),
                                    None,
                                )
                            }
                            Err(e) => (None, None, None, Some(e.to_string())),
                        };
                        let row = Row {
                            method: method.name().into(),
                            frames,
                            m,
                            noise_px: noise,
                            projection,
                            perspective_corrected: correct,
                            skull_anchor: anchor,
                            e3d,
                            rotation_deg,
                            rotation_shape_gauge_deg,
                            seconds,
                            error,
                        };
                        if !a.json {
                            let f = |v: Option<f32>, d: usize| {
                                v.map_or("-".to_string(), |v| format!("{v:.d$}"))
                            };
                            eprint!("\r");
                            println!(
                                "{:<7} {:>6} {:>4} {:>6.1} {:<27} {:>8} {:>8} {:>9} {:>8.3}{}",
                                row.method,
                                frames,
                                m,
                                noise,
                                row.projection,
                                f(e3d, 4),
                                f(rotation_deg, 2),
                                f(rotation_shape_gauge_deg, 2),
                                seconds,
                                row.error
                                    .as_ref()
                                    .map(|e| format!("  error: {e}"))
                                    .unwrap_or_default()
                            );
                        }
                        rows.push(row);
                    }
                }
            }
        }
    }
    eprintln!();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    }
    Ok(())
}
