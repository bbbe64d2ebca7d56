//! The desktop app in egui_kittest's headless harness (feature `gui`), on the embedded demo clip.
//! Rendering uses kittest's wgpu renderer, which prefers a CPU Vulkan adapter (lavapipe). Without
//! a Vulkan adapter the tests print a skip notice and pass, unless `FACETRACE_REQUIRE_GPU=1` (CI
//! sets it), when they fail. `UPDATE_SNAPSHOTS=1` rewrites tests/snapshots/app_main.png.
//!
//! Ignored (run by hand): `screenshot` writes screenshots/main.png for the README, and
//! `frame_time` prints the UI frame time while playing:
//! `cargo test --release --test app -- --ignored --nocapture`.
#![cfg(feature = "gui")]

use eframe::egui;
use egui::accesskit::Role;
use egui_kittest::kittest::Queryable;
use egui_kittest::{Harness, SnapshotOptions};
use facetrace::app::commands::Command;
use facetrace::app::worker::Input;
use facetrace::app::{App, AppOptions};
use facetrace::render::{Backend, Gpu};
use std::time::{Duration, Instant};

fn have_gpu() -> bool {
    match Gpu::new(Backend::Vulkan) {
        Ok(_) => true,
        Err(e) => {
            if std::env::var("FACETRACE_REQUIRE_GPU").as_deref() == Ok("1") {
                panic!("FACETRACE_REQUIRE_GPU=1 but no Vulkan adapter: {e}");
            }
            eprintln!(
                "SKIPPED: no Vulkan adapter ({e}); set FACETRACE_REQUIRE_GPU=1 to fail instead"
            );
            false
        }
    }
}

fn harness() -> Option<Harness<'static, App>> {
    if !have_gpu() {
        return None;
    }
    let h = Harness::builder()
        .with_size(egui::vec2(1280.0, 800.0))
        .wgpu()
        .build_eframe(|cc| {
            App::new(
                cc,
                AppOptions {
                    video: None,
                    fresh_settings: true,
                    hide_timings: true,
                },
            )
        });
    Some(h)
}

/// Steps until the worker has `n` frames (or has finished).
fn wait_tracked(h: &mut Harness<'_, App>, n: usize) {
    let start = Instant::now();
    loop {
        h.step();
        let (f, done) = h.state().tracked_frames();
        if f >= n || done {
            return;
        }
        assert!(
            start.elapsed() < Duration::from_secs(300),
            "tracking stalled at {f} frames"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn seek(h: &mut Harness<'_, App>, frame: usize) {
    h.state_mut().queue(Command::Seek(frame));
    for _ in 0..4 {
        h.step();
    }
    assert_eq!(h.state().current_frame(), frame);
}

#[test]
fn main_window_on_the_demo_clip_renders() {
    let Some(mut h) = harness() else { return };
    wait_tracked(&mut h, usize::MAX);
    assert_eq!(h.state().tracked_frames().0, 125);
    seek(&mut h, 40);
    assert!(h.state().rms_readout().is_some(), "frame 40 has a fit");
    let opts = SnapshotOptions::new().threshold(1.0).max_failed_pixels(400);
    h.snapshot_options("app_main", &opts);
}

#[test]
fn play_advances_the_frame() {
    let Some(mut h) = harness() else { return };
    wait_tracked(&mut h, 60);
    assert_eq!(h.state().current_frame(), 0);
    h.get_by_label("Play").click();
    for _ in 0..40 {
        h.step();
    }
    assert!(h.state().play.playing);
    let f = h.state().current_frame();
    assert!(f > 0, "still on frame {f} after pressing play");
    // Space pauses.
    h.key_press(egui::Key::Space);
    h.step();
    assert!(!h.state().play.playing);
}

#[test]
fn k_slider_changes_the_rms_readout() {
    let Some(mut h) = harness() else { return };
    wait_tracked(&mut h, 30);
    seek(&mut h, 20);
    let before = h.state().rms_readout().expect("frame 20 has a fit");
    assert_eq!(h.state().settings.k, 10);
    h.get_by_role_and_label(Role::Slider, "k")
        .set_value_accesskit(0.0);
    for _ in 0..3 {
        h.step();
    }
    assert_eq!(h.state().settings.k, 0);
    let after = h.state().rms_readout().expect("the k = 0 refit");
    assert!(
        (after - before).abs() > 1e-4,
        "RMS {before} with k = 10, {after} with k = 0"
    );
    h.get_by_label_contains(&format!("RMS {after:.3} px"));
}

#[test]
fn a_bad_file_shows_an_error_and_the_app_keeps_working() {
    let Some(mut h) = harness() else { return };
    wait_tracked(&mut h, 10);
    let dir = std::env::temp_dir().join(format!("facetrace-app-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("broken.mp4");
    std::fs::write(&bad, b"this is not a video at all, just some bytes").unwrap();
    h.state_mut().queue(Command::Open(Input::File(bad.clone())));
    let start = Instant::now();
    h.step();
    while h.state().opening() {
        assert!(start.elapsed() < Duration::from_secs(30), "still opening");
        h.step();
        std::thread::sleep(Duration::from_millis(5));
    }
    h.step();
    assert_eq!(h.state().errors.len(), 1, "{:?}", h.state().errors);
    assert!(h.state().errors[0].contains("broken.mp4"));
    h.get_by_label_contains("broken.mp4");
    // Still the demo clip, still steppable.
    assert!(h.state().tracked_frames().0 >= 10);
    h.get_by_label(">").click();
    h.step();
    h.step();
    assert_eq!(h.state().current_frame(), 1);
    std::fs::remove_dir_all(&dir).ok();
}

/// `cargo test --release --test app -- --ignored screenshot`: screenshots/main.png.
#[test]
#[ignore]
fn screenshot() {
    let Some(mut h) = harness() else { return };
    wait_tracked(&mut h, usize::MAX);
    seek(&mut h, 40);
    let img = h.render().expect("render");
    let out = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("screenshots/main.png");
    std::fs::create_dir_all(out.parent().unwrap()).unwrap();
    img.save(&out).unwrap();
    eprintln!("wrote {}", out.display());
}

/// UI frame time while playing the demo: the app's own `ui` time and the harness step +
/// render (tessellation and the wgpu draw of the whole window).
#[test]
#[ignore]
fn frame_time() {
    let Some(mut h) = harness() else { return };
    wait_tracked(&mut h, usize::MAX);
    h.get_by_label("Play").click();
    let mut wall = Vec::new();
    for _ in 0..150 {
        let t = Instant::now();
        h.step();
        h.render().expect("render");
        wall.push(t.elapsed().as_secs_f32() * 1e3);
    }
    let stats = |mut v: Vec<f32>| {
        v.sort_by(f32::total_cmp);
        (v[v.len() / 2], v[(v.len() * 95) / 100])
    };
    let mut ui = h.state().frame_times_ms();
    ui.drain(..ui.len().saturating_sub(150));
    let (um, up) = stats(ui);
    let (wm, wp) = stats(wall);
    println!(
        "playing the demo, 1280 x 800: App::ui median {um:.2} ms, p95 {up:.2} ms; \
         step + render median {wm:.2} ms, p95 {wp:.2} ms (frame {})",
        h.state().current_frame()
    );
}
