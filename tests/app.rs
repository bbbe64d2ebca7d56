//! The desktop app in egui_kittest's headless harness (feature `gui`), on the embedded demo clip.
//! Rendering uses kittest's wgpu renderer, which prefers a CPU Vulkan adapter (lavapipe). Without
//! a Vulkan adapter the tests print a skip notice and pass, unless `FACETRACE_REQUIRE_GPU=1` (CI
//! sets it), when they fail. `UPDATE_SNAPSHOTS=1` rewrites tests/snapshots/app_main.png.
//!
//! Ignored (run by hand): `screenshot` writes the README's PNGs in screenshots/, and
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

/// Steps the UI while `busy` holds, failing with `what` after `limit_s` seconds.
fn step_while(h: &mut Harness<'_, App>, limit_s: u64, what: &str, busy: impl Fn(&App) -> bool) {
    let start = Instant::now();
    while busy(h.state()) {
        assert!(start.elapsed() < Duration::from_secs(limit_s), "{what}");
        h.step();
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Clicks the teaching view's NRSfM build button and waits for both builds.
fn build_bases(h: &mut Harness<'_, App>) {
    h.get_by_label("build the bases from this track (paper and robust)")
        .click();
    // The click starts the builds on the next frame (earlier builds may still read as done).
    h.step();
    step_while(h, 120, "NRSfM never finished", |a| !a.teach.builds_done());
    h.step();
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
    let frames = facetrace::synth::SynthOptions::demo().frames;
    assert_eq!(h.state().tracked_frames().0, frames);
    seek(&mut h, 40);
    assert!(h.state().rms_readout().is_some(), "frame 40 has a fit");
    // The demo's truth: its landmarks toggle and the errors against it.
    h.get_by_label("truth");
    h.get_by_label("pose error");
    h.get_by_label("landmark NME");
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
    h.step();
    step_while(&mut h, 30, "still opening", App::opening);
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
    use facetrace::app::teach::Tab;
    let Some(mut h) = harness() else { return };
    wait_tracked(&mut h, usize::MAX);
    seek(&mut h, 40);
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("screenshots");
    std::fs::create_dir_all(&dir).unwrap();
    let save = |h: &mut Harness<'_, App>, name: &str| {
        let out = dir.join(name);
        h.render().expect("render").save(&out).unwrap();
        eprintln!("wrote {}", out.display());
    };
    save(&mut h, "main.png");
    h.state_mut().teach.open = true;
    for _ in 0..3 {
        h.step();
    }
    save(&mut h, "teaching-asm.png");
    h.state_mut().teach.tab = Tab::Nrsfm;
    h.state_mut().teach.bases = 5;
    h.step();
    build_bases(&mut h);
    for _ in 0..3 {
        h.step();
    }
    save(&mut h, "teaching-nrsfm.png");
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

#[test]
fn the_frame_cache_keeps_to_its_budget_and_decodes_dropped_frames_again() {
    use facetrace::app::worker::Worker;
    use facetrace::synth::{Synth, SynthOptions};
    let opts = SynthOptions::demo();
    let frame_bytes = (opts.size.0 * opts.size.1 * 3) as usize;
    let w = Worker::start(
        Input::Demo,
        facetrace::face3d::default_model(),
        10,
        20 * frame_bytes,
        || {},
    );
    let start = Instant::now();
    while !w.cache.lock().done {
        assert!(
            start.elapsed() < Duration::from_secs(300),
            "tracking stalled"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    {
        let c = w.cache.lock();
        assert_eq!(c.frames.len(), opts.frames);
        assert!(
            c.image_bytes <= 20 * frame_bytes,
            "{} bytes kept",
            c.image_bytes
        );
        assert_eq!(c.frames.iter().filter(|e| e.image.is_some()).count(), 20);
        assert!(c.frames[0].image.is_none());
    }
    w.request_image(0);
    while w.cache.lock().frames[0].image.is_none() {
        assert!(
            start.elapsed() < Duration::from_secs(300),
            "frame 0 never came back"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    let again = w.cache.lock().frames[0].image.clone().unwrap();
    let truth = Synth::new(opts).unwrap().frame(0).0.rgb;
    assert_eq!(*again, truth);
}

#[test]
fn exports_write_the_track_the_3d_face_and_the_view() {
    use facetrace::app::export::Export;
    let Some(mut h) = harness() else { return };
    wait_tracked(&mut h, 30);
    seek(&mut h, 20);
    let dir = std::env::temp_dir().join(format!("facetrace-export-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for (what, name) in [
        (Export::Track, "track.csv"),
        (Export::Mesh, "face.obj"),
        (Export::Mesh, "face.ply"),
        (Export::View, "view.png"),
    ] {
        h.state_mut().queue(Command::ExportTo(what, dir.join(name)));
        h.step();
        assert!(
            h.state().errors.is_empty(),
            "{name}: {:?}",
            h.state().errors
        );
        assert!(dir.join(name).exists(), "{name} not written");
    }
    let track = facetrace::track_csv::read_track(&dir.join("track.csv")).unwrap();
    assert!(track.rows.len() >= 30);
    assert!(dir.join("face.png").exists() && dir.join("face.mtl").exists());
    let view = image::open(dir.join("view.png")).unwrap();
    assert!(view.width() > 16);
    assert!(h.state().notice.as_deref().unwrap().contains("view.png"));
    // A path that cannot be written is an error in the window, and the app goes on.
    h.state_mut().queue(Command::ExportTo(
        Export::Track,
        dir.join("no/such/dir/t.csv"),
    ));
    h.step();
    assert!(
        h.state().errors.iter().any(|e| e.contains("t.csv")),
        "{:?}",
        h.state().errors
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn teaching_views_step_the_search_morph_the_shape_and_show_the_rank_cut() {
    use facetrace::app::teach::Tab;
    let Some(mut h) = harness() else { return };
    wait_tracked(&mut h, usize::MAX);
    seek(&mut h, 10);
    h.get_by_label("Teaching views").click();
    h.step();
    h.step();
    assert!(h.state().teach.open);
    // ASM: one step forward on the paper's side changes the step and the plotted profile.
    let landmark = h.state().teach.landmark;
    let first = h.state().teach.shown_step(0).expect("a trace").clone();
    h.get_all_by_label("step >").next().unwrap().click();
    h.step();
    h.step();
    assert_eq!(h.state().teach.step[0], 1);
    let second = h.state().teach.shown_step(0).unwrap().clone();
    assert_ne!(
        first.landmarks[landmark].profile, second.landmarks[landmark].profile,
        "the plotted profile did not change"
    );
    assert!(first.level >= second.level);
    // Shape modes: moving mode 0's slider moves the drawn shape.
    h.state_mut().teach.tab = Tab::Modes;
    h.step();
    let mean = h.state().teach.mode_shape();
    h.get_by_role_and_label(Role::Slider, "mode 0")
        .set_value_accesskit(0.05);
    h.step();
    h.step();
    let moved = h.state().teach.mode_shape();
    assert!(
        moved.mean_distance(&mean) > 1e-4,
        "mode 0 did not move the shape"
    );
    // NRSfM: build from the clip's own track; the panel shows the rank cut.
    h.state_mut().teach.tab = Tab::Nrsfm;
    h.state_mut().teach.bases = 5;
    h.step();
    build_bases(&mut h);
    assert!(h.get_all_by_label_contains("3(m + 1) = 18").count() >= 1);
    // Corrected for perspective with the clip's camera by default, and it says so.
    assert!(h.state().teach.perspective);
    assert!(
        h.get_all_by_label_contains("perspective correction (fx")
            .count()
            >= 1
    );
    // The skull anchor is off by default (the paper's bases); ticked, the robust build reports
    // the turn it moved into the rotations, and the paper's build is left as it was.
    assert!(!h.state().teach.skull_anchor);
    assert_eq!(h.query_all_by_label_contains("skull anchor:").count(), 0);
    h.get_by_label("anchor on the skull").click();
    h.step();
    assert!(h.state().teach.skull_anchor);
    build_bases(&mut h);
    assert_eq!(h.get_all_by_label_contains("skull anchor:").count(), 1);
    // Fit with the robust bases built from the clip: the clip is re-tracked with them.
    h.get_all_by_label("fit with these bases")
        .nth(1)
        .unwrap()
        .click();
    h.step();
    h.step();
    assert_eq!(h.state().model().num_bases(), 5);
    assert!(h.state().settings.k <= 5);
    step_while(&mut h, 60, "the re-track never started", App::opening);
    wait_tracked(&mut h, 20);
    seek(&mut h, 10);
    assert!(
        h.state().rms_readout().is_some(),
        "no fit with the new bases"
    );
}

#[test]
fn a_basis_slider_changes_the_3d_view() {
    let Some(mut h) = harness() else { return };
    wait_tracked(&mut h, 30);
    seek(&mut h, 20);
    let before = h.state().view_image().expect("a 3D view").clone();
    h.get_by_role_and_label(Role::Slider, "basis i")
        .set_value_accesskit(1.0);
    h.step();
    h.step();
    assert_eq!(h.state().settings.basis, 1);
    h.get_by_role_and_label(Role::Slider, "coefficient")
        .set_value_accesskit(4.0);
    for _ in 0..3 {
        h.step();
    }
    let after = h.state().view_image().expect("a 3D view");
    assert_eq!(before.dimensions(), after.dimensions());
    let changed = before
        .pixels()
        .zip(after.pixels())
        .filter(|(a, b)| a != b)
        .count();
    assert!(
        changed > 500,
        "only {changed} pixels of the 3D view changed"
    );
}

#[test]
fn every_kind_of_bad_file_shows_an_error_and_the_clip_stays() {
    let Some(mut h) = harness() else { return };
    wait_tracked(&mut h, 10);
    let dir = std::env::temp_dir().join(format!("facetrace-app-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let png0 = {
        // A PNG that declares 0 x 0.
        let mut v = Vec::new();
        image::RgbImage::new(1, 1)
            .write_to(&mut std::io::Cursor::new(&mut v), image::ImageFormat::Png)
            .unwrap();
        v[16..24].copy_from_slice(&[0; 8]);
        v
    };
    let mut mp4 = vec![0, 0, 0, 24];
    mp4.extend_from_slice(b"ftypisom\0\0\x02\0isomavc1");
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("empty.mp4", Vec::new()),
        (
            "noise.webm",
            (0..4096u32)
                .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
                .collect(),
        ),
        ("header_only.mp4", mp4),
        ("zero.png", png0),
        ("cut.gif", b"GIF89a\x10\x00".to_vec()),
    ];
    for (name, bytes) in cases {
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        h.state_mut().errors.clear();
        h.state_mut().queue(Command::Open(Input::File(p)));
        h.step();
        step_while(&mut h, 30, &format!("{name}: still opening"), App::opening);
        h.step();
        assert!(
            h.state().errors.iter().any(|e| e.contains(name)),
            "{name}: {:?}",
            h.state().errors
        );
        assert!(
            h.state().tracked_frames().0 >= 10,
            "{name}: the demo clip is gone"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}
