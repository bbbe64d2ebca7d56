//! The point distribution model: generalised Procrustes alignment of the training shapes, PCA of
//! the aligned shapes, and the projection of a found shape onto the model (paper eq. 1).

use crate::error::{Error, Result};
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

    /// The inverse transform. `a` must be nonzero: a similarity of scale 0 (what [`align`] gives
    /// onto a shape with all its points at one place) has none, and its inverse is not finite.
    pub fn inverse(&self) -> Similarity {
        let inv_a = Vec2::new(self.a.x, -self.a.y) / self.a.length_squared();
        Similarity {
            a: inv_a,
            t: -inv_a.rotate(self.t),
        }
    }
}

/// The least-squares similarity taking `from` onto `to`, with per-point weights.
///
/// Degenerate input gives a finite answer, never NaN: `from` with all its (weighted) points at
/// one place gives the translation between the centroids; `to` with all its points at one place
/// gives scale 0 onto that point (which has no inverse); a non-finite point or weight in either,
/// or coordinates so large that the sums overflow f32 (beyond about 1e18), give
/// [`Similarity::IDENTITY`].
pub fn align(from: &Shape, to: &Shape, weights: Option<&[f32; N_POINTS]>) -> Similarity {
    if !from.is_finite()
        || !to.is_finite()
        || weights.is_some_and(|w| !w.iter().all(|v| v.is_finite()))
    {
        return Similarity::IDENTITY;
    }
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
    // Spread at the level of the centroid's rounding is no extent: a shape of coinciding points.
    let spread = (norm / total).sqrt();
    let sim = if norm < 1e-12 || spread <= 1e-5 * cf.abs().max_element() {
        Similarity {
            a: Vec2::X,
            t: ct - cf,
        }
    } else {
        let a = Vec2::new(dot, cross) / norm;
        Similarity {
            a,
            t: ct - a.rotate(cf),
        }
    };
    if norm.is_finite()
        && dot.is_finite()
        && cross.is_finite()
        && sim.a.is_finite()
        && sim.t.is_finite()
    {
        sim
    } else {
        Similarity::IDENTITY
    }
}

/// The shape centred on its centroid and scaled to unit Frobenius norm. A shape with all its
/// points at one place comes back as the zero shape; a non-finite one stays non-finite (check
/// [`Shape::is_finite`], or use [`procrustes`], which reports both).
pub fn normalised(s: &Shape) -> Shape {
    let c = s.centroid();
    let mut out = *s;
    for p in out.0.iter_mut() {
        *p -= c;
    }
    let norm = out.0.iter().map(|p| p.length_squared()).sum::<f32>().sqrt();
    // What is left of coinciding points after subtracting the centroid is its rounding.
    if norm > 0.0 && norm > 1e-5 * (N_POINTS as f32).sqrt() * c.abs().max_element() {
        for p in out.0.iter_mut() {
            *p /= norm;
        }
    } else if norm.is_finite() {
        out = Shape::default();
    }
    out
}

/// Generalised Procrustes alignment: every shape rotated, scaled and translated onto a common
/// mean (centred, unit norm), iterated until the mean stops moving. Returns the aligned shapes
/// and their mean.
///
/// Errors: [`Error::Numeric`] for no shapes, or a shape with a non-finite point, with all its
/// points at one place (it has no orientation or scale to align) or too large for f32 sums.
pub fn procrustes(shapes: &[Shape]) -> Result<(Vec<Shape>, Shape)> {
    let bad = |msg: String| Error::Numeric {
        stage: "Procrustes alignment",
        msg,
    };
    if shapes.is_empty() {
        return Err(bad("no shapes to align".into()));
    }
    for (k, s) in shapes.iter().enumerate() {
        if !s.is_finite() {
            return Err(bad(format!("shape {k} has a non-finite point")));
        }
        // Relative to the coordinates' size, so that tiny but real shapes still pass.
        let size =
            s.0.iter()
                .map(|p| p.abs().max_element())
                .fold(0.0, f32::max);
        if !s.rms_radius().is_finite() {
            return Err(bad(format!(
                "shape {k} has coordinates too large to align (up to {size:e})"
            )));
        }
        if s.rms_radius() <= 1e-6 * size.max(1e-30) {
            return Err(bad(format!(
                "shape {k} has all its points at one place (RMS radius {})",
                s.rms_radius()
            )));
        }
    }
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
    Ok((aligned, mean))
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
    ///
    /// Errors: [`Error::Numeric`] for no shapes or a non-finite point (the eigen-solver would
    /// not converge on NaN).
    pub fn train(aligned: &[Shape], mean: &Shape, keep: f64) -> Result<(ShapeModel, Vec<f64>)> {
        let bad = |msg: String| Error::Numeric {
            stage: "shape model (PCA)",
            msg,
        };
        if aligned.is_empty() {
            return Err(bad("no shapes to train on".into()));
        }
        if !mean.is_finite() {
            return Err(bad("the mean shape has a non-finite point".into()));
        }
        if let Some(k) = aligned.iter().position(|s| !s.is_finite()) {
            return Err(bad(format!("shape {k} has a non-finite point")));
        }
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
        Ok((
            ShapeModel {
                mean: *mean,
                modes,
                eigenvalues,
            },
            shares,
        ))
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
    ///
    /// A target with a non-finite point, or with all its points at one place, has no shape to
    /// recover: the result is `b = 0` and the target itself, never NaN made here.
    pub fn project(
        &self,
        target: &Shape,
        weights: Option<&[f32; N_POINTS]>,
        limit: f32,
    ) -> ModelFit {
        let mut b = vec![0.0f32; self.modes.len()];
        let mut clamped = 0;
        for _ in 0..3 {
            let x = self.instance(&b);
            let pose = align(&x, target, weights);
            let inv = pose.inverse();
            if !(target.is_finite() && inv.a.is_finite() && inv.t.is_finite()) {
                return ModelFit {
                    shape: *target,
                    pose,
                    b: vec![0.0; self.modes.len()],
                    clamped: 0,
                };
            }
            // Target in model coordinates, projected into the tangent space of the mean so
            // that scale changes are not mistaken for shape changes.
            let y = inv.apply_shape(target);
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
        ModelFit {
            shape: pose.apply_shape(&x),
            pose,
            b,
            clamped,
        }
    }
}

/// The shape model's best match to a target shape ([`ShapeModel::project`]).
#[derive(Clone, Debug)]
pub struct ModelFit {
    pub shape: Shape,
    pub pose: Similarity,
    pub b: Vec<f32>,
    pub clamped: usize,
}
