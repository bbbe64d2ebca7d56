//! The ASM model file: magic `FTASM`, a format version, then the configuration, the shape model,
//! the box placement, every profile model, the linear regression cascade and the regression
//! trees, then the mirror shift, all little-endian f32/u32 (8-bit integers for the learned
//! weights).

use super::local::LocalStage;
use super::regression::{Cascade, Descriptor, Stage};
use super::trees::{Forest, Split, Tree, TreeStage, LEAVES, SPLITS};
use super::{AsmConfig, AsmModel, BoxPlacement, ProfileModel, ShapeModel, MAX_MIRROR_SHIFT};
use crate::error::{Error, Result};
use crate::io::binio::{Reader, Writer};
use crate::shape::{Shape, N_POINTS};
use glam::Vec2;
use std::path::Path;

const MAGIC: &[u8; 8] = b"FTASM\0\0\0";
/// Version 6 adds the mirror shift its training used (older files: none); version 5 adds the
/// cascade's local step (its spacings, then its weights); version 4 stores
/// the cascade's descriptor layout and the rank of its regressions; version 3 files (2 x 2
/// cells, full rank, before issue 18's step to 3 x 3) are still read.
const VERSION: u32 = 6;
const OLDEST_VERSION: u32 = 3;

impl AsmModel {
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut w = Writer::new(MAGIC, VERSION);
        w.str(&self.provenance);
        let c = &self.config;
        w.u32(c.levels as u32);
        w.u32(c.profile_half as u32);
        w.f32(c.frame_radius);
        w.u32(c.crop as u32);
        w.u32(self.shape.modes.len() as u32);
        w.f32s(&self.shape.mean.to_flat());
        w.f32s(&self.shape.eigenvalues);
        for m in &self.shape.modes {
            w.f32s(m);
        }
        w.f32(self.placement.radius);
        w.f32(self.placement.offset.x);
        w.f32(self.placement.offset.y);
        for level in &self.profiles {
            for p in level {
                w.f32s(&p.mean);
                w.f32s(&p.inv_cov);
            }
        }
        match &self.cascade {
            None => w.u32(0),
            Some(c) => {
                w.u32(c.stages.len() as u32);
                w.u32(c.descriptor.cells as u32);
                // One rank for the whole cascade, as `regression::train` makes it.
                let rank = c.stages[0].rank();
                assert!(
                    c.stages.iter().all(|st| st.rank() == rank),
                    "a cascade's stages differ in rank"
                );
                w.u32(rank as u32);
                w.f32s(&c.reference.to_flat());
                for st in &c.stages {
                    w.f32(st.spacing);
                    w.f32s(&st.scales);
                    w.f32s(&st.bias);
                    if let Some(b) = &st.basis {
                        w.f32s(b);
                    }
                    w.i8s(&st.weights());
                }
                match &c.local {
                    None => w.u32(0),
                    Some(l) => {
                        w.u32(l.spacings.len() as u32);
                        w.f32s(&l.spacings);
                        w.f32s(&l.weights);
                    }
                }
            }
        }
        match &self.forest {
            None => w.u32(0),
            Some(f) => {
                w.u32(f.stages.len() as u32);
                w.f32s(&f.reference.to_flat());
                for st in &f.stages {
                    w.u32(st.anchors.len() as u32);
                    w.u32(st.trees.len() as u32);
                    for (&a, o) in st.anchors.iter().zip(&st.offsets) {
                        w.u32(a as u32);
                        w.f32(o.x);
                        w.f32(o.y);
                    }
                    for t in &st.trees {
                        for s in &t.splits {
                            w.u32(s.a as u32 | (s.b as u32) << 16);
                            w.f32(s.threshold);
                        }
                        w.f32s(&t.leaf_scales);
                        w.i8s(&t.leaves);
                    }
                }
            }
        }
        w.f32(self.mirror_shift);
        w.bytes
    }

    /// Parses a model; `path` only names the input in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<AsmModel> {
        parse(bytes).map_err(|msg| Error::Model {
            path: path.to_path_buf(),
            kind: "facetrace ASM model",
            msg,
        })
    }

    pub fn load(path: &Path) -> Result<AsmModel> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        AsmModel::from_bytes(&bytes, path)
    }

    /// Reads the model file at `path`, or the embedded [`AsmModel::default_model`] without one.
    pub fn load_or_default(path: Option<&Path>) -> Result<AsmModel> {
        path.map_or_else(|| Ok(AsmModel::default_model()), AsmModel::load)
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        std::fs::write(path, self.to_bytes()).map_err(|e| Error::io(path, e))
    }
}

fn parse(bytes: &[u8]) -> std::result::Result<AsmModel, String> {
    let (mut r, version) = Reader::open_versions(bytes, MAGIC, OLDEST_VERSION..=VERSION)?;
    let provenance = r.str()?;
    let levels = r.count("levels", 8, false)?;
    let profile_half = r.count("profile half-length", 15, false)?;
    let frame_radius = r.f32()?;
    let crop = r.count("crop size", 4096, false)?;
    if frame_radius <= 0.0 || frame_radius * 2.0 > crop as f32 {
        return Err(format!(
            "frame radius {frame_radius} does not fit a crop of {crop}"
        ));
    }
    let n_modes = r.count("shape modes", 2 * N_POINTS as u32, false)?;
    let mean = Shape::from_flat(&r.f32s(2 * N_POINTS)?);
    check_extent(&mean, "the mean shape")?;
    let eigenvalues = r.f32s(n_modes)?;
    if eigenvalues.iter().any(|&l| l < 0.0) {
        return Err("a shape-mode variance is negative".into());
    }
    let modes = (0..n_modes)
        .map(|_| {
            let v = r.f32s(2 * N_POINTS)?;
            let mut m = [0.0; 2 * N_POINTS];
            m.copy_from_slice(&v);
            Ok(m)
        })
        .collect::<std::result::Result<Vec<_>, String>>()?;
    let placement = BoxPlacement {
        radius: r.f32()?,
        offset: Vec2::new(r.f32()?, r.f32()?),
    };
    if placement.radius <= 0.0 {
        return Err(format!(
            "box placement radius {} is not positive",
            placement.radius
        ));
    }
    let len = 2 * profile_half + 1;
    let mut profiles = Vec::with_capacity(levels);
    for _ in 0..levels {
        let mut level = Vec::with_capacity(N_POINTS);
        for _ in 0..N_POINTS {
            level.push(ProfileModel {
                mean: r.f32s(len)?,
                inv_cov: r.f32s(len * len)?,
            });
        }
        profiles.push(level);
    }
    let n_stages = r.count("regression stages", 16, true)?;
    let cascade = if n_stages == 0 {
        None
    } else {
        let (descriptor, rank) = if version == OLDEST_VERSION {
            (Descriptor::QUARTERS, 2 * N_POINTS)
        } else {
            let cells = r.u32()? as usize;
            if !Descriptor::CELLS.contains(&cells) {
                return Err(format!(
                    "regression descriptor of {cells} x {cells} cells (this build reads {} to {})",
                    Descriptor::CELLS.start(),
                    Descriptor::CELLS.end()
                ));
            }
            let rank = r.u32()? as usize;
            if !(1..=2 * N_POINTS).contains(&rank) {
                return Err(format!(
                    "regression rank {rank} (1 to {} are read)",
                    2 * N_POINTS
                ));
            }
            (Descriptor { cells }, rank)
        };
        let reference = Shape::from_flat(&r.f32s(2 * N_POINTS)?);
        check_extent(&reference, "the regression reference shape")?;
        let mut stages = Vec::with_capacity(n_stages);
        for _ in 0..n_stages {
            let spacing = r.f32()?;
            if spacing <= 0.0 {
                return Err(format!(
                    "regression stage spacing {spacing} is not positive"
                ));
            }
            let scales = r.f32s(rank)?;
            let bias = r.f32s(2 * N_POINTS)?;
            let basis = if rank < 2 * N_POINTS {
                let b = r.f32s(rank * 2 * N_POINTS)?;
                if b.iter().any(|v| !v.is_finite() || v.abs() > 1.0) {
                    return Err("a regression basis holds values outside [-1, 1]".into());
                }
                Some(b)
            } else {
                None
            };
            let weights = r.i8s(descriptor.rows() * rank)?;
            stages.push(Stage::new(spacing, &weights, scales, basis, bias));
        }
        let local = if version < 5 {
            None
        } else {
            parse_local(&mut r, descriptor)?
        };
        Some(Cascade {
            reference,
            descriptor,
            stages,
            local,
        })
    };
    let forest = parse_forest(&mut r)?;
    let mirror_shift = if version < 6 { 0.0 } else { r.f32()? };
    if mirror_shift.abs() > MAX_MIRROR_SHIFT {
        return Err(format!(
            "mirror shift {mirror_shift} frame px (at most {MAX_MIRROR_SHIFT} either way)"
        ));
    }
    r.finish()?;
    Ok(AsmModel {
        cascade,
        forest,
        mirror_shift,
        config: AsmConfig {
            levels,
            profile_half,
            frame_radius,
            crop,
        },
        shape: ShapeModel {
            mean,
            modes,
            eigenvalues,
        },
        profiles,
        placement,
        provenance,
    })
}

fn parse_local(
    r: &mut Reader<'_>,
    descriptor: Descriptor,
) -> std::result::Result<Option<LocalStage>, String> {
    let n = r.count("local step spacings", 8, true)?;
    if n == 0 {
        return Ok(None);
    }
    let spacings = r.f32s(n)?;
    if let Some(s) = spacings.iter().find(|s| !(s.is_finite() && **s > 0.0)) {
        return Err(format!("local step spacing {s} is not positive"));
    }
    let weights = r.f32s(N_POINTS * 2 * LocalStage::inputs(n, descriptor))?;
    if weights.iter().any(|w| !w.is_finite()) {
        return Err("the local step's weights are not all finite".into());
    }
    Ok(Some(LocalStage { spacings, weights }))
}

fn parse_forest(r: &mut Reader<'_>) -> std::result::Result<Option<Forest>, String> {
    let n_stages = r.count("tree stages", 64, true)?;
    if n_stages == 0 {
        return Ok(None);
    }
    let reference = Shape::from_flat(&r.f32s(2 * N_POINTS)?);
    check_extent(&reference, "the tree reference shape")?;
    let mut stages = Vec::with_capacity(n_stages);
    for _ in 0..n_stages {
        let pool = r.count("pool pixels", u16::MAX as u32, false)?;
        let n_trees = r.count("trees per stage", 10_000, true)?;
        let mut anchors = Vec::with_capacity(pool);
        let mut offsets = Vec::with_capacity(pool);
        for _ in 0..pool {
            let a = r.u32()?;
            if a as usize >= N_POINTS {
                return Err(format!(
                    "pool pixel anchored to landmark {a} (of {N_POINTS})"
                ));
            }
            anchors.push(a as u8);
            offsets.push(Vec2::new(r.f32()?, r.f32()?));
        }
        let mut trees = Vec::with_capacity(n_trees);
        for _ in 0..n_trees {
            let mut splits = Vec::with_capacity(SPLITS);
            for _ in 0..SPLITS {
                let ab = r.u32()?;
                let (a, b) = ((ab & 0xffff) as u16, (ab >> 16) as u16);
                if a as usize >= pool || b as usize >= pool {
                    return Err(format!("a split reads pool pixels {a}, {b} of {pool}"));
                }
                splits.push(Split {
                    a,
                    b,
                    threshold: r.f32()?,
                });
            }
            trees.push(Tree {
                splits,
                leaf_scales: r.f32s(LEAVES)?,
                leaves: r.i8s(LEAVES * 2 * N_POINTS)?,
            });
        }
        stages.push(TreeStage {
            anchors,
            offsets,
            trees,
        });
    }
    Ok(Some(Forest { reference, stages }))
}

/// A shape every transform is computed from must have a finite, nonzero size: with all its
/// points at one place (or sums that overflow) the search would divide by zero.
fn check_extent(s: &Shape, what: &str) -> std::result::Result<(), String> {
    let r = s.rms_radius();
    if !(r.is_finite() && r > 1e-6) {
        return Err(format!("{what} is degenerate (RMS radius {r})"));
    }
    Ok(())
}
