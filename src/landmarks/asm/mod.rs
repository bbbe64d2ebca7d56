//! Active Shape Model landmarking (paper §1.1): a point distribution model plus, per landmark and
//! pyramid level, a Gaussian model of the normalised grey-level derivative profile along the
//! contour normal. `train` builds it from annotated faces, `search` fits it to an image.

pub mod local;
mod model_file;
pub mod profile;
pub mod regression;
pub mod search;
pub mod shape_model;
pub mod trace;
pub mod train;
pub mod trees;
pub mod turn;

pub use search::{search, search_traced, Mirror, SearchOptions, SearchResult};
pub use shape_model::{ShapeModel, Similarity};

use crate::gray::GrayImage;
use crate::landmarks::detect::FaceBox;
use crate::shape::{Shape, N_POINTS};
use glam::Vec2;

/// Geometry of the ASM's working frame: every face is resampled so that its shape has RMS
/// radius `frame_radius` px at level 0, inside a `crop` x `crop` image.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AsmConfig {
    pub levels: usize,
    /// Profile half-length k: profiles have 2k+1 values.
    pub profile_half: usize,
    pub frame_radius: f32,
    pub crop: usize,
}

impl Default for AsmConfig {
    fn default() -> Self {
        AsmConfig {
            levels: 3,
            profile_half: 4,
            frame_radius: 50.0,
            crop: 256,
        }
    }
}

/// The Gaussian model of one landmark's profile at one level.
#[derive(Clone, Debug, PartialEq)]
pub struct ProfileModel {
    pub mean: Vec<f32>,
    /// Row-major inverse of the (regularised) covariance.
    pub inv_cov: Vec<f32>,
}

impl ProfileModel {
    /// Mahalanobis distance `(l − l̄)ᵀ Σ⁻¹ (l − l̄)` (paper eq. 2).
    #[inline]
    pub fn mahalanobis(&self, l: &[f32]) -> f32 {
        let n = self.mean.len();
        let mut diff = [0.0f32; 32];
        for j in 0..n {
            diff[j] = l[j] - self.mean[j];
        }
        let mut d = 0.0;
        for r in 0..n {
            let row = &self.inv_cov[r * n..(r + 1) * n];
            let mut acc = 0.0;
            for c in 0..n {
                acc += row[c] * diff[c];
            }
            d += diff[r] * acc;
        }
        d
    }
}

/// Where the mean shape sits in a detector box, learned from the training set: the shape's RMS
/// radius and centroid offset, in units of the box width.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BoxPlacement {
    pub radius: f32,
    pub offset: Vec2,
}

#[derive(Clone, Debug, PartialEq)]
pub struct AsmModel {
    pub config: AsmConfig,
    pub shape: ShapeModel,
    /// `profiles[level][landmark]`.
    pub profiles: Vec<Vec<ProfileModel>>,
    pub placement: BoxPlacement,
    /// The learned refinement (absent in a profiles-only model).
    pub cascade: Option<regression::Cascade>,
    /// The ensemble of regression trees (absent in older or profiles-only models).
    pub forest: Option<trees::Forest>,
    /// How far right a mirror image's annotation was put beyond the mirror of the photo's, in
    /// frame pixels ([`train::TrainOptions::mirror_shift`]): a result in a mirror image goes
    /// back through the same mirror ([`AsmModel::annotation_axis`]).
    pub mirror_shift: f32,
    /// What the model was trained on, in words.
    pub provenance: String,
}

/// The largest mirror shift either way, frame pixels: a few at most is a convention; more would
/// move every mirrored result.
pub const MAX_MIRROR_SHIFT: f32 = 8.0;

static DEFAULT_MODEL: &[u8] = include_bytes!("../../../assets/asm68.ftasm");

/// The axis `shape`, annotated by a convention whose mirror is `mirror_shift` frame pixels
/// right of the geometric one, mirrors about in an image that mirrors about `image_axis`: half
/// the shift (scaled to the shape's size) right of it, so that mirroring twice is the identity.
pub fn annotation_axis(image_axis: f32, mirror_shift: f32, shape: &Shape) -> f32 {
    image_axis + 0.5 * mirror_shift * shape.rms_radius() / regression::FRAME_RADIUS
}

impl AsmModel {
    /// [`annotation_axis`] by this model's convention.
    pub fn annotation_axis(&self, image_axis: f32, shape: &Shape) -> f32 {
        annotation_axis(image_axis, self.mirror_shift, shape)
    }

    /// The model shipped in `assets/`, embedded in the binary.
    pub fn default_model() -> AsmModel {
        AsmModel::from_bytes(
            DEFAULT_MODEL,
            std::path::Path::new("<embedded asm68.ftasm>"),
        )
        .expect("the embedded ASM model is valid")
    }

    /// The mean shape placed in a detector box.
    pub fn shape_in_box(&self, b: &FaceBox) -> Shape {
        let radius = self.placement.radius * b.width;
        let centre = b.centre() + self.placement.offset * b.width;
        place(&self.shape.mean, radius, centre)
    }

    /// The mean shape scaled and centred to fill an axis-aligned box (used where no detector box
    /// exists, e.g. from a landmark bounding box).
    pub fn shape_in_bbox(&self, min: Vec2, max: Vec2) -> Shape {
        let (mmin, mmax) = self.shape.mean.bbox();
        let s = ((max - min) / (mmax - mmin)).max_element().max(1e-6);
        let radius = s * self.shape.mean.rms_radius();
        place(&self.shape.mean, radius, 0.5 * (min + max))
    }
}

/// A shape (centred) rescaled to RMS radius `radius` and moved to `centre`.
fn place(s: &Shape, radius: f32, centre: Vec2) -> Shape {
    let r = s.rms_radius().max(1e-9);
    let c = s.centroid();
    let mut out = *s;
    for p in out.0.iter_mut() {
        *p = (*p - c) * (radius / r) + centre;
    }
    out
}

/// The similarity between image pixels and the ASM frame chosen for a shape estimate:
/// `frame = (image − origin) · scale`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FaceFrame {
    pub origin: Vec2,
    pub scale: f32,
}

impl FaceFrame {
    pub fn for_shape(s: &Shape, config: &AsmConfig) -> FaceFrame {
        let scale = config.frame_radius / s.rms_radius().max(1e-3);
        let origin = s.centroid() - Vec2::splat(0.5 * config.crop as f32) / scale;
        FaceFrame { origin, scale }
    }

    pub fn to_frame(&self, s: &Shape) -> Shape {
        let mut out = *s;
        for p in out.0.iter_mut() {
            *p = (*p - self.origin) * self.scale;
        }
        out
    }

    pub fn to_image(&self, s: &Shape) -> Shape {
        let mut out = *s;
        for p in out.0.iter_mut() {
            *p = *p / self.scale + self.origin;
        }
        out
    }

    /// The image pyramid of the frame (level 0 first).
    pub fn pyramid(&self, img: &GrayImage, config: &AsmConfig) -> Vec<GrayImage> {
        let base = img.resampled(self.origin, self.scale, config.crop, config.crop);
        crate::gray::pyramid(base, config.levels)
    }
}

/// Per-landmark weights of all ones.
pub const UNIT_WEIGHTS: [f32; N_POINTS] = [1.0; N_POINTS];
