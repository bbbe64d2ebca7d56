//! Scoring a reconstruction against 3D truth (DESIGN.md §3): e3D per frame, and the pose error
//! after fixing the one global rotation NRSfM cannot know (its model frame versus the truth's).

use super::Reconstruction;
use crate::eval::metrics::{e3d, procrustes_rotation, rotation_error_deg};
use crate::face3d::Shape3;
use glam::{Mat3, Vec3};

/// Mean errors over the frames.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Score {
    /// Mean e3D over the frames.
    pub e3d: f32,
    /// Mean pose error over the frames, degrees, under the gauge fitted to the rotations.
    pub rotation_deg: f32,
    /// Mean pose error under the gauge fitted to the shapes instead (for comparison).
    pub rotation_shape_gauge_deg: f32,
    /// The global rotation from the reconstruction's model frame to the truth's.
    #[serde(skip)]
    pub gauge: Mat3,
}

/// Scores `rec` against the truth of every input frame (`truth[i]`, `rotations[i]` for input
/// frame i; the reconstruction's `frames` say which were used). The pose error of a frame is
/// the angle of `(R_true Q)ᵀ R_est`, since `R_true S_true ≈ R_est S_est` with
/// `S_true ≈ Q S_est`, for one global rotation Q (the gauge: NRSfM cannot know the truth's
/// model axes).
///
/// Q is fitted once for the whole sequence, from all frames' rotations jointly: the Q
/// minimising `Σ_f ‖R_true,f Q − R_est,f‖²` (3 parameters against F rotations; never per
/// frame). That is the alignment of the quantity being scored; the alternative, the Procrustes
/// rotation carrying all reconstructed shapes (centred, stacked) onto the truth's, mixes in
/// the shapes' own errors and expression-dependent parts (a jaw opening moves many points), and
/// is kept as `rotation_shape_gauge_deg` for comparison.
pub fn score(rec: &Reconstruction, truth: &[Shape3], rotations: &[Mat3]) -> Score {
    let mut est_all = Vec::with_capacity(rec.frames.len() * truth.first().map_or(0, |t| t.len()));
    let mut true_all = Vec::with_capacity(est_all.capacity());
    let mut e_sum = 0.0f64;
    let mut n = 0usize;
    let centred = |s: &[Vec3]| -> Vec<Vec3> {
        let c = s.iter().copied().sum::<Vec3>() / s.len().max(1) as f32;
        s.iter().map(|p| *p - c).collect()
    };
    for (i, &f) in rec.frames.iter().enumerate() {
        let Some(t) = truth.get(f) else { continue };
        let est = rec.frame_shape(i);
        e_sum += e3d(t, &est) as f64;
        n += 1;
        est_all.extend(centred(&est));
        true_all.extend(centred(t));
    }
    let shape_gauge = procrustes_rotation(&est_all, &true_all);
    let q = rotation_gauge(rec, rotations);
    let mut r_sum = 0.0f64;
    let mut rs_sum = 0.0f64;
    let mut rn = 0usize;
    for (i, &f) in rec.frames.iter().enumerate() {
        if let Some(rt) = rotations.get(f) {
            r_sum += rotation_error_deg(&(*rt * q), &rec.rotations[i]) as f64;
            rs_sum += rotation_error_deg(&(*rt * shape_gauge), &rec.rotations[i]) as f64;
            rn += 1;
        }
    }
    Score {
        e3d: if n > 0 {
            (e_sum / n as f64) as f32
        } else {
            f32::NAN
        },
        rotation_deg: if rn > 0 {
            (r_sum / rn as f64) as f32
        } else {
            f32::NAN
        },
        rotation_shape_gauge_deg: if rn > 0 {
            (rs_sum / rn as f64) as f32
        } else {
            f32::NAN
        },
        gauge: q,
    }
}

/// The single rotation Q minimising Σ_f ‖R_true,f Q − R_est,f‖²_F over the frames with truth:
/// the polar factor of Σ_f R_true,fᵀ R_est,f.
fn rotation_gauge(rec: &Reconstruction, rotations: &[Mat3]) -> Mat3 {
    let mut sum = glam::DMat3::ZERO;
    for (i, &f) in rec.frames.iter().enumerate() {
        if let Some(rt) = rotations.get(f) {
            sum += rt.as_dmat3().transpose() * rec.rotations[i].as_dmat3();
        }
    }
    crate::eval::metrics::polar_rotation(&sum).as_mat3()
}
