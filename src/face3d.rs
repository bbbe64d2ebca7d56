//! The 3D face model that non-rigid structure from motion produces and the per-frame fit uses:
//! a mean shape S₀ and deformation bases S₁..S_m over the 68 landmarks.
//!
//! Axes follow the camera (OpenCV convention): x toward image right, y toward image down, z away
//! from the camera, so that under the identity rotation the face looks straight at the camera and
//! the nose tip has the smallest z. Units are centimetres.

use crate::shape::N_POINTS;
use glam::Vec3;

/// 68 points in 3D.
pub type Shape3 = [Vec3; N_POINTS];

#[derive(Clone, Debug, PartialEq)]
pub struct FaceModel3d {
    /// S₀, centred on its centroid.
    pub mean: Shape3,
    /// S₁..S_m, ordered by the variance they explain (largest first).
    pub bases: Vec<Shape3>,
    /// The variance of each basis coefficient over the data the model was built from.
    pub variances: Vec<f32>,
    /// Where the model came from, in words (data, method, date), stored in the file.
    pub provenance: String,
}

impl FaceModel3d {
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
