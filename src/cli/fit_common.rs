//! What the fit commands share: the 3D model they fit with, k and λ lists.

use anyhow::{bail, Context};
use facetrace::camera::Camera;
use facetrace::eval::ict::{self, IctModel, Projection, SequenceConfig};
use facetrace::face3d::FaceModel3d;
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
    Ok(FaceModel3d::pca(
        &shapes,
        m,
        format!(
            "PCA of ICT-68 3D landmark truth: {people} people (seeds {seed}..{}), {frames} \
             random expressions each, {m} bases",
            seed + people as u64 - 1
        ),
    ))
}

/// The model the fit commands use: an ICT PCA model built from `ict_path` with 24 bases.
pub fn model_from_ict(ict_path: &Path, seed: u64) -> anyhow::Result<(IctModel, FaceModel3d)> {
    let ict = IctModel::load(ict_path)?;
    let model = ict_pca_model(&ict, 20, 100, 24, seed)?;
    Ok((ict, model))
}

/// How [`nrsfm_model`] factorises, beyond its data and m (default: the robust method, neither
/// mirror images nor the anchor, as the paper).
#[derive(Clone, Copy, Debug, Default)]
pub struct NrsfmChoices {
    /// The factorisation (`bases::Method`).
    pub method: facetrace::bases::Method,
    /// Add every shape's mirror image (see `bases::with_mirror_images`).
    pub mirror: bool,
    /// Anchor the bases on the skull points (`bases::Options::skull_anchor`).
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
    use facetrace::bases::{self, Options};
    let NrsfmChoices {
        method,
        mirror,
        skull_anchor,
    } = choices;
    let mirrored;
    let shapes = if mirror {
        mirrored = bases::with_mirror_images(shapes, camera.map(|c| c.cx));
        &mirrored
    } else {
        shapes
    };
    let w = bases::Measurements::from_shapes(shapes)?;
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
    let rec = bases::factorize_with(&w, m, method, &opts, &mut |_| {})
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
