//! `cargo bench --bench texture`: what the clip texture costs, on the demo clip's first 48
//! frames (480 x 360, tracked and fitted with the embedded model, k = 10), one thread:
//! - `add`: one tracked frame gathered into the clip texture (seen in the 256 x 256 atlas
//!   through its fit, depth-tested, weighted, added to the clip's and the neutral atlas);
//! - `images`: the pictures of both atlases (mirror fill, hole fill), made every
//!   `IMAGES_EVERY` tracked frames while tracking;
//! - per tracked frame: `add` plus an `IMAGES_EVERY`-th of `images` (target ≤ 1 ms);
//! - `ratio`: one frame's expression ratio image (what the 3D view makes per frame shown in its
//!   "with this frame's expression" mode, on the UI thread).

use facetrace::eval::synth::{Synth, SynthOptions};
use facetrace::pictures::texture::{self, ClipTexture, ATLAS_SIZE};
use facetrace::pipeline::Pipeline;
use std::hint::black_box;
use std::time::Instant;

/// Runs `f` `n` times; returns the median and 95th percentile in ms.
fn time(n: usize, mut f: impl FnMut(usize)) -> (f64, f64) {
    let mut ms: Vec<f64> = (0..n)
        .map(|i| {
            let t = Instant::now();
            f(i);
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    ms.sort_by(f64::total_cmp);
    (ms[n / 2], ms[(n - 1) * 95 / 100])
}

fn main() {
    let synth = Synth::new(SynthOptions::demo()).expect("the demo clip");
    let mut pipeline = Pipeline::with_fit(synth.model.clone(), 10);
    let frames: Vec<_> = (0..48)
        .filter_map(|t| {
            let (frame, _) = synth.frame(t);
            let r = pipeline.process(&frame, 0.0);
            Some((frame.rgb, r.fit?, r.camera?))
        })
        .collect();
    assert!(
        frames.len() >= 40,
        "the demo clip's first frames are fitted"
    );
    let mut clip = ClipTexture::new(ATLAS_SIZE).expect("the atlas");
    let (add, add95) = time(400, |i| {
        let (rgb, fit, camera) = &frames[i % frames.len()];
        black_box(clip.add(rgb, fit, camera).expect("a fitted frame"));
    });
    let (images, images95) = time(40, |_| {
        black_box(clip.images());
    });
    let snapshot = clip.images();
    let (rgb, fit, camera) = &frames[frames.len() / 2];
    let (ratio, ratio95) = time(100, |_| {
        let seen = texture::frame_atlas(&snapshot.layout, rgb, fit, camera).expect("seen");
        black_box(texture::expression_ratio(&snapshot.clip, &snapshot.neutral, &seen).ok());
    });
    let every = texture::IMAGES_EVERY;
    println!("clip texture, {ATLAS_SIZE} x {ATLAS_SIZE} atlas, 480 x 360 frames (median, p95):");
    println!("  add one frame:           {add:.3} ms, {add95:.3} ms");
    println!("  pictures of both atlases: {images:.3} ms, {images95:.3} ms (every {every} frames)");
    println!(
        "  per tracked frame:       {:.3} ms (target ≤ 1 ms)",
        add + images / every as f64
    );
    println!("  expression ratio image:  {ratio:.3} ms, {ratio95:.3} ms (per frame shown)");
}
