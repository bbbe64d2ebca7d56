//! What the fit commands share: the 3D model they fit with, k and λ lists, per-run summaries.

use anyhow::{bail, Context};
use facetrace::camera::Camera;
use facetrace::face3d::{FaceModel3d, Shape3};
use facetrace::fit::{FrameFit, SequenceFit};
use facetrace::ict::{self, IctModel, Projection, SequenceConfig};
use facetrace::shape::N_POINTS;
use glam::Vec3;
use nalgebra::DMatrix;
use std::path::Path;

/// Parses a comma-separated list (`0,5,10`).
pub fn parse_list<T: std::str::FromStr>(text: &str, what: &str) -> anyhow::Result<Vec<T>> {
    let v: Vec<T> = text
        .split(',')
        .map(|s| s.trim())
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<T>()
                .ok()
                .with_context(|| format!("{what}: {s:?} is not a number"))
        })
        .collect::<anyhow::Result<_>>()?;
    if v.is_empty() {
        bail!("{what}: empty list");
    }
    Ok(v)
}

/// An `on` / `off` switch.
pub fn on_off(value: &str, what: &str) -> anyhow::Result<bool> {
    match value {
        "on" => Ok(true),
        "off" => Ok(false),
        other => bail!("{what}: unknown value {other:?} (expected on or off)"),
    }
}

/// A 3D face model by PCA of ICT landmark shapes: `people` sampled people (random identities,
/// seeds `seed..seed + people`), each making `frames` random expressions, every shape centred
/// on its centroid; S₀ their mean, S₁..S_m the top principal directions (unit norm over the 204
/// coordinates), variances the PCA eigenvalues (cm²). Built from 3D truth, so it is an
/// oracle-quality stand-in for bases factorised from 2D tracks.
pub fn ict_pca_model(
    ict: &IctModel,
    people: usize,
    frames: usize,
    m: usize,
    seed: u64,
) -> anyhow::Result<FaceModel3d> {
    let mut shapes = Vec::with_capacity(people * frames);
    for person in 0..people as u64 {
        let cfg = SequenceConfig {
            frames,
            seed: seed + person,
            projection: Projection::Perspective,
            ..SequenceConfig::default()
        };
        let seq = ict::sample_sequence(ict, &cfg)?;
        shapes.extend(seq.frames.iter().map(|f| f.truth));
    }
    Ok(pca_model(
        &shapes,
        m,
        format!(
            "PCA of ICT-68 3D landmark truth: {people} people (seeds {seed}..{}), {frames} \
             random expressions each, {m} bases",
            seed + people as u64 - 1
        ),
    ))
}

/// A 3D face model by PCA of `shapes`, each centred on its centroid: S₀ their mean, S₁..S_m
/// the top principal directions (unit norm over the 204 coordinates), variances the PCA
/// eigenvalues (cm²).
pub fn pca_model(shapes: &[Shape3], m: usize, provenance: String) -> FaceModel3d {
    let rows: Vec<[f64; 3 * N_POINTS]> = shapes
        .iter()
        .map(|s| {
            let c = s.iter().copied().sum::<Vec3>() / N_POINTS as f32;
            let mut row = [0.0; 3 * N_POINTS];
            for (i, p) in s.iter().enumerate() {
                let q = *p - c;
                row[3 * i..3 * i + 3].copy_from_slice(&[q.x as f64, q.y as f64, q.z as f64]);
            }
            row
        })
        .collect();
    let n = rows.len();
    let dim = 3 * N_POINTS;
    let mut mean = vec![0.0f64; dim];
    for r in &rows {
        for (m, v) in mean.iter_mut().zip(r) {
            *m += v / n.max(1) as f64;
        }
    }
    let x = DMatrix::from_fn(n, dim, |i, j| rows[i][j] - mean[j]);
    let cov = (x.transpose() * &x) / (n.max(2) - 1) as f64;
    let eig = cov.symmetric_eigen();
    let mut order: Vec<usize> = (0..dim).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let to_shape = |v: &dyn Fn(usize) -> f64| -> Shape3 {
        std::array::from_fn(|i| {
            Vec3::new(v(3 * i) as f32, v(3 * i + 1) as f32, v(3 * i + 2) as f32)
        })
    };
    let m = m.min(dim);
    FaceModel3d {
        mean: to_shape(&|j| mean[j]),
        bases: order[..m]
            .iter()
            .map(|&c| to_shape(&|j| eig.eigenvectors[(j, c)]))
            .collect(),
        variances: order[..m]
            .iter()
            .map(|&c| eig.eigenvalues[c] as f32)
            .collect(),
        provenance,
    }
}

/// The model the fit commands use: an ICT PCA model built from `ict_path` with 24 bases.
pub fn model_from_ict(ict_path: &Path, seed: u64) -> anyhow::Result<(IctModel, FaceModel3d)> {
    let ict = IctModel::load(ict_path)?;
    let model = ict_pca_model(&ict, 20, 100, 24, seed)?;
    Ok((ict, model))
}

/// Per-run averages over the fitted frames of a [`SequenceFit`].
pub struct RunSummary {
    pub fitted: usize,
    pub failed: usize,
    pub mean_rms: f64,
    pub mean_micros: f64,
    pub mean_iterations: f64,
}

pub fn summarise(seq: &SequenceFit) -> RunSummary {
    let fits: Vec<&FrameFit> = seq.frames.iter().flatten().collect();
    let n = fits.len().max(1) as f64;
    RunSummary {
        fitted: fits.len(),
        failed: seq.failures.len(),
        mean_rms: fits.iter().map(|f| f.rms_px as f64).sum::<f64>() / n,
        mean_micros: fits.iter().map(|f| f.micros as f64).sum::<f64>() / n,
        mean_iterations: fits.iter().map(|f| f.iterations as f64).sum::<f64>() / n,
    }
}

/// How [`nrsfm_model`] factorises, beyond its data and m (default: the robust method, neither
/// mirror images nor the anchor, as the paper).
#[derive(Clone, Copy, Debug, Default)]
pub struct NrsfmChoices {
    /// The factorisation (`nrsfm::Method`).
    pub method: facetrace::nrsfm::Method,
    /// Add every shape's mirror image (see `nrsfm::with_mirror_images`).
    pub mirror: bool,
    /// Anchor the bases on the skull points (`nrsfm::Options::skull_anchor`).
    pub skull_anchor: bool,
}

/// A model factorised by NRSfM (the robust method unless `choices` says otherwise) from 2D
/// shapes, with `m` bases; corrected for perspective when the shapes' `camera` is given.
pub fn nrsfm_model(
    shapes: &[Option<facetrace::shape::Shape>],
    m: usize,
    what: &str,
    camera: Option<Camera>,
    choices: NrsfmChoices,
) -> anyhow::Result<FaceModel3d> {
    use facetrace::nrsfm::{self, Options};
    let NrsfmChoices {
        method,
        mirror,
        skull_anchor,
    } = choices;
    let mirrored;
    let shapes = if mirror {
        mirrored = nrsfm::with_mirror_images(shapes, camera.map(|c| c.cx));
        &mirrored
    } else {
        shapes
    };
    let w = nrsfm::Measurements::from_shapes(shapes)?;
    let opts = Options {
        provenance: format!(
            "NRSfM ({method}{}{}{}) of {what}, {m} bases",
            if camera.is_some() {
                ", perspective-corrected"
            } else {
                ""
            },
            if mirror { ", with mirror images" } else { "" },
            if skull_anchor { ", skull-anchored" } else { "" }
        ),
        camera,
        skull_anchor,
        ..Options::default()
    };
    let rec = nrsfm::factorize_with(&w, m, method, &opts, &mut |_| {})
        .with_context(|| format!("factorising {what}"))?;
    Ok(rec.model)
}

/// An NRSfM model of ICT people the test never sees: `people` sequences (seeds
/// `seed..seed + people`) of `frames` frames each, projected with full perspective and 0.5 px
/// noise, stacked into one W (several people in one factorisation, as the paper trains).
pub fn ict_nrsfm_model(
    ict: &IctModel,
    people: usize,
    frames: usize,
    m: usize,
    seed: u64,
    correct: bool,
    choices: NrsfmChoices,
) -> anyhow::Result<FaceModel3d> {
    let mut shapes = Vec::with_capacity(people * frames);
    let mut camera = None;
    for person in 0..people as u64 {
        let cfg = SequenceConfig {
            frames,
            seed: seed + person,
            projection: Projection::Perspective,
            noise_px: 0.5,
            ..SequenceConfig::default()
        };
        let seq = ict::sample_sequence(ict, &cfg)?;
        camera = Some(seq.camera);
        shapes.extend(seq.shapes2d());
    }
    let what = format!(
        "{people} ICT training people (seeds {seed}..{}), {frames} frames each, perspective, 0.5 px noise",
        seed + people as u64 - 1
    );
    nrsfm_model(&shapes, m, &what, camera.filter(|_| correct), choices)
}
