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

/// The measurements `w` moved to where weak perspective would have put them, given the
/// reconstruction `rec` of an earlier pass (its frames those of `w`, in order) and the camera.
/// Also returns the largest move relative to the previous pass's input `previous`, pixels.
pub(crate) fn corrected(
    w: &Measurements,
    rec: &Reconstruction,
    camera: &Camera,
    previous: &Measurements,
) -> (Measurements, f64) {
    let focal = 0.5 * (camera.fx as f64 + camera.fy as f64);
    let principal = DVec2::new(camera.cx as f64, camera.cy as f64);
    let mut out = w.clone();
    let mut largest_move = 0.0f64;
    for f in 0..w.num_frames() {
        let shape = rec.frame_shape(f);
        let centre = shape.iter().map(|p| p.as_dvec3()).sum::<DVec3>() / N_POINTS as f64;
        let depth_row = rec.rotations[f].row(2).as_dvec3();
        // T_z = f / s: the distance at which the frame's weak-perspective scale is exact.
        let distance = focal / rec.scales[f] as f64;
        let centroid = w.centroids[f].as_dvec2();
        let mut moved = [DVec2::ZERO; N_POINTS];
        for (j, m) in moved.iter_mut().enumerate() {
            let z = depth_row.dot(shape[j].as_dvec3() - centre);
            let u = DVec2::new(w.w[(2 * f, j)], w.w[(2 * f + 1, j)]) + centroid;
            *m = principal + (u - principal) * (1.0 + z / distance);
        }
        let c = moved.iter().sum::<DVec2>() / N_POINTS as f64;
        let before = previous.centroids[f].as_dvec2();
        for (j, m) in moved.iter().enumerate() {
            let d = *m - c;
            let old = DVec2::new(previous.w[(2 * f, j)], previous.w[(2 * f + 1, j)]) + before;
            largest_move = largest_move.max(m.distance(old));
            out.w[(2 * f, j)] = d.x;
            out.w[(2 * f + 1, j)] = d.y;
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
    let focal = 0.5 * (camera.fx as f64 + camera.fy as f64);
    let principal = DVec2::new(camera.cx as f64, camera.cy as f64);
    let mut sq = 0.0;
    for f in 0..w.num_frames() {
        let shape = rec.frame_shape(f);
        let centre = shape.iter().map(|p| p.as_dvec3()).sum::<DVec3>() / N_POINTS as f64;
        let r = rec.rotations[f].as_dmat3();
        let distance = focal / rec.scales[f] as f64;
        let xy = (input.centroids[f].as_dvec2() - principal) * distance / focal;
        let origin = DVec3::new(xy.x, xy.y, distance);
        let centroid = w.centroids[f].as_dvec2();
        for (j, p) in shape.iter().enumerate() {
            let q = camera.project_d(r * (p.as_dvec3() - centre) + origin);
            let u = DVec2::new(w.w[(2 * f, j)], w.w[(2 * f + 1, j)]) + centroid;
            sq += q.distance_squared(u);
        }
    }
    (sq / (w.num_frames() * N_POINTS).max(1) as f64).sqrt()
}
