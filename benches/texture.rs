//! `cargo bench --bench texture`: what the clip texture costs, on the demo clip's first 48
//! frames (480 x 360 at 25 frames/s, tracked and fitted with the embedded model, k = 10), one
//! thread:
//! - `gather`: one frame gathered into the clip texture (seen in the 256 x 256 atlas through
//!   its fit, depth-tested, weighted, added to the clip's and the neutral atlas);
//! - `pictures`: the pictures of both atlases (mirror fill, hole fill), made every
//!   `IMAGES_EVERY` gathered frames while tracking;
//! - per tracked frame (target ≤ 1 ms): `ClipTexture::add` on every frame of the clip in
//!   order, at its timestamps, so that it gathers at most `GATHER_HZ` frames a second (every
//!   third frame here) and passes over the rest, plus a picture every `IMAGES_EVERY` gathered
//!   frames: amortised over the frames, as the tracking thread pays it;
//! - `ratio`: one frame's expression ratio image (what the 3D view makes per frame shown in its
//!   "with this frame's expression" mode, in the background).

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
            Some((frame.rgb, r.fit?, r.camera?, frame.timestamp_s))
        })
        .collect();
    assert!(
        frames.len() >= 40,
        "the demo clip's first frames are fitted"
    );
    let mut clip = ClipTexture::new(ATLAS_SIZE).expect("the atlas");
    // Timestamps a second apart: every call gathers.
    let (gather, gather95) = time(400, |i| {
        let (rgb, fit, camera, _) = &frames[i % frames.len()];
        black_box(
            clip.add(rgb, fit, camera, i as f64)
                .expect("a fitted frame"),
        );
    });
    let (pictures, pictures95) = time(40, |_| {
        black_box(clip.images());
    });
    // The clip in order, 8 times over (a fresh texture each time round).
    let (mut tracked, mut gathered, mut since) = (0usize, 0usize, 0usize);
    let start = Instant::now();
    for _ in 0..8 {
        let mut clip = ClipTexture::new(ATLAS_SIZE).expect("the atlas");
        for (rgb, fit, camera, t) in &frames {
            tracked += 1;
            if clip
                .add(rgb, fit, camera, *t)
                .expect("a fitted frame")
                .is_some()
            {
                gathered += 1;
                since += 1;
                if since == texture::IMAGES_EVERY {
                    since = 0;
                    black_box(clip.images());
                }
            }
        }
    }
    let per_frame = start.elapsed().as_secs_f64() * 1e3 / tracked as f64;
    let snapshot = clip.images();
    let (rgb, fit, camera, _) = &frames[frames.len() / 2];
    let (ratio, ratio95) = time(100, |_| {
        let seen = texture::frame_atlas(&snapshot.layout, rgb, fit, camera).expect("seen");
        black_box(texture::expression_ratio(&snapshot.clip, &snapshot.neutral, &seen).ok());
    });
    let every = texture::IMAGES_EVERY;
    println!("clip texture, {ATLAS_SIZE} x {ATLAS_SIZE} atlas, 480 x 360 frames (median, p95):");
    println!("  gather one frame:          {gather:.3} ms, {gather95:.3} ms");
    println!("  pictures of both atlases:  {pictures:.3} ms, {pictures95:.3} ms (every {every} gathered frames)");
    println!(
        "  per tracked frame:         {per_frame:.3} ms (target ≤ 1 ms; {gathered} of {tracked} frames gathered at ≤ {} a second, the rest passed over, amortised)",
        texture::GATHER_HZ
    );
    println!("  expression ratio image:    {ratio:.3} ms, {ratio95:.3} ms (per frame shown)");
}
