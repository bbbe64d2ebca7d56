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
use glam::Vec2;
use std::path::Path;
use std::time::Instant;

/// Detects in every frame; prints the median and p95 time and how often the face was found.
fn measure(name: &str, frames: &[(GrayImage, Vec2)]) {
    let mut detector = Detector::new();
    let mut found = 0;
    let mut ms: Vec<f64> = frames
        .iter()
        .map(|(img, centre)| {
            let t = Instant::now();
            let boxes = detector.detect(img);
            let elapsed = t.elapsed().as_secs_f64() * 1e3;
            found += usize::from(boxes.first().is_some_and(|b| b.contains(*centre)));
            elapsed
        })
        .collect();
    ms.sort_by(f64::total_cmp);
    let n = ms.len();
    println!(
        "{name}: {n} frames, detection median {:.2} ms, p95 {:.2} ms; face found in {found} ({:.1} %)",
        ms[n / 2],
        ms[(n - 1) * 95 / 100],
        100.0 * found as f64 / n as f64
    );
}

fn synthetic() -> Vec<(GrayImage, Vec2)> {
    let options = SynthOptions {
        size: (640, 480),
        ..SynthOptions::default()
    };
    let synth = Synth::new(options).expect("a synthetic clip");
    (0..250)
        .step_by(5)
        .filter_map(|t| {
            let (frame, truth) = synth.frame(t);
            Some((frame.gray(), truth.landmarks?.centroid()))
        })
        .collect()
}

fn franck() -> Option<Vec<(GrayImage, Vec2)>> {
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
        frames.push((small, shape.centroid() * scale));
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
