//! The tracker on a synthetic clip with known landmarks: the shipped mean face moving over a
//! textured background, leaving the frame and coming back.

use facetrace::eval::metrics::{jitter, nme};
use facetrace::gray::GrayImage;
use facetrace::landmarks::asm::AsmModel;
use facetrace::landmarks::track::{OneEuroParams, ShapeSmoother, Tracker, TrackerOptions};
use facetrace::shape::{parse_pts, Shape};
use glam::Vec2;
use std::path::Path;

static MEAN_FACE_PNG: &[u8] = include_bytes!("../assets/meanface.png");
static MEAN_FACE_PTS: &str = include_str!("../assets/meanface.pts");

const W: usize = 360;
const H: usize = 288;

/// A frame with the mean face drawn at `offset` (top-left of its 256 x 256 tile), or none.
fn frame(face: &GrayImage, offset: Option<Vec2>) -> GrayImage {
    let mut img = GrayImage::new(W, H);
    for y in 0..H {
        for x in 0..W {
            // A soft, non-uniform background so the face is not on a flat field.
            img.data[y * W + x] =
                110.0 + 25.0 * ((x as f32 * 0.05).sin() * (y as f32 * 0.07).cos());
        }
    }
    if let Some(o) = offset {
        for y in 0..face.height {
            for x in 0..face.width {
                let (tx, ty) = (x as f32 + o.x, y as f32 + o.y);
                if tx >= 0.0 && ty >= 0.0 && (tx as usize) < W && (ty as usize) < H {
                    img.data[ty as usize * W + tx as usize] = face.at(x, y);
                }
            }
        }
    }
    img
}

fn offset_at(t: usize) -> Vec2 {
    Vec2::new(40.0 + 2.0 * t as f32, 10.0 + 8.0 * (t as f32 * 0.2).sin())
}

fn mean_face() -> (GrayImage, Shape) {
    let img = image::load_from_memory(MEAN_FACE_PNG).unwrap().to_luma8();
    (
        GrayImage::from_luma8(&img),
        parse_pts(MEAN_FACE_PTS, Path::new("meanface.pts")).unwrap(),
    )
}

#[test]
fn tracker_follows_a_moving_face_and_redetects_after_it_vanishes() {
    let (face, shape) = mean_face();
    // Checked every frame: the empty frames' soft background does not raise the search's cost,
    // so only the detector can tell the face is gone.
    let opts = TrackerOptions {
        verify_every: 1,
        verify_backoff: 1,
        smoothing: None,
        ..TrackerOptions::default()
    };
    let mut tracker = Tracker::new(AsmModel::default_model(), opts);
    // Frames 0-19 show the face, 20-24 are empty, 25-39 show it again.
    let absent = 20..25;
    let mut redetected_at = None;
    for t in 0..40 {
        let present = !absent.contains(&t);
        let img = frame(&face, present.then(|| offset_at(t)));
        let r = tracker.process(&img, t as f64 / 25.0);
        if present {
            let truth = shape.transformed(1.0, 0.0, offset_at(t));
            match r.shape {
                Some(s) => {
                    assert!(
                        nme(&s, &truth) < 0.06,
                        "frame {t}: NME {:.3}",
                        nme(&s, &truth)
                    );
                    if t >= absent.end && redetected_at.is_none() {
                        redetected_at = Some(t);
                    }
                }
                None => assert!(t >= absent.end, "frame {t}: face present but not tracked"),
            }
        } else {
            assert!(
                r.shape.is_none(),
                "frame {t}: no face, yet a track was reported"
            );
        }
        if t == 0 {
            assert!(r.detected && r.face_box.is_some());
        }
    }
    let back = redetected_at.expect("the face was never re-acquired");
    assert!(
        back <= absent.end + 1,
        "re-acquired at frame {back}, the face returned at {}",
        absent.end
    );
}

#[test]
fn one_euro_smoothing_cuts_jitter_and_follows_a_step() {
    let (_, base) = mean_face();
    let mut smoother = ShapeSmoother::new(OneEuroParams::default());
    let mut raw = Vec::new();
    let mut smooth = Vec::new();
    for t in 0..100 {
        // Tremor of ±0.8 px on a still face, then a 40 px jump at frame 50.
        let wobble = if t % 2 == 0 { 0.8 } else { -0.8 };
        let jump = if t >= 50 { 40.0 } else { 0.0 };
        let s = base.transformed(1.0, 0.0, Vec2::new(wobble + jump, 0.0));
        smooth.push(Some(smoother.filter(&s, t as f64 / 25.0)));
        raw.push(Some(s));
    }
    let (jr, js) = (jitter(&raw[..50]).unwrap(), jitter(&smooth[..50]).unwrap());
    assert!(js < 0.5 * jr, "jitter raw {jr:.2} smoothed {js:.2}");
    // Fast motion passes: within 5 frames of the jump the output is within 2 px of the input.
    let lag = smooth[55].unwrap()[30].x - raw[55].unwrap()[30].x;
    assert!(lag.abs() < 2.0, "lag after a jump: {lag:.2} px");
}

/// The tracker's check that a tracked shape is still a face (the face detector in a crop around
/// it) confirms the synthetic head's true shape at turns of 20° and more, where a frontal face's
/// crop alone often misses it: every miss would restart the track from a detector box, a jump.
#[test]
fn verification_confirms_turned_faces() {
    use facetrace::eval::synth::{Synth, SynthOptions};
    use facetrace::landmarks::detect::Detector;
    let synth = Synth::new(SynthOptions {
        size: (640, 480),
        ..SynthOptions::default()
    })
    .expect("a synthetic clip");
    let mut detector = Detector::new();
    let (mut turned, mut confirmed) = (0, 0);
    for t in 0..250 {
        let (frame, truth) = synth.frame(t);
        let Some(shape) = truth.landmarks else {
            continue;
        };
        if truth.pose.angles_deg[1].abs() < 20.0 {
            continue;
        }
        turned += 1;
        confirmed += usize::from(detector.verify(&frame.gray(), &shape).is_some());
    }
    assert!(turned >= 40, "{turned} turned frames");
    // Measured: 127 of 141 (the smaller crop alone: 38 of 141).
    assert!(
        confirmed * 100 >= turned * 85,
        "{confirmed} of {turned} confirmed"
    );
}
