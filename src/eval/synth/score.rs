//! The pipeline's output against a synthetic clip's truth, frame by frame and over a clip: what
//! the demo prints, the app shows beside the RMS plot and the tests assert.

use super::FrameTruth;
use crate::eval::metrics::rotation_error_deg;
use crate::eval::metrics::{nme, summarise, ErrorSummary};
use crate::fit::FrameFit;
use crate::pipeline::FrameResult;

/// One frame's errors; None where there is nothing to compare.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct FrameError {
    /// Landmark NME against the truth (inter-ocular, as on 300-W).
    pub nme: Option<f32>,
    /// Angle between the fitted and the true head rotation, degrees.
    pub rotation_deg: Option<f32>,
    /// Distance between the fitted and the true translation, cm.
    pub translation_cm: Option<f32>,
    /// A face was reported where there is none.
    pub false_track: bool,
    /// The face is there and was not found.
    pub missed: bool,
}

/// The rotation error (degrees) and translation error (cm) of a fit against the truth.
pub fn pose_error(fit: &FrameFit, truth: &FrameTruth) -> (f32, f32) {
    (
        rotation_error_deg(&truth.pose.rotation(), &fit.pose.rotation()),
        (fit.pose.translation_cm - truth.pose.translation_cm).length(),
    )
}

pub fn compare(result: &FrameResult, truth: &FrameTruth) -> FrameError {
    let shape = result.track.shape.as_ref();
    let mut e = FrameError {
        false_track: shape.is_some() && truth.landmarks.is_none(),
        missed: shape.is_none() && truth.landmarks.is_some(),
        ..FrameError::default()
    };
    if let (Some(found), Some(true_shape)) = (shape, &truth.landmarks) {
        e.nme = Some(nme(found, true_shape));
        if let Some(f) = &result.fit {
            let (r, t) = pose_error(f, truth);
            (e.rotation_deg, e.translation_cm) = (Some(r), Some(t));
        }
    }
    e
}

/// Errors over a clip.
#[derive(Clone, Debug, Default)]
pub struct Scorecard {
    pub errors: Vec<FrameError>,
    /// Frames with the face away.
    pub absent: usize,
    /// For each return of the face, frames until it was tracked again (None: never).
    pub reacquired_after: Vec<Option<usize>>,
    pending_return: Option<usize>,
    was_absent: bool,
}

impl Scorecard {
    pub fn add(&mut self, result: &FrameResult, truth: &FrameTruth) {
        let e = compare(result, truth);
        let present = truth.landmarks.is_some();
        if !present {
            self.absent += 1;
        } else if self.was_absent {
            self.pending_return = Some(self.errors.len());
            self.reacquired_after.push(None);
        }
        if let Some(start) = self.pending_return {
            if result.track.shape.is_some() && present {
                *self.reacquired_after.last_mut().expect("pushed on return") =
                    Some(self.errors.len() - start);
                self.pending_return = None;
            }
        }
        self.was_absent = !present;
        self.errors.push(e);
    }

    pub fn nme(&self) -> ErrorSummary {
        summarise(&self.errors.iter().filter_map(|e| e.nme).collect::<Vec<_>>())
    }

    pub fn rotation(&self) -> ErrorSummary {
        summarise(
            &self
                .errors
                .iter()
                .filter_map(|e| e.rotation_deg)
                .collect::<Vec<_>>(),
        )
    }

    pub fn translation(&self) -> ErrorSummary {
        summarise(
            &self
                .errors
                .iter()
                .filter_map(|e| e.translation_cm)
                .collect::<Vec<_>>(),
        )
    }

    pub fn false_tracks(&self) -> usize {
        self.errors.iter().filter(|e| e.false_track).count()
    }

    pub fn missed(&self) -> usize {
        self.errors.iter().filter(|e| e.missed).count()
    }
}
