//! The point distribution model: generalised Procrustes alignment of the training shapes, PCA of
//! the aligned shapes, and the projection of a found shape onto the model (paper eq. 1).

use crate::shape::{Shape, N_POINTS};
use glam::Vec2;

/// A similarity transform `p -> a ⊙ p + t`, with `a = s (cos θ, sin θ)` acting as a complex number.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Similarity {
    pub a: Vec2,
    pub t: Vec2,
}

impl Similarity {
    pub const IDENTITY: Similarity = Similarity {
        a: Vec2::X,
        t: Vec2::ZERO,
    };

    pub fn scale(&self) -> f32 {
        self.a.length()
    }

    pub fn apply(&self, p: Vec2) -> Vec2 {
        self.a.rotate(p) + self.t
    }

    pub fn apply_shape(&self, s: &Shape) -> Shape {
        let mut out = *s;
        for p in out.0.iter_mut() {
            *p = self.apply(*p);
        }
        out
    }

    pub fn inverse(&self) -> Similarity {
        let inv_a = Vec2::new(self.a.x, -self.a.y) / self.a.length_squared();
        Similarity {
            a: inv_a,
            t: -inv_a.rotate(self.t),
        }
    }
}

/// The least-squares similarity taking `from` onto `to`, with per-point weights.
pub fn align(from: &Shape, to: &Shape, weights: Option<&[f32; N_POINTS]>) -> Similarity {
    let w = |i: usize| weights.map_or(1.0, |w| w[i]);
    let total: f32 = (0..N_POINTS).map(w).sum::<f32>().max(1e-12);
    let cf = (0..N_POINTS).map(|i| from[i] * w(i)).sum::<Vec2>() / total;
    let ct = (0..N_POINTS).map(|i| to[i] * w(i)).sum::<Vec2>() / total;
    let (mut dot, mut cross, mut norm) = (0.0, 0.0, 0.0);
    for i in 0..N_POINTS {
        let f = from[i] - cf;
        let t = to[i] - ct;
        dot += w(i) * f.dot(t);
        cross += w(i) * f.perp_dot(t);
        norm += w(i) * f.length_squared();
    }
    if norm < 1e-12 {
        return Similarity {
            a: Vec2::X,
            t: ct - cf,
        };
    }
    let a = Vec2::new(dot, cross) / norm;
    Similarity {
        a,
        t: ct - a.rotate(cf),
    }
}

/// The shape centred on its centroid and scaled to unit Frobenius norm.
pub fn normalised(s: &Shape) -> Shape {
    let c = s.centroid();
    let mut out = *s;
    for p in out.0.iter_mut() {
        *p -= c;
    }
    let norm = out.0.iter().map(|p| p.length_squared()).sum::<f32>().sqrt();
    if norm > 0.0 {
        for p in out.0.iter_mut() {
            *p /= norm;
        }
    }
    out
}

/// Generalised Procrustes alignment: every shape rotated, scaled and translated onto a common
/// mean (centred, unit norm), iterated until the mean stops moving. Returns the aligned shapes
/// and their mean.
pub fn procrustes(shapes: &[Shape]) -> (Vec<Shape>, Shape) {
    let mut mean = normalised(&shapes[0]);
    let mut aligned: Vec<Shape> = shapes.to_vec();
    for _ in 0..20 {
        for (a, s) in aligned.iter_mut().zip(shapes) {
            *a = align(s, &mean, None).apply_shape(s);
        }
        // Re-normalise the new mean and keep its orientation tied to the old one, so the
        // iteration cannot drift in rotation or shrink.
        let raw = normalised(&crate::shape::mean_shape(&aligned));
        let new_mean = align(&raw, &mean, None).apply_shape(&raw);
        let new_mean = normalised(&new_mean);
        let moved = new_mean.mean_distance(&mean);
        mean = new_mean;
        if moved < 1e-7 {
            break;
        }
    }
    for (a, s) in aligned.iter_mut().zip(shapes) {
        *a = align(s, &mean, None).apply_shape(s);
    }
    (aligned, mean)
}

/// PCA of aligned shapes: `x ≈ mean + Σ bⱼ φⱼ`.
#[derive(Clone, Debug, PartialEq)]
pub struct ShapeModel {
    /// Centred, unit-norm mean shape.
    pub mean: Shape,
    /// Orthonormal modes φⱼ (interleaved x, y), largest variance first.
    pub modes: Vec<[f32; 2 * N_POINTS]>,
    /// Variance λⱼ of each mode's parameter over the training set.
    pub eigenvalues: Vec<f32>,
}

impl ShapeModel {
    /// Trains on Procrustes-aligned shapes, keeping the modes that explain `keep` (e.g. 0.98) of
    /// the variance. Also returns the variance share of each kept mode.
    pub fn train(aligned: &[Shape], mean: &Shape, keep: f64) -> (ShapeModel, Vec<f64>) {
        let d = 2 * N_POINTS;
        let mean_flat = mean.to_flat();
        let mut cov = nalgebra::DMatrix::<f64>::zeros(d, d);
        for s in aligned {
            let flat = s.to_flat();
            let x = nalgebra::DVector::from_iterator(
                d,
                flat.iter()
                    .zip(mean_flat.iter())
                    .map(|(a, m)| (a - m) as f64),
            );
            cov.ger(1.0, &x, &x, 1.0);
        }
        cov /= aligned.len().max(2) as f64 - 1.0;
        let eig = nalgebra::SymmetricEigen::new(cov);
        let mut order: Vec<usize> = (0..d).collect();
        order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
        let total: f64 = eig.eigenvalues.iter().map(|v| v.max(0.0)).sum();
        let mut modes = Vec::new();
        let mut eigenvalues = Vec::new();
        let mut shares = Vec::new();
        let mut explained = 0.0;
        for &j in &order {
            if explained >= keep * total {
                break;
            }
            let lambda = eig.eigenvalues[j].max(0.0);
            let mut m = [0.0f32; 2 * N_POINTS];
            for (k, v) in m.iter_mut().enumerate() {
                *v = eig.eigenvectors[(k, j)] as f32;
            }
            modes.push(m);
            eigenvalues.push(lambda as f32);
            shares.push(lambda / total);
            explained += lambda;
        }
        (
            ShapeModel {
                mean: *mean,
                modes,
                eigenvalues,
            },
            shares,
        )
    }

    /// `mean + Σ bⱼ φⱼ` in model coordinates.
    pub fn instance(&self, b: &[f32]) -> Shape {
        let mut flat = self.mean.to_flat();
        for (m, &bj) in self.modes.iter().zip(b) {
            for (f, v) in flat.iter_mut().zip(m.iter()) {
                *f += bj * v;
            }
        }
        Shape::from_flat(&flat)
    }

    /// The parameters `b = Φᵀ (x − mean)` of a shape already in model coordinates.
    pub fn parameters(&self, x: &Shape) -> Vec<f32> {
        let flat = x.to_flat();
        let mean = self.mean.to_flat();
        self.modes
            .iter()
            .map(|m| {
                m.iter()
                    .zip(flat.iter().zip(mean.iter()))
                    .map(|(v, (a, b))| v * (a - b))
                    .sum()
            })
            .collect()
    }

    /// Projects an image-space shape onto the model: finds the pose and the parameters `b`
    /// (each limited to ±`limit`·√λ) whose instance best matches `target`, with optional
    /// per-point weights. Returns the plausible shape in image space, the pose, `b`, and
    /// how many parameters hit their limit.
    pub fn project(
        &self,
        target: &Shape,
        weights: Option<&[f32; N_POINTS]>,
        limit: f32,
    ) -> Projection {
        let mut b = vec![0.0f32; self.modes.len()];
        let mut clamped = 0;
        for _ in 0..3 {
            let x = self.instance(&b);
            let pose = align(&x, target, weights);
            // Target in model coordinates, projected into the tangent space of the mean so
            // that scale changes are not mistaken for shape changes.
            let y = pose.inverse().apply_shape(target);
            let yc = y.centroid();
            let mut yt = y;
            for p in yt.0.iter_mut() {
                *p -= yc;
            }
            let dot: f32 =
                yt.0.iter()
                    .zip(self.mean.0.iter())
                    .map(|(a, m)| a.dot(*m))
                    .sum();
            if dot.abs() > 1e-9 {
                for p in yt.0.iter_mut() {
                    *p /= dot;
                }
            }
            b = self.parameters(&yt);
            clamped = 0;
            for (bj, &l) in b.iter_mut().zip(&self.eigenvalues) {
                let lim = limit * l.sqrt();
                if bj.abs() > lim {
                    *bj = bj.clamp(-lim, lim);
                    clamped += 1;
                }
            }
        }
        let x = self.instance(&b);
        let pose = align(&x, target, weights);
        Projection {
            shape: pose.apply_shape(&x),
            pose,
            b,
            clamped,
        }
    }
}

#[derive(Clone, Debug)]
pub struct Projection {
    pub shape: Shape,
    pub pose: Similarity,
    pub b: Vec<f32>,
    pub clamped: usize,
}
