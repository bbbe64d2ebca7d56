//! Fixing the gauge of a factorisation: which combination of bases is the mean, their order
//! and norm, the face's orientation, the depth reflection and the metric scale. Neither W nor
//! the reprojection changes; only the description of the same shapes does.

use super::{Diagnostics, Method, Options, RawFit, Reconstruction};
use crate::error::{Error, Result};
use crate::face3d::FaceModel3d;
use crate::shape::{MIRROR, N_POINTS, OUTER_EYE_CORNERS, SKULL_POINTS};
use glam::{DMat3, DVec3, Vec3};
use nalgebra::{DMatrix, SymmetricEigen};

use super::measurement::Measurements;
use super::rigid::rotation_from_rows;

/// Nose tip, the point that must face the camera.
const NOSE_TIP: usize = 30;

/// A factorisation's description while its gauge is fixed: shapes flat and point-major (x, y, z
/// of each point in turn), the bases the columns of a dim x m matrix.
struct Description {
    mean: Vec<f64>,
    bases: DMatrix<f64>,
    variances: Vec<f64>,
    /// Per frame, one coefficient per basis.
    coeffs: Vec<Vec<f64>>,
    rotations: Vec<DMat3>,
    scales: Vec<f64>,
}

impl Description {
    fn basis(&self, k: usize) -> &[f64] {
        let dim = self.bases.nrows();
        &self.bases.as_slice()[k * dim..(k + 1) * dim]
    }

    /// Point `j` of frame `f`'s shape, S₀ + Σ pₖ Sₖ.
    fn point(&self, f: usize, j: usize) -> DVec3 {
        let mut p = point(&self.mean, j);
        for (k, &zk) in self.coeffs[f].iter().enumerate() {
            p += zk * point(self.basis(k), j);
        }
        p
    }
}

/// Point `j` of a flat point-major shape.
fn point(s: &[f64], j: usize) -> DVec3 {
    DVec3::new(s[3 * j], s[3 * j + 1], s[3 * j + 2])
}

/// Fixes the gauge of `raw`, step by step, and describes the result in `diag`.
pub(super) fn finish(
    w: &Measurements,
    raw: RawFit,
    method: Method,
    opts: &Options,
    mut diag: Diagnostics,
) -> Result<Reconstruction> {
    let mut d = principal_axes(&raw);
    // The paper's method keeps its bases as factorised, as the paper does (its null-space
    // completion's bases are far from real deformations, e3D 0.3–0.7 on ICT, so their turns are
    // not small and the first-order hand-over of the anchor fails).
    if opts.skull_anchor && method == Method::Robust && !d.variances.is_empty() {
        let turn_deg = anchor(&mut d)?;
        diag.notes.push(format!(
            "skull anchor: the bases' turn of the skull points, {turn_deg:.2}° RMS over the \
             frames, moved into the frames' rotations"
        ));
    }
    diag.reflected = orient(&mut d)?;
    metric_scale(&mut d, opts.eye_distance_cm)?;
    describe(&d, w, &mut diag);
    let finite = d.mean.iter().all(|x| x.is_finite())
        && d.bases.iter().all(|x| x.is_finite())
        && d.coeffs.iter().all(|z| z.iter().all(|x| x.is_finite()))
        && d.scales.iter().all(|s| s.is_finite())
        && d.variances.iter().all(|v| v.is_finite());
    if !finite {
        return Err(Error::Numeric {
            stage: "nrsfm",
            msg: format!("the {method} method produced non-finite numbers"),
        });
    }
    let m = d.variances.len();
    let provenance = if opts.provenance.is_empty() {
        format!(
            "facetrace nrsfm {} method, {} bases, {} frames",
            method.name(),
            m,
            d.rotations.len()
        )
    } else {
        opts.provenance.clone()
    };
    let to_shape = |s: &[f64]| -> [Vec3; N_POINTS] {
        let mut out = [Vec3::ZERO; N_POINTS];
        for (o, p) in out.iter_mut().zip(s.chunks_exact(3)) {
            *o = Vec3::new(p[0] as f32, p[1] as f32, p[2] as f32);
        }
        out
    };
    Ok(Reconstruction {
        model: FaceModel3d {
            mean: to_shape(&d.mean),
            bases: (0..m).map(|k| to_shape(d.basis(k))).collect(),
            variances: d.variances.iter().map(|&v| v as f32).collect(),
            provenance,
        },
        method,
        frames: w.frames.clone(),
        rotations: d.rotations.iter().map(|r| r.as_mat3()).collect(),
        scales: d.scales.iter().map(|&s| s as f32).collect(),
        coefficients: d
            .coeffs
            .iter()
            .map(|z| z.iter().map(|&x| x as f32).collect())
            .collect(),
        diagnostics: diag,
    })
}

/// Step 1: the mean of the per-frame shapes becomes S₀; the bases become the principal axes of
/// the shapes' spread about it (covariance of the coefficients, plus the EM posterior's),
/// ordered by variance, of unit norm.
fn principal_axes(raw: &RawFit) -> Description {
    let frames = raw.rotations.len();
    let m = raw.bases.len();
    let dim = 3 * N_POINTS;
    let flat =
        |s: &[DVec3; N_POINTS]| -> Vec<f64> { s.iter().flat_map(|p| p.to_array()).collect() };
    let mut zbar = vec![0.0; m];
    for z in &raw.coeffs {
        for (a, b) in zbar.iter_mut().zip(z) {
            *a += b / frames as f64;
        }
    }
    let mut cov = DMatrix::<f64>::zeros(m, m);
    for z in &raw.coeffs {
        for k in 0..m {
            for l in 0..m {
                cov[(k, l)] += (z[k] - zbar[k]) * (z[l] - zbar[l]) / frames as f64;
            }
        }
    }
    if let Some(c) = &raw.coeff_cov {
        cov += c;
    }
    let mut mean = flat(&raw.mean);
    for (k, b) in raw.bases.iter().enumerate() {
        for (x, y) in mean.iter_mut().zip(flat(b)) {
            *x += zbar[k] * y;
        }
    }
    centre(&mut mean);
    // V (dim x m), centred: translation of a 3D shape is not observed.
    let mut v = DMatrix::<f64>::zeros(dim, m);
    for (k, b) in raw.bases.iter().enumerate() {
        let mut col = flat(b);
        centre(&mut col);
        for (i, x) in col.into_iter().enumerate() {
            v[(i, k)] = x;
        }
    }
    let (bases, variances, coeff_map) = if m > 0 {
        let qr = v.clone().qr();
        let (q, r) = (qr.q(), qr.r());
        let inner = &r * &cov * r.transpose();
        let eig = SymmetricEigen::new(inner);
        let mut order: Vec<usize> = (0..m).collect();
        order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
        let mut u = DMatrix::<f64>::zeros(m, m);
        for (c, &k) in order.iter().enumerate() {
            u.set_column(c, &eig.eigenvectors.column(k));
        }
        let bases = &q * &u; // dim x m, orthonormal columns
        let variances: Vec<f64> = order.iter().map(|&k| eig.eigenvalues[k].max(0.0)).collect();
        // New coefficients p = Uᵀ R (z − z̄).
        let map = u.transpose() * r;
        (bases, variances, map)
    } else {
        (DMatrix::zeros(dim, 0), Vec::new(), DMatrix::zeros(0, 0))
    };
    let coeffs = raw
        .coeffs
        .iter()
        .map(|z| {
            let dz = nalgebra::DVector::from_iterator(m, z.iter().zip(&zbar).map(|(a, b)| a - b));
            (&coeff_map * dz).iter().copied().collect()
        })
        .collect();
    Description {
        mean,
        bases,
        variances,
        coeffs,
        rotations: raw.rotations.clone(),
        scales: raw.scales.clone(),
    }
}

/// Step 2, the skull anchor ([`Options::skull_anchor`]): each basis loses the turn it gives the
/// skull points, and each frame's rotation takes up its coefficients' share of those turns, so
/// that to first order the frames' shapes in the camera stay where they were. Basis by basis,
/// so that the first k bases and a rotation reach the same shapes as before for every k; each
/// is scaled back to unit norm. Returns the RMS turn moved into the rotations, degrees.
fn anchor(d: &mut Description) -> Result<f64> {
    let turns = anchor_on_skull(&d.mean, &mut d.bases)?;
    let mut total_sq = 0.0;
    for (r, p) in d.rotations.iter_mut().zip(&d.coeffs) {
        let omega: DVec3 = turns.iter().zip(p).map(|(w, p)| *w * *p).sum();
        total_sq += omega.length_squared();
        if let Some(axis) = omega.try_normalize() {
            *r *= DMat3::from_axis_angle(axis, omega.length());
        }
    }
    for k in 0..d.variances.len() {
        let norm = d.bases.column(k).norm();
        if norm > 0.0 {
            d.bases.column_mut(k).unscale_mut(norm);
            d.variances[k] *= norm * norm;
            d.coeffs.iter_mut().for_each(|p| p[k] *= norm);
        }
    }
    Ok((total_sq / d.rotations.len().max(1) as f64)
        .sqrt()
        .to_degrees())
}

/// Steps 3 and 4: the canonical upright frontal frame (see [`face_axes`]), then the depth
/// reflection: after turning, the nose tip must be nearer the camera than the face's centroid
/// (which is the origin). Returns whether the model was reflected.
fn orient(d: &mut Description) -> Result<bool> {
    let (x_axis, y_axis) = face_axes(&d.mean)?;
    let c = rotation_from_rows(x_axis, y_axis);
    let reflect = (c * point(&d.mean, NOSE_TIP)).z > 0.0;
    let flip = if reflect {
        DMat3::from_diagonal(DVec3::new(1.0, 1.0, -1.0))
    } else {
        DMat3::IDENTITY
    };
    let t = flip * c; // model-space change: p' = T p
    let apply = |s: &mut [f64]| {
        for p in s.chunks_exact_mut(3) {
            let q = t * DVec3::new(p[0], p[1], p[2]);
            p.copy_from_slice(&q.to_array());
        }
    };
    apply(&mut d.mean);
    apply(d.bases.as_mut_slice());
    // W_f = s R P S = s (R Tᵀ)(T P S): the camera rows follow with T's inverse (its transpose,
    // as T is orthogonal). The third row is rebuilt so that each stays a proper rotation.
    for r in d.rotations.iter_mut() {
        let rt = *r * t.transpose();
        *r = rotation_from_rows(rt.row(0), rt.row(1));
    }
    Ok(reflect)
}

/// Step 5, metric scale: the mean outer-eye-corner distance over the frames becomes
/// `eye_distance_cm`.
fn metric_scale(d: &mut Description, eye_distance_cm: f64) -> Result<()> {
    let frames = d.rotations.len();
    let (a, b) = OUTER_EYE_CORNERS;
    let eye = (0..frames)
        .map(|f| d.point(f, a).distance(d.point(f, b)) / frames as f64)
        .sum::<f64>();
    if !(eye.is_finite() && eye > 0.0) {
        return Err(Error::Numeric {
            stage: "nrsfm",
            msg: format!("the reconstructed eye-corner distance is {eye}"),
        });
    }
    let k = eye_distance_cm / eye;
    d.mean.iter_mut().for_each(|x| *x *= k);
    for z in d.coeffs.iter_mut() {
        z.iter_mut().for_each(|x| *x *= k);
    }
    d.variances.iter_mut().for_each(|v| *v = *v * k * k);
    d.scales.iter_mut().for_each(|s| *s /= k);
    Ok(())
}

/// The diagnostics of the final description: each basis's share of the variance, the notes of
/// [`degenerate`], and the reprojection RMS against W.
fn describe(d: &Description, w: &Measurements, diag: &mut Diagnostics) {
    let frames = d.rotations.len();
    let total: f64 = d.variances.iter().sum();
    diag.variance_share = d
        .variances
        .iter()
        .map(|v| if total > 0.0 { v / total } else { 0.0 })
        .collect();
    let mean_scale2 = d.scales.iter().map(|s| s * s).sum::<f64>() / frames.max(1) as f64;
    let bases: Vec<Vec<f64>> = (0..d.variances.len())
        .map(|k| d.basis(k).to_vec())
        .collect();
    diag.notes.extend(degenerate(
        &d.mean,
        &bases,
        &d.variances,
        mean_scale2,
        &diag.singular_values,
        frames,
    ));
    let mut sq = 0.0;
    for f in 0..frames {
        let r = d.rotations[f];
        let (r1, r2) = (r.row(0), r.row(1));
        for (j, o) in w.frame(f).iter().enumerate() {
            let p = d.point(f, j);
            let du = o.x - d.scales[f] * r1.dot(p);
            let dv = o.y - d.scales[f] * r2.dot(p);
            sq += du * du + dv * dv;
        }
    }
    diag.reprojection_rms_px = (sq / (frames * N_POINTS) as f64).sqrt();
}

/// A shape whose third extent (singular value of its centred points) is below this share of its
/// first has rank below 3 in 3D: a face's S₀ has 0.3–0.6, a real basis 0.08 or more.
const FLAT: f64 = 0.05;

/// How far a basis's variance may exceed the non-rigid motion W holds: seen through the
/// frames' scales, a basis's variance (cm²) is at most all of W's energy past its first three
/// singular values, per frame, unless it lies in depth, which the views do not fix. Real bases
/// reach about 1.5 times that (depth is hidden in frontal views); the paper's null-space
/// completion on franck's track about 10⁴ times.
const SPECTRUM_MARGIN: f64 = 10.0;

/// Notes on what no face has: S₀ or a basis of rank below 3 in 3D, and a basis with more
/// variance than W's spectrum allows. `mean` and `bases` are point-major (cm), `scale2` the
/// frames' mean squared scale (px²/cm²), `singular_values` those of W.
fn degenerate(
    mean: &[f64],
    bases: &[Vec<f64>],
    variances: &[f64],
    scale2: f64,
    singular_values: &[f64],
    frames: usize,
) -> Vec<String> {
    let mut notes = Vec::new();
    let flat = |name: &str, s: &[f64], notes: &mut Vec<String>| {
        let e = extents(s);
        if e[2] < FLAT * e[0] {
            let what = if e[1] >= FLAT * e[0] {
                "flat"
            } else {
                "a line"
            };
            notes.push(format!(
                "{name} is {what}: its extents are {:.2}, {:.2} and {:.2} (rank below 3 in 3D)",
                e[0], e[1], e[2]
            ));
        }
    };
    flat("S₀", mean, &mut notes);
    let nonrigid =
        singular_values.iter().skip(3).map(|s| s * s).sum::<f64>() / frames.max(1) as f64;
    for (k, (b, v)) in bases.iter().zip(variances).enumerate() {
        let name = format!("S{}", k + 1);
        flat(&name, b, &mut notes);
        let seen = v * scale2;
        if seen > SPECTRUM_MARGIN * nonrigid {
            notes.push(format!(
                "{name}'s variance ({v:.3} cm², {seen:.0} px² per frame through the frames' \
                 scales) is {:.0} times all the non-rigid motion in W's spectrum ({nonrigid:.0} \
                 px² per frame): it lies in depth, which the views do not fix",
                seen / nonrigid.max(f64::MIN_POSITIVE)
            ));
        }
    }
    notes
}

/// The singular values of a centred point-major shape (its extents along its principal
/// axes), largest first.
fn extents(s: &[f64]) -> [f64; 3] {
    let mut cov = nalgebra::Matrix3::<f64>::zeros();
    let n = (s.len() / 3) as f64;
    let c: DVec3 = s
        .chunks_exact(3)
        .map(|p| DVec3::new(p[0], p[1], p[2]))
        .sum::<DVec3>()
        / n;
    for p in s.chunks_exact(3) {
        let d = nalgebra::Vector3::new(p[0] - c.x, p[1] - c.y, p[2] - c.z);
        cov += d * d.transpose();
    }
    let mut e: Vec<f64> = cov
        .symmetric_eigenvalues()
        .iter()
        .map(|v| v.max(0.0).sqrt())
        .collect();
    e.sort_by(|a, b| b.total_cmp(a));
    [e[0], e[1], e[2]]
}

/// The eye corners (outer and inner, both eyes) and the mouth corners.
const EYE_CORNERS: [usize; 4] = [36, 39, 42, 45];
const MOUTH_CORNERS: [usize; 2] = [48, 54];

/// The axes (x, y) of the model frame, for a centred S₀ (point-major), z = x × y:
/// - x, the normal of S₀'s plane of left-right symmetry, toward the face's left (image right
///   for a face looking at the camera): the reflection `I − 2 x xᵀ` that best maps each point
///   onto its mirror partner ([`MIRROR`]) in least squares. That plane passes through the
///   centroid, so it is x = 0. For a symmetric S₀ x is also the eye line.
/// - y, down the face: from the eye corners' centre to the mouth corners' centre, made
///   orthogonal to x. Frontal pitch is therefore the plane through the eye corners and the
///   mouth corners facing the camera (z, its normal, along the line of sight). A plane
///   through whole eyes and lips would tilt by some 10°: the lips stand in front of the mouth
///   corners.
fn face_axes(mean: &[f64]) -> Result<(DVec3, DVec3)> {
    let pt = |j: usize| DVec3::new(mean[3 * j], mean[3 * j + 1], mean[3 * j + 2]);
    // Σ ‖H p_j − p_M(j)‖² = const + 4 xᵀ K x with K the symmetric part of Σ p_M(j) p_jᵀ:
    // x is K's eigenvector of least eigenvalue.
    let mut k = nalgebra::Matrix3::<f64>::zeros();
    for (j, &mj) in MIRROR.iter().enumerate() {
        let (p, q) = (pt(j), pt(mj));
        for a in 0..3 {
            for b in 0..3 {
                k[(a, b)] += 0.5 * (q[a] * p[b] + p[a] * q[b]);
            }
        }
    }
    let eig = k.symmetric_eigen();
    let i = eig.eigenvalues.imin();
    let e = eig.eigenvectors.column(i);
    let mut x_axis = DVec3::new(e[0], e[1], e[2]);
    let eye_line = pt(OUTER_EYE_CORNERS.1) - pt(OUTER_EYE_CORNERS.0);
    if x_axis.dot(eye_line) < 0.0 {
        x_axis = -x_axis;
    }
    if !(x_axis.is_finite() && x_axis.dot(eye_line) > 0.0) {
        return Err(Error::Numeric {
            stage: "nrsfm",
            msg: "the reconstruction has no left-right symmetry plane across the eyes".into(),
        });
    }
    let centre =
        |points: &[usize]| points.iter().map(|&j| pt(j)).sum::<DVec3>() / points.len() as f64;
    let down = centre(&MOUTH_CORNERS) - centre(&EYE_CORNERS);
    let Some(y_axis) = (down - down.dot(x_axis) * x_axis).try_normalize() else {
        return Err(Error::Numeric {
            stage: "nrsfm",
            msg: "the reconstructed eyes and mouth are not apart".into(),
        });
    };
    Ok((x_axis, y_axis))
}

/// Takes out of each column of `v` (a basis, point-major, centred) the rigid motion
/// `ω × S₀ + t` that best matches it on the skull points ([`SKULL_POINTS`]) in least squares,
/// then centres it again; returns each column's ω (radians per unit coefficient). `mean` is
/// the centred S₀. Whatever remains moves the skull points without turning them.
fn anchor_on_skull(mean: &[f64], v: &mut DMatrix<f64>) -> Result<Vec<DVec3>> {
    let n = SKULL_POINTS.len();
    // Rows of ω × s and of t for one point: ω × s = −[s]ₓ ω.
    let mut a = DMatrix::<f64>::zeros(3 * n, 6);
    for (r, &j) in SKULL_POINTS.iter().enumerate() {
        let (x, y, z) = (mean[3 * j], mean[3 * j + 1], mean[3 * j + 2]);
        let cross = [[0.0, z, -y], [-z, 0.0, x], [y, -x, 0.0]];
        for c in 0..3 {
            for k in 0..3 {
                a[(3 * r + c, k)] = cross[c][k];
            }
            a[(3 * r + c, 3 + c)] = 1.0;
        }
    }
    let solve = a
        .clone()
        .pseudo_inverse(1e-12)
        .map_err(|e| Error::Numeric {
            stage: "nrsfm",
            msg: format!("the skull points of the mean shape are degenerate ({e})"),
        })?;
    let mut turns = Vec::with_capacity(v.ncols());
    for k in 0..v.ncols() {
        let y = nalgebra::DVector::from_iterator(
            3 * n,
            SKULL_POINTS
                .iter()
                .flat_map(|&j| (0..3).map(move |c| (j, c)))
                .map(|(j, c)| v[(3 * j + c, k)]),
        );
        let sol = &solve * y;
        let w = DVec3::new(sol[0], sol[1], sol[2]);
        let t = DVec3::new(sol[3], sol[4], sol[5]);
        let mut col: Vec<f64> = v.column(k).iter().copied().collect();
        for (j, p) in col.chunks_exact_mut(3).enumerate() {
            let s = DVec3::new(mean[3 * j], mean[3 * j + 1], mean[3 * j + 2]);
            let d = w.cross(s) + t;
            for c in 0..3 {
                p[c] -= d[c];
            }
        }
        centre(&mut col);
        for (i, x) in col.into_iter().enumerate() {
            v[(i, k)] = x;
        }
        turns.push(w);
    }
    Ok(turns)
}

/// Removes the centroid of a point-major 3n vector.
fn centre(s: &mut [f64]) {
    let n = (s.len() / 3) as f64;
    let mut c = [0.0; 3];
    for p in s.chunks_exact(3) {
        for a in 0..3 {
            c[a] += p[a] / n;
        }
    }
    for p in s.chunks_exact_mut(3) {
        for a in 0..3 {
            p[a] -= c[a];
        }
    }
}
