//! The app on a long clip, in egui_kittest's harness on wgpu (lavapipe on a machine without a
//! GPU), window 1280 x 800, stepped with the real clock:
//! - the time from opening the clip until its first frame is shown, until tracking ends, and
//!   until the clip's own bases are in use;
//! - `App::ui` time per frame (p50 / p95) while playing during tracking and after it, and the
//!   share of frames drawn with their image and 3D face;
//! - the time a seek takes to show its target frame (random jumps).
//!
//! `cargo bench --bench app` makes a 640 x 480 H.264 clip of 3,000 frames (keyframe every 50)
//! with the synth module; `cargo bench --bench app -- VIDEO` measures VIDEO instead.

use eframe::egui;
use egui_kittest::Harness;
use facetrace::app::clip::ModelSource;
use facetrace::app::commands::Command;
use facetrace::app::{App, AppOptions};
use std::time::{Duration, Instant};

fn percentiles(mut v: Vec<f32>) -> (f32, f32, f32) {
    v.sort_by(f32::total_cmp);
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.95), *v.last().unwrap_or(&0.0))
}

/// Steps with the real clock until `done` holds (at most `limit_s`); returns the seconds taken.
fn step_until(
    h: &mut Harness<'_, App>,
    clock: Instant,
    limit_s: f64,
    done: impl Fn(&App) -> bool,
) -> f64 {
    let t0 = Instant::now();
    while !done(h.state()) {
        assert!(t0.elapsed().as_secs_f64() < limit_s, "timed out");
        h.input_mut().time = Some(clock.elapsed().as_secs_f64());
        h.step();
        std::thread::sleep(Duration::from_millis(2));
    }
    t0.elapsed().as_secs_f64()
}

/// Plays for `seconds`; prints the UI frame times and what was on screen.
fn play(h: &mut Harness<'_, App>, clock: Instant, seconds: f64, what: &str) {
    h.state_mut().stats = Default::default();
    h.state_mut().queue(Command::TogglePlay);
    let from = h.state().current_frame();
    let (t0, mut ui_ms) = (Instant::now(), Vec::new());
    while t0.elapsed().as_secs_f64() < seconds {
        h.input_mut().time = Some(clock.elapsed().as_secs_f64());
        h.step();
        ui_ms.push(*h.state().frame_times_ms().last().unwrap_or(&0.0));
        // A 60 Hz display.
        std::thread::sleep(Duration::from_millis(16));
    }
    h.state_mut().queue(Command::Pause);
    h.step();
    let s = h.state().stats;
    let (p50, p95, max) = percentiles(ui_ms);
    println!(
        "playing {what}: App::ui p50 {p50:.2} ms, p95 {p95:.2} ms, max {max:.1} ms; \
         {} of {} frames drawn with their image, {} with their 3D face; {} clip frames in {:.1} s",
        s.with_image,
        s.drawn,
        s.with_face,
        h.state().current_frame() - from,
        t0.elapsed().as_secs_f64()
    );
}

fn main() {
    // As the program does.
    facetrace::app::limit_heap_arenas();
    let arg = std::env::args().skip(1).find(|a| !a.starts_with('-'));
    let dir = std::env::temp_dir().join(format!("facetrace-bench-app-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let clip = match arg {
        Some(p) => std::path::PathBuf::from(p),
        None => {
            let p = dir.join("long.mp4");
            let synth = facetrace::eval::synth::Synth::new(facetrace::eval::synth::SynthOptions {
                frames: 250,
                size: (640, 480),
                absent: None,
                ..facetrace::eval::synth::SynthOptions::demo()
            })
            .unwrap();
            synth.write_looped_mp4(&p, 3000, 250).unwrap();
            p
        }
    };
    println!("clip: {}", clip.display());
    let mut h = Harness::builder()
        .with_size(egui::vec2(1280.0, 800.0))
        .with_step_dt(1.0 / 60.0)
        .wgpu_setup(facetrace::app::frugal_wgpu(
            egui_kittest::wgpu::default_wgpu_setup(),
        ))
        .build_eframe({
            let clip = clip.clone();
            move |cc| {
                App::new(
                    cc,
                    AppOptions {
                        video: Some(clip),
                        fresh_settings: true,
                        ..AppOptions::default()
                    },
                )
            }
        });
    let clock = Instant::now();
    let first = step_until(&mut h, clock, 60.0, |a| {
        !a.opening() && a.clip().images.get(0).is_some()
    });
    println!("first frame shown {:.0} ms after opening", first * 1e3);
    let total = h.state().clip().total.unwrap_or(0);
    step_until(&mut h, clock, 600.0, |a| {
        a.tracked_frames().0 >= 300.min(total)
    });
    play(&mut h, clock, 8.0, "during tracking");
    step_until(&mut h, clock, 1200.0, |a| a.tracked_frames().1);
    let tracked = clock.elapsed().as_secs_f64();
    println!(
        "tracked {} frames {tracked:.1} s after opening",
        h.state().tracked_frames().0
    );
    step_until(&mut h, clock, 600.0, |a| {
        !a.model_work() && *a.model_source() != ModelSource::Shipped
    });
    println!(
        "the clip's own bases in use {:.1} s after opening ({:.1} s after tracking ended): {}",
        clock.elapsed().as_secs_f64(),
        clock.elapsed().as_secs_f64() - tracked,
        h.state().model().provenance
    );
    let n = h.state().tracked_frames().0;
    h.state_mut().queue(Command::Seek(n / 3));
    h.step();
    play(&mut h, clock, 8.0, "after tracking");
    // Random jumps (a fixed sequence), each timed until its frame's image is on screen.
    let mut seed = 0x2545_f491_u64;
    let mut ms = Vec::new();
    for _ in 0..30 {
        seed = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
        let target = (seed >> 33) as usize % n;
        h.state_mut().queue(Command::Seek(target));
        let t = step_until(&mut h, clock, 10.0, |a| {
            a.current_frame() == target && a.clip().images.get(target).is_some()
        });
        ms.push((t * 1e3) as f32);
    }
    let (p50, p95, max) = percentiles(ms);
    println!("a seek shows its frame in p50 {p50:.0} ms, p95 {p95:.0} ms, max {max:.0} ms");
    std::fs::remove_dir_all(&dir).ok();
}
