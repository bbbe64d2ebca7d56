//! The 3D face model that non-rigid structure from motion produces and the per-frame fit uses:
//! a mean shape S₀ and deformation bases S₁..S_m over the 68 landmarks.
//!
//! Axes follow the camera (OpenCV convention): x toward image right, y toward image down, z away
//! from the camera, so that under the identity rotation the face looks straight at the camera and
//! the nose tip has the smallest z. Units are centimetres.

use crate::error::{Error, Result};
use crate::io::binio::{Reader, Writer};
use crate::shape::N_POINTS;
use glam::Vec3;
use nalgebra::DMatrix;
use std::path::Path;

/// 68 points in 3D.
pub type Shape3 = [Vec3; N_POINTS];

#[derive(Clone, Debug, PartialEq)]
pub struct FaceModel3d {
    /// S₀, centred on its centroid.
    pub mean: Shape3,
    /// S₁..S_m, ordered by the variance they explain (largest first; in a skull-anchored model,
    /// see `bases::Options::skull_anchor`, the order they had before the anchor).
    pub bases: Vec<Shape3>,
    /// The variance of each basis coefficient over the data the model was built from.
    pub variances: Vec<f32>,
    /// Where the model came from, in words (data, method, date), stored in the file.
    pub provenance: String,
}

impl FaceModel3d {
    /// A 3D face model by PCA of `shapes`, each centred on its centroid: S₀ their mean, S₁..S_m
    /// the top principal directions (unit norm over the 204 coordinates), variances the PCA
    /// eigenvalues (cm²).
    pub fn pca(shapes: &[Shape3], m: usize, provenance: String) -> FaceModel3d {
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

    pub fn num_bases(&self) -> usize {
        self.bases.len()
    }

    /// S₀ + Σᵢ pᵢ Sᵢ over the first `coeffs.len()` bases.
    pub fn shape(&self, coeffs: &[f32]) -> Shape3 {
        let mut s = self.mean;
        for (b, &p) in self.bases.iter().zip(coeffs) {
            for (v, d) in s.iter_mut().zip(b.iter()) {
                *v += p * *d;
            }
        }
        s
    }
}

/// The 8 bytes every 3D face model file starts with.
pub const MAGIC: [u8; 8] = *b"FTFACE3D";
/// The format version this build writes and reads.
pub const FORMAT_VERSION: u32 = 1;
/// At most this many bases in a file (a guard against allocating from a corrupt count).
pub const MAX_BASES: u32 = 1024;

/// The default model shipped in `assets/`, built by `facetrace build-bases` (see its provenance
/// string and the README).
static DEFAULT_MODEL: &[u8] = include_bytes!("../assets/bases.ftb");

/// The 3D model embedded in the binary (`assets/bases.ftb`): 20 bases built from the 300-W
/// training annotations by the robust NRSfM method.
pub fn default_model() -> FaceModel3d {
    FaceModel3d::from_bytes_named(DEFAULT_MODEL, Path::new("<embedded bases.ftb>"))
        .expect("the embedded 3D face model is valid (checked by tests/nrsfm.rs)")
}

/// 32-bit FNV-1a, the file's checksum (catches flipped bytes that still parse).
fn fnv1a(bytes: &[u8]) -> u32 {
    bytes.iter().fold(0x811C_9DC5u32, |h, &b| {
        (h ^ b as u32).wrapping_mul(0x0100_0193)
    })
}

impl FaceModel3d {
    /// The file image. Layout (little-endian): magic `FTFACE3D`, u32 version, u32 points (68),
    /// u32 bases m, u32 length + UTF-8 provenance, 68·3 f32 mean (x, y, z per point), m·68·3
    /// f32 bases, m f32 variances, u32 FNV-1a checksum of everything before it.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        self.validate(Path::new("<memory>"))?;
        let mut w = Writer::new(&MAGIC, FORMAT_VERSION);
        w.u32(N_POINTS as u32);
        w.u32(self.bases.len() as u32);
        w.str(&self.provenance);
        let flat = |s: &Shape3| s.iter().flat_map(|p| p.to_array()).collect::<Vec<f32>>();
        w.f32s(&flat(&self.mean));
        for b in &self.bases {
            w.f32s(&flat(b));
        }
        w.f32s(&self.variances);
        let sum = fnv1a(&w.bytes);
        w.u32(sum);
        Ok(w.bytes)
    }

    /// Reads a model from its file image (e.g. `include_bytes!`).
    pub fn from_bytes(bytes: &[u8]) -> Result<FaceModel3d> {
        FaceModel3d::from_bytes_named(bytes, Path::new("<memory>"))
    }

    /// As [`FaceModel3d::from_bytes`], naming the input `name` in errors.
    pub fn from_bytes_named(bytes: &[u8], name: &Path) -> Result<FaceModel3d> {
        let bad = |msg: String| Error::Model {
            path: name.to_path_buf(),
            kind: "3D face model",
            msg,
        };
        if bytes.len() >= MAGIC.len() && bytes[..MAGIC.len()] != MAGIC {
            return Err(bad(format!(
                "wrong magic {:?} (expected \"FTFACE3D\"); is this a 3D face model?",
                String::from_utf8_lossy(&bytes[..MAGIC.len()])
            )));
        }
        if bytes.len() < MAGIC.len() + 4 {
            return Err(bad(format!(
                "truncated: {} bytes, shorter than the header",
                bytes.len()
            )));
        }
        let mut r = Reader::open(bytes, &MAGIC, FORMAT_VERSION).map_err(bad)?;
        let model = (|| -> std::result::Result<FaceModel3d, String> {
            let n = r.count("point count", N_POINTS as u32, false)?;
            if n != N_POINTS {
                return Err(format!("point count {n}, expected {N_POINTS}"));
            }
            let m = r.count("basis count", MAX_BASES, true)?;
            let provenance = r.str()?;
            let shape = |r: &mut Reader| -> std::result::Result<Shape3, String> {
                let v = r.f32s(3 * N_POINTS)?;
                let mut s = [Vec3::ZERO; N_POINTS];
                for (p, c) in s.iter_mut().zip(v.chunks_exact(3)) {
                    *p = Vec3::new(c[0], c[1], c[2]);
                }
                Ok(s)
            };
            let mean = shape(&mut r)?;
            let bases = (0..m).map(|_| shape(&mut r)).collect::<std::result::Result<Vec<_>, _>>()?;
            let variances = r.f32s(m)?;
            let stored = r.u32()?;
            r.finish()?;
            let actual = fnv1a(&bytes[..bytes.len() - 4]);
            if stored != actual {
                return Err(format!(
                    "checksum mismatch (stored {stored:08x}, contents {actual:08x}): the file is corrupt"
                ));
            }
            Ok(FaceModel3d {
                mean,
                bases,
                variances,
                provenance,
            })
        })()
        .map_err(bad)?;
        model.validate(name)?;
        Ok(model)
    }

    /// Writes the model file.
    pub fn save(&self, path: &Path) -> Result<()> {
        let bytes = self.to_bytes().map_err(|e| match e {
            Error::Model { kind, msg, .. } => Error::Model {
                path: path.to_path_buf(),
                kind,
                msg,
            },
            other => other,
        })?;
        std::fs::write(path, bytes).map_err(|e| Error::io(path, e))
    }

    /// Reads a model file.
    pub fn load(path: &Path) -> Result<FaceModel3d> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        FaceModel3d::from_bytes_named(&bytes, path)
    }

    /// Reads the model file at `path`, or the embedded [`default_model`] without one.
    pub fn load_or_default(path: Option<&Path>) -> Result<FaceModel3d> {
        path.map_or_else(|| Ok(default_model()), FaceModel3d::load)
    }

    /// Checks that a fit may use the first `k` bases.
    pub fn check_k(&self, k: usize) -> Result<()> {
        if k > self.num_bases() {
            return Err(Error::Invalid(format!(
                "k = {k}: the 3D model has only {} bases ({})",
                self.num_bases(),
                self.provenance
            )));
        }
        Ok(())
    }

    /// Consistency that the type cannot express: one variance per basis, all numbers finite,
    /// variances not negative, a mean shape with extent.
    fn validate(&self, name: &Path) -> Result<()> {
        let bad = |msg: String| Error::Model {
            path: name.to_path_buf(),
            kind: "3D face model",
            msg,
        };
        if self.variances.len() != self.bases.len() {
            return Err(bad(format!(
                "{} bases but {} variances",
                self.bases.len(),
                self.variances.len()
            )));
        }
        if self.bases.len() > MAX_BASES as usize {
            return Err(bad(format!(
                "{} bases, at most {MAX_BASES}",
                self.bases.len()
            )));
        }
        if !self.mean.iter().all(|p| p.is_finite()) {
            return Err(bad("the mean shape has a non-finite coordinate".into()));
        }
        let c = self.mean.iter().sum::<Vec3>() / N_POINTS as f32;
        let spread = self.mean.iter().map(|p| p.distance(c)).fold(0.0, f32::max);
        if !(spread.is_finite() && spread > 1e-6) {
            return Err(bad(format!(
                "the mean shape is degenerate (its points lie within {spread} of their centroid)"
            )));
        }
        if let Some(k) = self
            .bases
            .iter()
            .position(|b| !b.iter().all(|p| p.is_finite()))
        {
            return Err(bad(format!("basis {k} has a non-finite coordinate")));
        }
        if let Some(k) = self
            .variances
            .iter()
            .position(|v| !(v.is_finite() && *v >= 0.0))
        {
            return Err(bad(format!(
                "variance {k} is {} (must be finite and ≥ 0)",
                self.variances[k]
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pca_recovers_the_direction_the_shapes_vary_along() {
        let base: Shape3 = std::array::from_fn(|i| Vec3::new(i as f32, (i % 7) as f32, 0.5));
        // Zero mean: the model centres each shape.
        let dir: Shape3 =
            std::array::from_fn(|i| Vec3::new(0.0, 0.0, if i % 2 == 0 { 1.0 } else { -1.0 }));
        let shapes: Vec<Shape3> = (0..20)
            .map(|t| {
                let a = (t as f32 - 9.5) * 0.1;
                std::array::from_fn(|i| base[i] + a * dir[i])
            })
            .collect();
        let m = FaceModel3d::pca(&shapes, 2, "test".into());
        assert_eq!(m.num_bases(), 2);
        // The first basis is ±dir, normalised; the second carries no variance.
        let norm = dir.iter().map(|v| v.length_squared()).sum::<f32>().sqrt();
        let dot: f32 = m.bases[0].iter().zip(&dir).map(|(b, d)| b.dot(*d)).sum();
        assert!(
            (dot.abs() / norm - 1.0).abs() < 1e-4,
            "{dot} against {norm}"
        );
        assert!(m.variances[0] > 0.0 && m.variances[1] < 1e-6 * m.variances[0]);
    }
}
