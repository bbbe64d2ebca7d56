//! Perspective correction of W (after Christy & Horaud 1996, extended to a deforming shape).
//!
//! Both factorisations assume weak perspective: every point of a frame at the depth of its
//! centroid. A face close to the camera breaks that: at 60 cm its 10 cm of depth is a sixth of
//! the distance, and the nose and the jaw are magnified differently. With the camera known, a
//! point at depth `T_z + z` that landed on pixel `u` would have landed on
//! `c + (u − c)(T_z + z) / T_z` under weak perspective, exactly. The depths come from the
//! current reconstruction (`z` from the frame's rotation and 3D shape, `T_z = f / s` from its
//! scale), W is corrected from the original measurements and factorised again; a few passes
//! converge, since the correction only needs depth to first order.

use super::{Measurements, Reconstruction};
use crate::camera::Camera;
use crate::shape::N_POINTS;
use glam::{DVec2, DVec3, Vec2};

/// Frame `f` of `rec` in the camera: its 68 points turned by the frame's rotation about their
/// centroid, and the distance `T_z = f / s` at which its weak-perspective scale is exact.
fn frame_in_camera(rec: &Reconstruction, f: usize, camera: &Camera) -> ([DVec3; N_POINTS], f64) {
    let shape = rec.frame_shape(f);
    let centre = shape.iter().map(|p| p.as_dvec3()).sum::<DVec3>() / N_POINTS as f64;
    let r = rec.rotations[f].as_dmat3();
    let turned = shape.map(|p| r * (p.as_dvec3() - centre));
    (turned, focal(camera) / rec.scales[f] as f64)
}

fn focal(camera: &Camera) -> f64 {
    0.5 * (camera.fx as f64 + camera.fy as f64)
}

fn principal(camera: &Camera) -> DVec2 {
    DVec2::new(camera.cx as f64, camera.cy as f64)
}

/// The measurements `w` moved to where weak perspective would have put them, given the
/// reconstruction `rec` of an earlier pass (its frames those of `w`, in order) and the camera.
/// Also returns the largest move relative to the previous pass's input `previous`, pixels.
pub(crate) fn corrected(
    w: &Measurements,
    rec: &Reconstruction,
    camera: &Camera,
    previous: &Measurements,
) -> (Measurements, f64) {
    let c0 = principal(camera);
    let mut out = w.clone();
    let mut largest_move = 0.0f64;
    for f in 0..w.num_frames() {
        let (turned, distance) = frame_in_camera(rec, f, camera);
        let original = w.image_frame(f);
        let moved: [DVec2; N_POINTS] =
            std::array::from_fn(|j| c0 + (original[j] - c0) * (1.0 + turned[j].z / distance));
        let c = moved.iter().sum::<DVec2>() / N_POINTS as f64;
        for (j, (m, old)) in moved.iter().zip(previous.image_frame(f)).enumerate() {
            largest_move = largest_move.max(m.distance(old));
            out.w[(2 * f, j)] = m.x - c.x;
            out.w[(2 * f + 1, j)] = m.y - c.y;
        }
        out.centroids[f] = Vec2::new(c.x as f32, c.y as f32);
    }
    (out, largest_move)
}

/// The RMS distance, pixels, between the original measurements `w` and the full-perspective
/// projection of the reconstruction `rec` of the corrected measurements `input`: each frame
/// placed at depth `T_z = f / s`, its centroid on the ray through `input`'s centroid. This is
/// the error the correction should lower, pass after pass, and it is comparable across passes
/// and with the uncorrected (weak-perspective) reconstruction.
pub(crate) fn reprojection_rms(
    w: &Measurements,
    input: &Measurements,
    rec: &Reconstruction,
    camera: &Camera,
) -> f64 {
    let mut sq = 0.0;
    for f in 0..w.num_frames() {
        let (turned, distance) = frame_in_camera(rec, f, camera);
        let xy = (input.centroids[f].as_dvec2() - principal(camera)) * distance / focal(camera);
        let origin = DVec3::new(xy.x, xy.y, distance);
        for (p, u) in turned.iter().zip(w.image_frame(f)) {
            sq += camera.project_d(*p + origin).distance_squared(u);
        }
    }
    (sq / (w.num_frames() * N_POINTS).max(1) as f64).sqrt()
}
