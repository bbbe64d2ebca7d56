//! `cargo bench --bench detect`: what one full-frame face detection costs (the first frame of a
//! clip, and every re-detection after a loss), one thread, and whether it finds the face:
//! - 640 x 480 frames of a synthetic talking head (`synth`, every 5th of 250 frames, the head
//!   turning up to ±35°), the face counted as found when the best box holds the true landmarks'
//!   centre;
//! - when `../shared` is beside the repository, the first 200 frames of the Talking Face clip
//!   (franck.mp4, 720 x 576) scaled to 640 wide, against its dlib reference track.

use facetrace::eval::synth::{Synth, SynthOptions};
use facetrace::gray::GrayImage;
use facetrace::io::track_csv::read_frame_track;
use facetrace::landmarks::detect::Detector;
use facetrace::shape::Shape;
use glam::Vec2;
use std::path::Path;
use std::time::Instant;

/// Detects in every frame; prints the median and p95 time and how often the face was found.
fn measure(name: &str, frames: &[(GrayImage, Shape)]) {
    let mut detector = Detector::new();
    let (mut found, mut verified) = (0, 0);
    let mut detect_ms = Vec::new();
    let mut verify_ms = Vec::new();
    for (img, shape) in frames {
        let t = Instant::now();
        let boxes = detector.detect(img);
        detect_ms.push(t.elapsed().as_secs_f64() * 1e3);
        found += usize::from(boxes.first().is_some_and(|b| b.contains(shape.centroid())));
        let t = Instant::now();
        verified += usize::from(detector.verify(img, shape).is_some());
        verify_ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let n = frames.len();
    let share = |k: usize| 100.0 * k as f64 / n as f64;
    let (d50, d95) = quantiles(detect_ms);
    let (v50, v95) = quantiles(verify_ms);
    println!(
        "{name}: {n} frames, detection median {d50:.2} ms, p95 {d95:.2} ms, face found in {found} ({:.1} %); \
         verification of the true shape median {v50:.2} ms, p95 {v95:.2} ms, a face in {verified} ({:.1} %)",
        share(found),
        share(verified)
    );
}

/// The median and 95th percentile.
fn quantiles(mut ms: Vec<f64>) -> (f64, f64) {
    ms.sort_by(f64::total_cmp);
    let n = ms.len();
    (ms[n / 2], ms[(n - 1) * 95 / 100])
}

fn synthetic() -> Vec<(GrayImage, Shape)> {
    let options = SynthOptions {
        size: (640, 480),
        ..SynthOptions::default()
    };
    let synth = Synth::new(options).expect("a synthetic clip");
    (0..250)
        .step_by(5)
        .filter_map(|t| {
            let (frame, truth) = synth.frame(t);
            Some((frame.gray(), truth.landmarks?))
        })
        .collect()
}

fn franck() -> Option<Vec<(GrayImage, Shape)>> {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/video");
    let reference = read_frame_track(&data.join("franck.webm.dlib68.csv"), 25.0).ok()?;
    let mut video = facetrace::io::video::open(data.join("franck.mp4")).ok()?;
    let mut frames = Vec::new();
    while frames.len() < 200 {
        let frame = video.next_frame().ok()??;
        let Some(Some(shape)) = reference.shapes.get(frame.index) else {
            continue;
        };
        let img = frame.gray();
        let scale = 640.0 / img.width as f32;
        let height = (img.height as f32 * scale).round() as usize;
        let small = img.resampled(Vec2::ZERO, scale, 640, height);
        frames.push((small, shape.transformed(scale, 0.0, Vec2::ZERO)));
    }
    Some(frames)
}

fn main() {
    measure("synthetic 640 x 480", &synthetic());
    match franck() {
        Some(frames) => measure("franck.mp4 scaled to 640 wide", &frames),
        None => println!("franck.mp4: ../shared/data/video is not beside the repository, skipped"),
    }
}
