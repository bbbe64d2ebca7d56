//! The measurement matrix W (2F x 68): each frame's 2D shape, centred on its centroid, as two
//! rows (u, then v). Centring removes the translation T of the weak-perspective camera.

use crate::error::{Error, Result};
use crate::shape::{Shape, N_POINTS};
use glam::{DVec2, Vec2};
use nalgebra::{DMatrix, SymmetricEigen};

/// W and where its rows came from.
#[derive(Clone, Debug, PartialEq)]
pub struct Measurements {
    /// 2F x 68: rows 2f and 2f + 1 are the centred u and v of frame f, pixels.
    pub w: DMatrix<f64>,
    /// For each frame of W, its index in the input (lost frames are skipped).
    pub frames: Vec<usize>,
    /// The centroid subtracted from each frame, pixels.
    pub centroids: Vec<Vec2>,
}

impl Measurements {
    /// Builds W from a sequence of shapes; `None` marks a lost frame, which is skipped.
    /// Errors: a shape with a non-finite coordinate, or with all 68 points at one place
    /// (nothing to reconstruct), naming the frame.
    pub fn from_shapes(shapes: &[Option<Shape>]) -> Result<Measurements> {
        let present: Vec<(usize, &Shape)> = shapes
            .iter()
            .enumerate()
            .filter_map(|(i, s)| s.as_ref().map(|s| (i, s)))
            .collect();
        let mut w = DMatrix::<f64>::zeros(2 * present.len(), N_POINTS);
        let mut frames = Vec::with_capacity(present.len());
        let mut centroids = Vec::with_capacity(present.len());
        for (row, &(index, s)) in present.iter().enumerate() {
            if let Some(j) = s.0.iter().position(|p| !p.is_finite()) {
                return Err(Error::Numeric {
                    stage: "nrsfm",
                    msg: format!(
                        "frame {index}: point {j} has a non-finite coordinate {:?}",
                        s.0[j]
                    ),
                });
            }
            let c = s.0.iter().map(|p| p.as_dvec2()).sum::<DVec2>() / N_POINTS as f64;
            let rms =
                (s.0.iter()
                    .map(|p| (p.as_dvec2() - c).length_squared())
                    .sum::<f64>()
                    / N_POINTS as f64)
                    .sqrt();
            // Relative to the position, so that f32 rounding of a far-away shape still counts.
            if rms.is_nan() || rms <= 1e-6 * (1.0 + c.length()) {
                return Err(Error::Numeric {
                    stage: "nrsfm",
                    msg: format!(
                        "frame {index}: all {N_POINTS} points are at the same place ({c:?})"
                    ),
                });
            }
            for (j, p) in s.0.iter().enumerate() {
                w[(2 * row, j)] = p.x as f64 - c.x;
                w[(2 * row + 1, j)] = p.y as f64 - c.y;
            }
            frames.push(index);
            centroids.push(c.as_vec2());
        }
        Ok(Measurements {
            w,
            frames,
            centroids,
        })
    }

    /// Number of frames F (rows / 2).
    pub fn num_frames(&self) -> usize {
        self.frames.len()
    }

    /// The singular values of W, largest first (min(2F, 68) of them; a centred W has at most
    /// 67 non-zero ones). Without noise, a shape with m bases gives 3(m + 1) non-zero values.
    pub fn singular_values(&self) -> Vec<f64> {
        let (values, _) = right_singular(&self.w);
        values
    }

    /// Frame f as 68 image points, pixels: the centred pairs of [`Measurements::frame`] plus
    /// the centroid taken off.
    pub(crate) fn image_frame(&self, f: usize) -> [DVec2; N_POINTS] {
        let c = self.centroids[f].as_dvec2();
        self.frame(f).map(|p| p + c)
    }

    /// Frame f as 68 (u, v) pairs.
    pub(crate) fn frame(&self, f: usize) -> [DVec2; N_POINTS] {
        let mut out = [DVec2::ZERO; N_POINTS];
        for (j, o) in out.iter_mut().enumerate() {
            *o = DVec2::new(self.w[(2 * f, j)], self.w[(2 * f + 1, j)]);
        }
        out
    }
}

/// Singular values (descending) and right singular vectors (columns, same order) of `w`, from
/// the eigen-decomposition of the 68 x 68 Gram matrix WᵀW: one matrix product over the frames
/// instead of an SVD of the tall W (several times faster for thousands of frames; the squared
/// condition number only blurs values near the noise floor, which is not what they are used for).
pub(crate) fn right_singular(w: &DMatrix<f64>) -> (Vec<f64>, DMatrix<f64>) {
    let n = w.ncols();
    let mut gram = DMatrix::<f64>::zeros(n, n);
    gram.gemm(1.0, &w.transpose(), w, 0.0);
    let eig = SymmetricEigen::new(gram);
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let count = n.min(w.nrows());
    let values = order[..count]
        .iter()
        .map(|&k| eig.eigenvalues[k].max(0.0).sqrt())
        .collect();
    let mut vectors = DMatrix::<f64>::zeros(n, count);
    for (c, &k) in order[..count].iter().enumerate() {
        vectors.set_column(c, &eig.eigenvectors.column(k));
    }
    (values, vectors)
}
