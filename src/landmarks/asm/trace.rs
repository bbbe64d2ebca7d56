//! A record of one ASM search, written by the search itself when asked ([`super::search_traced`]):
//! per pyramid level and iteration, for every landmark, its normal, the candidates along it with
//! their Mahalanobis and edge-weighted costs, the one chosen and its profile beside the model's
//! mean profile; the shape before and after the projection onto the shape model and which shape
//! parameters hit their limits. For the regression cascade, one step per stage. The teaching
//! views draw it; `facetrace landmarks --trace` writes it as JSON.

use crate::shape::{Shape, N_POINTS};
use glam::Vec2;
use serde::{Deserialize, Serialize};

/// 68 points as `[x, y]` pairs (image pixels).
pub type Points = Vec<[f32; 2]>;

pub fn points(s: &Shape) -> Points {
    s.0.iter().map(|p| [p.x, p.y]).collect()
}

/// The shape of a [`Points`] list; None unless it has exactly 68 finite points.
pub fn shape_of(p: &[[f32; 2]]) -> Option<Shape> {
    let pts: [Vec2; N_POINTS] = p
        .iter()
        .map(|&[x, y]| Vec2::new(x, y))
        .collect::<Vec<_>>()
        .try_into()
        .ok()?;
    let s = Shape(pts);
    s.is_finite().then_some(s)
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SearchTrace {
    /// "paper" (edge-weighted profiles), "profiles" or "regression".
    pub method: String,
    pub init: Points,
    pub steps: Vec<TraceStep>,
    /// The search's result, as [`super::SearchResult::shape`] returns it.
    pub result: Points,
    /// The cascade's first stage was also run on the mirror image and the two averaged
    /// ([`super::Mirror::FirstStage`]).
    #[serde(default)]
    pub first_stage_mirrored: bool,
    /// The step that is the cascade's local step, landmark by landmark (None: it has none).
    #[serde(default)]
    pub local_step: Option<usize>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TraceStep {
    /// Pyramid level (0 the finest) of a profile search; the stage of a cascade.
    pub level: usize,
    /// Iteration within the level (0 for a cascade stage).
    pub iteration: usize,
    /// The shape at the start of the step.
    pub before: Points,
    /// Each landmark at its chosen candidate (a cascade: the stage's output).
    pub targets: Points,
    /// After the projection onto the shape model (a cascade: the stage's output).
    pub after: Points,
    /// Shape parameters at their ±limit·√λ bound after the projection.
    pub clamped_modes: Vec<usize>,
    /// Per landmark (empty for a cascade stage).
    pub landmarks: Vec<LandmarkStep>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LandmarkStep {
    /// Unit normal along which candidates were sampled, image axes.
    pub normal: [f32; 2],
    /// Candidate offsets along the normal, in pixels of the level.
    pub offsets: Vec<i32>,
    /// Mahalanobis distance of each candidate's profile (paper eq. 2).
    pub mahalanobis: Vec<f32>,
    /// Sobel magnitude K at each candidate.
    pub edge: Vec<f32>,
    /// The score minimised: `(C − K)·d` (paper eq. 3) or `d`.
    pub score: Vec<f32>,
    /// Index into `offsets` of the candidate chosen.
    pub chosen: usize,
    /// The normalised derivative profile at the chosen candidate, and the model's mean.
    pub profile: Vec<f32>,
    pub mean_profile: Vec<f32>,
}
