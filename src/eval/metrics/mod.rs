//! The metrics of DESIGN.md §3, under the names used everywhere: NME, RMS reprojection, e3D,
//! pose error, jitter.

mod shape3d;
pub use shape3d::*;

use crate::shape::{Shape, N_POINTS};

/// 300-W normalised mean error: mean point-to-point error over the outer-eye-corner distance of
/// the truth. A truth whose eye corners coincide is divided by 1e-6 instead (a huge error, a
/// failure); a non-finite point gives a non-finite error, which [`summarise`] counts apart.
pub fn nme(estimate: &Shape, truth: &Shape) -> f32 {
    estimate.mean_distance(truth) / truth.outer_eye_distance().max(1e-6)
}

/// The landmark groups of the iBUG 68-point scheme, by name.
pub const GROUPS: [(&str, std::ops::Range<usize>); 5] = [
    ("jaw", 0..17),
    ("brows", 17..27),
    ("nose", 27..36),
    ("eyes", 36..48),
    ("mouth", 48..68),
];

/// [`nme`] over each of [`GROUPS`]' landmarks alone: where a shape's error lies.
pub fn nme_by_group(estimate: &Shape, truth: &Shape) -> [f32; GROUPS.len()] {
    let scale = truth.outer_eye_distance().max(1e-6);
    GROUPS.map(|(_, points)| {
        let n = points.len() as f32;
        points.map(|i| estimate[i].distance(truth[i])).sum::<f32>() / n / scale
    })
}

/// NME above this counts as a failure (300-W convention).
pub const FAILURE_NME: f32 = 0.08;

/// Summary of a set of per-face errors (fractions, not percent).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ErrorSummary {
    pub count: usize,
    pub mean: f32,
    pub median: f32,
    pub p95: f32,
    pub failure_rate: f32,
    /// Area under the cumulative error curve up to 8 %, divided by 0.08 (1 = every face perfect).
    pub auc_08: f32,
    /// Errors that were NaN or infinite (a failed estimate), left out of everything above.
    pub non_finite: usize,
}

/// The statistics of the finite errors (`count` of them); with none, `count` is 0 and every
/// statistic is NaN (there is nothing to average).
pub fn summarise(errors: &[f32]) -> ErrorSummary {
    let non_finite = errors.iter().filter(|v| !v.is_finite()).count();
    let mut e: Vec<f32> = errors.iter().copied().filter(|v| v.is_finite()).collect();
    e.sort_by(|a, b| a.total_cmp(b));
    let n = e.len();
    if n == 0 {
        return ErrorSummary {
            count: 0,
            mean: f32::NAN,
            median: f32::NAN,
            p95: f32::NAN,
            failure_rate: f32::NAN,
            auc_08: f32::NAN,
            non_finite,
        };
    }
    let quantile = |q: f32| e[((q * (n - 1) as f32).round() as usize).min(n - 1)];
    // AUC by the trapezoid rule on a fine grid of thresholds.
    let steps = 800;
    let mut auc = 0.0;
    let mut prev = 0.0;
    for s in 1..=steps {
        let t = FAILURE_NME * s as f32 / steps as f32;
        let frac = e.partition_point(|&v| v <= t) as f32 / n as f32;
        auc += 0.5 * (prev + frac) / steps as f32;
        prev = frac;
    }
    ErrorSummary {
        count: n,
        mean: e.iter().sum::<f32>() / n as f32,
        median: quantile(0.5),
        p95: quantile(0.95),
        failure_rate: e.iter().filter(|&&v| v > FAILURE_NME).count() as f32 / n as f32,
        auc_08: auc,
        non_finite,
    }
}

/// The cumulative error distribution: (error, fraction of faces with at most that error),
/// for plotting. Non-finite errors are left out; with no finite error every fraction is 0.
pub fn cumulative_curve(errors: &[f32], max_error: f32, steps: usize) -> Vec<(f64, f64)> {
    let mut e: Vec<f32> = errors.iter().copied().filter(|v| v.is_finite()).collect();
    e.sort_by(|a, b| a.total_cmp(b));
    let n = e.len().max(1) as f64;
    (0..=steps)
        .map(|s| {
            let t = max_error * s as f32 / steps as f32;
            (t as f64, e.partition_point(|&v| v <= t) as f64 / n)
        })
        .collect()
}

/// Jitter (DESIGN.md §3): RMS, over points and over every run of three consecutive tracked
/// frames, of the second difference ‖x(t+1) − 2x(t) + x(t−1)‖, in pixels. None when no run of
/// three exists. A shape with a non-finite point counts as a lost frame.
pub fn jitter(track: &[Option<Shape>]) -> Option<f32> {
    let (mut sum, mut n) = (0.0f64, 0usize);
    for w in track.windows(3) {
        if let [Some(a), Some(b), Some(c)] = w {
            if !(a.is_finite() && b.is_finite() && c.is_finite()) {
                continue;
            }
            for i in 0..crate::shape::N_POINTS {
                sum += (c[i] - 2.0 * b[i] + a[i]).as_dvec2().length_squared();
                n += 1;
            }
        }
    }
    (n > 0).then(|| (sum / n as f64).sqrt() as f32)
}

/// The 10 points left out of the fit to measure a held-out error, spread over the face: jaw
/// right (2), chin (8), jaw left (14), right brow middle (19), left brow middle (24), nose tip
/// (30), right upper eyelid (37), left lower eyelid (46), upper lip top (51), lower lip bottom
/// (57).
pub const HELDOUT_POINTS: [usize; 10] = [2, 8, 14, 19, 24, 30, 37, 46, 51, 57];

/// The mask that fits on every point except [`HELDOUT_POINTS`] (58 points).
pub fn heldout_fit_mask() -> [bool; N_POINTS] {
    let mut m = [true; N_POINTS];
    for i in HELDOUT_POINTS {
        m[i] = false;
    }
    m
}

/// The mask of [`HELDOUT_POINTS`] alone.
pub fn heldout_eval_mask() -> [bool; N_POINTS] {
    let mut m = [false; N_POINTS];
    for i in HELDOUT_POINTS {
        m[i] = true;
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summary_of_known_errors() {
        let s = summarise(&[0.01, 0.02, 0.03, 0.10]);
        assert!((s.mean - 0.04).abs() < 1e-6);
        assert!((s.failure_rate - 0.25).abs() < 1e-6);
        // Three faces of four below 8 %: 0.75 minus the ramps up to 1, 2 and 3 %.
        let expected = 0.75 - (0.01 + 0.02 + 0.03) / 4.0 / 0.08;
        assert!((s.auc_08 - expected).abs() < 0.01, "{}", s.auc_08);
    }

    #[test]
    fn each_group_holds_its_own_error() {
        let mut truth = Shape::default();
        for i in 0..N_POINTS {
            truth[i] = glam::Vec2::new(i as f32 * 3.0, (i % 7) as f32 * 5.0);
        }
        // Only the mouth moved, by 2 px.
        let mut moved = truth;
        for i in 48..68 {
            moved[i].x += 2.0;
        }
        let groups = nme_by_group(&moved, &truth);
        let scale = truth.outer_eye_distance();
        assert_eq!(&groups[..4], &[0.0; 4]);
        assert!((groups[4] - 2.0 / scale).abs() < 1e-6, "{groups:?}");
        // The groups' errors weighted by their sizes make up the whole NME.
        let whole: f32 = GROUPS
            .iter()
            .zip(groups)
            .map(|((_, points), e)| e * points.len() as f32)
            .sum::<f32>()
            / N_POINTS as f32;
        assert!((whole - nme(&moved, &truth)).abs() < 1e-6);
        assert_eq!(GROUPS.iter().map(|(_, p)| p.len()).sum::<usize>(), N_POINTS);
    }
}
