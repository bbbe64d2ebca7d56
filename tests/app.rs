//! The desktop app in egui_kittest's headless harness (feature `gui`), on the embedded demo clip.
//! Rendering uses kittest's wgpu renderer, which prefers a CPU Vulkan adapter (lavapipe). Without
//! a Vulkan adapter the tests print a skip notice and pass, unless `FACETRACE_REQUIRE_GPU=1` (CI
//! sets it), when they fail. `UPDATE_SNAPSHOTS=1` rewrites tests/snapshots/app_main.png.
//!
//! Ignored (run by hand): `screenshot` writes the README's PNGs in screenshots/:
//! `cargo test --release --test app -- --ignored --nocapture`. The UI's frame times are measured
//! by `cargo bench --bench app`.
#![cfg(feature = "gui")]

use eframe::egui;
use egui::accesskit::Role;
use egui_kittest::kittest::Queryable;
use egui_kittest::{Harness, SnapshotOptions};
use facetrace::app::clip::ModelSource;
use facetrace::app::commands::Command;
use facetrace::app::worker::Input;
use facetrace::app::{App, AppOptions};
use facetrace::landmarks::asm::AsmModel;
use facetrace::pictures::render::{Gpu, GraphicsApi};
use std::time::{Duration, Instant};

fn have_gpu() -> bool {
    match Gpu::new(GraphicsApi::Vulkan) {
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
    harness_with(AppOptions::default())
}

fn harness_with(opts: AppOptions) -> Option<Harness<'static, App>> {
    if !have_gpu() {
        return None;
    }
    let h = Harness::builder()
        .with_size(egui::vec2(1280.0, 800.0))
        .wgpu_setup(facetrace::app::frugal_wgpu(
            egui_kittest::wgpu::default_wgpu_setup(),
        ))
        .build_eframe(move |cc| {
            App::new(
                cc,
                AppOptions {
                    fresh_settings: true,
                    hide_timings: true,
                    ..opts
                },
            )
        });
    Some(h)
}

/// Steps until the clip is tracked to the end and its own bases are built and in use.
fn wait_settled(h: &mut Harness<'_, App>) {
    wait_tracked(h, usize::MAX);
    h.step();
    step_while(h, 300, "the clip's own bases never came into use", |a| {
        a.model_work() || a.opening()
    });
    h.step();
}

/// A fresh folder of this test's own under the system's temporary folder.
fn test_dir(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("facetrace-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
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
    // The 3D view's expression ratio image is made in the background.
    step_while(h, 30, "the ratio image never came", App::view_pending);
    h.step();
    assert_eq!(h.state().current_frame(), frame);
}

#[test]
fn main_window_on_the_demo_clip_renders() {
    let Some(mut h) = harness() else { return };
    wait_settled(&mut h);
    let frames = facetrace::eval::synth::SynthOptions::demo().frames;
    assert_eq!(h.state().tracked_frames().0, frames);
    assert_eq!(*h.state().model_source(), ModelSource::OwnRobust);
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
    let dir = test_dir("app-test");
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
    wait_settled(&mut h);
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

#[test]
fn a_frame_larger_than_a_screen_is_drawn_from_a_smaller_copy() {
    use facetrace::app::frames::{FrameImage, SHOWN_MAX_PIXELS};
    let uhd = FrameImage::new(image::RgbImage::new(3840, 2160));
    assert_eq!(uhd.size(), (3840, 2160));
    assert_eq!(uhd.shown.dimensions(), (1920, 1080));
    assert_eq!(uhd.bytes(), (3840 * 2160 + 1920 * 1080) * 3);
    let hd = FrameImage::new(image::RgbImage::new(1920, 1080));
    assert!(std::sync::Arc::ptr_eq(&hd.full, &hd.shown));
    assert_eq!(hd.bytes(), SHOWN_MAX_PIXELS * 3);
}

#[test]
fn the_image_cache_keeps_the_frames_nearest_the_playhead() {
    use facetrace::app::frames::{FrameImage, ImageCache};
    let img = FrameImage::new(image::RgbImage::new(4, 4));
    let bytes = img.bytes();
    let mut c = ImageCache::new(10 * bytes);
    c.set_playhead(50);
    // Frames 0..100 arrive in order (as tracking delivers them): the ten nearest 50 stay.
    for i in 0..100 {
        c.offer(i, img.clone());
    }
    assert_eq!(c.len(), 10);
    assert!(c.bytes() <= 10 * bytes);
    let kept: Vec<usize> = (0..100).filter(|&i| c.get(i).is_some()).collect();
    assert!(
        kept.iter().all(|&i| i.abs_diff(50) <= 5),
        "kept {kept:?} around the playhead 50"
    );
    // The playhead moves: new frames near it push out the far ones.
    c.set_playhead(90);
    for i in 88..93 {
        c.offer(i, img.clone());
    }
    assert_eq!(c.len(), 10);
    assert!((88..93).all(|i| c.get(i).is_some()));
    assert!(c.get(45).is_none());
}

#[test]
fn a_task_wakes_the_ui_on_every_report_and_last_after_its_result() {
    use facetrace::app::task::Task;
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::Arc;
    let wakes = Arc::new(AtomicUsize::new(0));
    let w = wakes.clone();
    let mut t: Task<usize, &str> = Task::spawn(
        "test",
        Arc::new(move || {
            w.fetch_add(1, Ordering::SeqCst);
        }),
        |rep| {
            for i in 0..3 {
                rep.item(i);
            }
            rep.progress(0.5, "half");
            "done"
        },
    );
    // Three items, one progress report and the result: five wake-ups.
    let start = Instant::now();
    while wakes.load(Ordering::SeqCst) < 5 {
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "the task never woke the UI 5 times"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    // The last wake-up comes after the result was sent: one poll sees everything.
    assert_eq!(t.poll(), vec![0, 1, 2]);
    assert_eq!(t.progress(), Some((0.5, "half")));
    assert_eq!(t.result(), Some(&Ok("done")));
    assert!(t.finished());
    // A task that panics ends with an error, not a hang.
    let mut p: Task<(), ()> = Task::spawn("test-panic", Arc::new(|| {}), |_| panic!("on purpose"));
    while !p.finished() {
        assert!(start.elapsed() < Duration::from_secs(10));
        p.poll();
        std::thread::sleep(Duration::from_millis(1));
    }
    assert!(p.result().unwrap().is_err());
}

#[test]
fn a_finished_background_task_repaints_the_window_without_input() {
    let Some(mut h) = harness() else { return };
    wait_settled(&mut h);
    // The 3D view's expression ratio image is made in the background and wakes the window once
    // when it is done.
    step_while(
        &mut h,
        30,
        "the 3D view's picture never came",
        App::view_pending,
    );
    // Paused and idle: the window asks for no repaint.
    for _ in 0..3 {
        h.step();
    }
    assert!(
        !h.ctx.has_requested_repaint(),
        "an idle window keeps repainting"
    );
    // Build the paper's NRSfM on the clip; from now on the window is stepped only when it asked
    // for a repaint, as a real event loop with no input would.
    h.state_mut()
        .queue(Command::UseModel(ModelSource::OwnPaper));
    h.step();
    assert!(h.state().model_work());
    let start = Instant::now();
    while h.state().model_work() {
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "the build finished but the window was never woken to show it"
        );
        std::thread::sleep(Duration::from_millis(5));
        if h.ctx.has_requested_repaint() {
            h.step();
        }
    }
}

#[test]
fn after_tracking_the_clips_own_bases_are_in_use_and_switching_models_is_instant() {
    let Some(mut h) = harness() else { return };
    wait_settled(&mut h);
    assert_eq!(*h.state().model_source(), ModelSource::OwnRobust);
    assert_eq!(h.state().model().num_bases(), 20);
    seek(&mut h, 40);
    let own = h.state().rms_readout().expect("frame 40 has a fit");
    assert!(
        h.get_all_by_label_contains("3D model: this clip's bases")
            .count()
            >= 1
    );
    // The shipped model: refitted in the background, then in use.
    h.state_mut().queue(Command::UseModel(ModelSource::Shipped));
    h.step();
    step_while(&mut h, 120, "the refit never ended", App::model_work);
    h.step();
    h.step();
    assert_eq!(*h.state().model_source(), ModelSource::Shipped);
    let shipped = h
        .state()
        .rms_readout()
        .expect("a fit with the shipped model");
    assert!(
        (shipped - own).abs() > 1e-3,
        "the same RMS {own} with both models"
    );
    // Back to the clip's own bases: no work, the read-out restored on the next frame.
    h.state_mut()
        .queue(Command::UseModel(ModelSource::OwnRobust));
    h.step();
    assert!(!h.state().model_work(), "switching back started work");
    h.step();
    assert_eq!(*h.state().model_source(), ModelSource::OwnRobust);
    assert_eq!(h.state().rms_readout(), Some(own));
    // The exported track says which model it used.
    let dir = test_dir("model");
    let csv = dir.join("t.csv");
    h.state_mut().queue(Command::ExportTo(
        facetrace::app::export::Export::Track,
        csv.clone(),
    ));
    h.step();
    let text = std::fs::read_to_string(&csv).unwrap();
    assert!(
        text.lines().next().unwrap().contains("this clip's bases"),
        "{}",
        text.lines().next().unwrap()
    );
    let rows = facetrace::io::track_csv::read_track(&csv).unwrap().rows;
    assert_eq!(
        rows.iter().filter(|r| r.shape.is_some()).count(),
        h.state().clip().tracked()
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_long_h264_clip_plays_in_real_time_with_its_images_and_3d_faces() {
    // 64 frames of budget: the clip overflows it 47 times. 250 rendered frames looped
    // (rendering is the slow part).
    let budget = 64 * 640 * 480 * 3;
    let Some((mut h, dir)) = harness_on_clip("long.mp4", 3000, 250, (640, 480), Some(budget))
    else {
        return;
    };
    // Play while it is being tracked, then after, with a jump in between.
    let start = Instant::now();
    let play_for = |h: &mut Harness<'_, App>, seconds: f64| {
        h.state_mut().stats = Default::default();
        let from = h.state().current_frame();
        let t0 = Instant::now();
        if !h.state().play.playing {
            h.state_mut().queue(Command::TogglePlay);
        }
        while t0.elapsed().as_secs_f64() < seconds {
            // The real clock drives egui's frame time, as in a window.
            h.input_mut().time = Some(start.elapsed().as_secs_f64());
            h.step();
            std::thread::sleep(Duration::from_millis(8));
        }
        h.state_mut().queue(Command::Pause);
        h.step();
        let s = h.state().stats;
        let played = h.state().current_frame() - from;
        (s, played, t0.elapsed().as_secs_f64())
    };
    wait_tracked(&mut h, 200);
    let during = play_for(&mut h, 4.0);
    wait_settled(&mut h);
    assert_eq!(h.state().tracked_frames().0, 3000);
    h.state_mut().queue(Command::Seek(1500));
    h.step();
    let after = play_for(&mut h, 6.0);
    let clip_images = h.state().clip().images.bytes();
    for (when, (s, played, secs)) in [("during tracking", during), ("after tracking", after)] {
        eprintln!("{when}: {s:?}, {played} frames in {secs:.1} s");
        assert!(s.drawn > 50, "{when}: only {} frames drawn", s.drawn);
        assert!(
            s.with_image as f64 >= 0.99 * s.drawn as f64,
            "{when}: {} of {} frames drawn showed their image",
            s.with_image,
            s.drawn
        );
        assert!(
            s.with_face as f64 >= 0.99 * s.drawn as f64,
            "{when}: {} of {} frames drawn showed their 3D face",
            s.with_face,
            s.drawn
        );
        // At the clip's 25 fps (the harness is slower than a window, so allow a margin).
        let rate = played as f64 / secs;
        assert!(
            rate > 15.0 && rate < 30.0,
            "{when}: played at {rate:.1} fps"
        );
    }
    assert!(clip_images <= budget, "{clip_images} bytes of images kept");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn exports_write_the_track_the_3d_face_and_the_view() {
    use facetrace::app::export::Export;
    let Some(mut h) = harness() else { return };
    wait_tracked(&mut h, 30);
    seek(&mut h, 20);
    let dir = test_dir("export");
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
    let track = facetrace::io::track_csv::read_track(&dir.join("track.csv")).unwrap();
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
    // facetrace's side names the cascade's last step, the local one, where it comes to it.
    let cascade_stages = AsmModel::default_model().cascade.unwrap().stages.len();
    h.state_mut().teach.step[1] = cascade_stages;
    h.step();
    h.step();
    assert_eq!(h.state().teach.shown_step(1).unwrap().level, cascade_stages);
    assert_eq!(
        h.get_all_by_label_contains("the local step, each landmark moved")
            .count(),
        1
    );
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
    // Fit with the robust bases built from the clip: every frame is refitted with them.
    step_while(
        &mut h,
        120,
        "the clip's own bases never came",
        App::model_work,
    );
    h.get_all_by_label("fit with these bases")
        .nth(1)
        .unwrap()
        .click();
    h.step();
    h.step();
    step_while(&mut h, 60, "the refit never ended", App::model_work);
    h.step();
    assert_eq!(h.state().model().num_bases(), 5);
    assert!(matches!(h.state().model_source(), ModelSource::Teaching(_)));
    seek(&mut h, 10);
    assert!(
        h.state().rms_readout().is_some(),
        "no fit with the new bases"
    );
    // Texture: the frame's expression ratio pictures are made in the background, then shown.
    h.state_mut().teach.tab = Tab::Texture;
    h.step();
    step_while(&mut h, 30, "the ratio pictures never came", |a| {
        a.teach.texture_pending()
    });
    h.step();
    assert_eq!(h.get_all_by_label("neutral (the clip's)").count(), 1);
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
    // The reshaped face's expression ratio image is made in the background.
    step_while(&mut h, 30, "the ratio image never came", App::view_pending);
    h.step();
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
    let dir = test_dir("app-bad");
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

/// A synthetic H.264 clip in `dir`: `frames` frames at `size`, 25 fps (a keyframe every 50),
/// the first `distinct` rendered frames looped.
fn synth_clip(
    dir: &std::path::Path,
    name: &str,
    frames: usize,
    distinct: usize,
    size: (u32, u32),
) -> std::path::PathBuf {
    use facetrace::eval::synth::{Synth, SynthOptions};
    let path = dir.join(name);
    let synth = Synth::new(SynthOptions {
        frames: distinct,
        size,
        absent: None,
        ..SynthOptions::demo()
    })
    .unwrap();
    synth.write_looped_mp4(&path, frames, distinct).unwrap();
    path
}

/// A harness that has opened a [`synth_clip`] made in a folder of its own (returned, to
/// remove), with an image budget of `budget` bytes (None: the default).
fn harness_on_clip(
    name: &str,
    frames: usize,
    distinct: usize,
    size: (u32, u32),
    budget: Option<usize>,
) -> Option<(Harness<'static, App>, std::path::PathBuf)> {
    if !have_gpu() {
        return None;
    }
    let dir = test_dir(name);
    let clip = synth_clip(&dir, name, frames, distinct, size);
    let mut h = harness_with(AppOptions {
        video: Some(clip),
        image_budget_bytes: budget,
        ..AppOptions::default()
    })?;
    step_while(&mut h, 120, "the clip never opened", App::opening);
    Some((h, dir))
}

#[test]
fn twenty_files_opened_faster_than_they_load_leave_the_last_one_shown() {
    let Some(mut h) = harness() else { return };
    wait_tracked(&mut h, 10);
    let dir = test_dir("twenty");
    let clip = synth_clip(&dir, "clip.mp4", 40, 40, (320, 240));
    let mut last = None;
    for i in 0..20 {
        let p = dir.join(format!("clip{i:02}.mp4"));
        std::fs::copy(&clip, &p).unwrap();
        h.state_mut().queue(Command::Open(Input::File(p.clone())));
        h.step();
        last = Some(p);
    }
    step_while(&mut h, 60, "still opening", App::opening);
    wait_settled(&mut h);
    let name = last
        .unwrap()
        .file_name()
        .unwrap()
        .to_string_lossy()
        .into_owned();
    assert_eq!(h.state().clip().name, name);
    assert_eq!(h.state().tracked_frames(), (40, true));
    assert!(h.state().errors.is_empty(), "{:?}", h.state().errors);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn stopping_tracking_half_way_keeps_what_was_tracked_and_builds_no_bases() {
    let Some((mut h, dir)) = harness_on_clip("stop.mp4", 400, 400, (320, 240), None) else {
        return;
    };
    wait_tracked(&mut h, 30);
    h.get_by_label("Stop tracking").click();
    h.step();
    step_while(&mut h, 30, "tracking never stopped", |a| {
        !a.tracked_frames().1
    });
    for _ in 0..5 {
        h.step();
    }
    let (n, done) = h.state().tracked_frames();
    assert!(done && (30..400).contains(&n), "{n} frames tracked");
    assert!(!h.state().model_work(), "bases were built after a cancel");
    assert_eq!(*h.state().model_source(), ModelSource::Shipped);
    // Still a clip: seek and step.
    seek(&mut h, n - 1);
    h.get_by_label("<").click();
    h.step();
    h.step();
    assert_eq!(h.state().current_frame(), n - 2);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_3840_x_2160_clip_opens_tracks_and_keeps_to_the_image_budget() {
    let budget = 4 * 3840 * 2160 * 3;
    let Some((mut h, dir)) = harness_on_clip("uhd.mp4", 12, 12, (3840, 2160), Some(budget)) else {
        return;
    };
    wait_tracked(&mut h, usize::MAX);
    assert_eq!(h.state().tracked_frames(), (12, true));
    assert!(
        h.state().clip().tracked() >= 10,
        "{} faces",
        h.state().clip().tracked()
    );
    assert!(h.state().clip().images.bytes() <= budget);
    seek(&mut h, 11);
    step_while(&mut h, 30, "frame 11 never decoded", |a| {
        a.clip().images.get(11).is_none()
    });
    // What the frame server plans its frames ahead with is what a frame holds: the full frame
    // and the smaller copy it is drawn from.
    let clip = h.state().clip();
    assert_eq!(clip.frame_bytes(), clip.images.get(11).unwrap().bytes());
    std::fs::remove_dir_all(&dir).ok();
}

/// A path dropped on the window, as the windowing layer hands it over.
#[derive(Debug)]
struct Dropped(std::path::PathBuf);

impl egui::DroppedFile for Dropped {
    fn path(&self) -> &std::path::Path {
        &self.0
    }

    fn bytes(&self) -> Result<Vec<u8>, String> {
        std::fs::read(&self.0).map_err(|e| e.to_string())
    }
}

#[test]
fn a_dropped_folder_of_10000_images_is_tracked_while_the_ui_answers() {
    let Some(mut h) = harness() else { return };
    wait_tracked(&mut h, 10);
    let dir = test_dir("10k");
    let mut png = Vec::new();
    image::RgbImage::from_pixel(32, 24, image::Rgb([90, 90, 90]))
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    for i in 0..10_000 {
        std::fs::write(dir.join(format!("f{i:05}.png")), &png).unwrap();
    }
    h.input_mut()
        .dropped_files
        .push(std::sync::Arc::new(Dropped(dir.clone())));
    h.step();
    step_while(&mut h, 60, "the folder never opened", App::opening);
    // While it is tracked, the transport answers at once.
    h.get_by_label(">").click();
    h.step();
    h.step();
    assert_eq!(h.state().current_frame(), 1);
    wait_tracked(&mut h, usize::MAX);
    assert_eq!(h.state().tracked_frames(), (10_000, true));
    // Grey frames have no face: said in the window, nothing built.
    h.step();
    h.get_by_label_contains("no face found in any frame");
    assert!(!h.state().model_work());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn closing_the_window_during_an_nrsfm_build_returns_at_once() {
    let Some(mut h) = harness() else { return };
    wait_tracked(&mut h, usize::MAX);
    h.step();
    assert!(
        h.state().model_work(),
        "the clip's own bases are not being built"
    );
    let t = Instant::now();
    drop(h);
    assert!(
        t.elapsed() < Duration::from_secs(2),
        "closing took {:?}",
        t.elapsed()
    );
}

#[test]
fn a_frame_that_cannot_be_decoded_keeps_its_place_and_says_why() {
    use facetrace::eval::synth::{Synth, SynthOptions};
    if !have_gpu() {
        return;
    }
    let dir = test_dir("damaged");
    let synth = Synth::new(SynthOptions {
        frames: 30,
        size: (320, 240),
        absent: None,
        ..SynthOptions::demo()
    })
    .unwrap();
    for i in 0..30 {
        let p = dir.join(format!("f{i:02}.png"));
        synth.frame(i).0.rgb.save(&p).unwrap();
    }
    std::fs::write(dir.join("f10.png"), b"\x89PNG\r\n\x1a\n but not a picture").unwrap();
    let Some(mut h) = harness_with(AppOptions {
        video: Some(dir.clone()),
        ..AppOptions::default()
    }) else {
        return;
    };
    step_while(&mut h, 60, "the folder never opened", App::opening);
    wait_tracked(&mut h, usize::MAX);
    let c = h.state().clip();
    assert_eq!(c.frames.len(), 30, "every frame keeps its place");
    assert_eq!(c.error, None, "damage is not an error that ends the clip");
    assert_eq!(c.damage_spans(), std::slice::from_ref(&(10..11)));
    assert_eq!(c.damaged(), 1);
    assert!(c.frames[10].damage.as_deref().unwrap().contains("f10.png"));
    // After the gap the face is found again by detection.
    assert!(c.frames[11].track.shape.is_some() && c.frames[11].track.detected);
    seek(&mut h, 10);
    h.get_by_label("DAMAGED: not decoded");
    h.get_by_label_contains("1 could not be decoded");
    assert!(h.state().clip().images.failure(10).is_some());
    std::fs::remove_dir_all(&dir).ok();
}

/// Opens the stand-in camera (`frames` frames) in a window that shows the demo clip first.
fn open_synthetic_camera(h: &mut Harness<'_, App>, frames: usize) {
    wait_tracked(h, 5);
    h.state_mut().queue(Command::Open(synthetic_camera(frames)));
    h.step();
    step_while(h, 120, "the camera never opened", App::opening);
}

/// A 320 x 240 stand-in camera at 30 fps for `frames` frames.
fn synthetic_camera(frames: usize) -> Input {
    use facetrace::eval::synth::live::LiveOptions;
    use facetrace::eval::synth::SynthOptions;
    Input::SyntheticCamera(Box::new(LiveOptions {
        clip: SynthOptions {
            size: (320, 240),
            fps: 30.0,
            ..LiveOptions::default().clip
        },
        distinct: 40,
        late_every: 25,
        frames: Some(frames),
        ..LiveOptions::default()
    }))
}

#[test]
fn a_live_camera_is_tracked_shown_recorded_and_replays_to_the_same_track() {
    let Some(mut h) = harness() else { return };
    open_synthetic_camera(&mut h, 150);
    assert!(h.state().clip().live.is_some());
    h.get_by_label("Stop camera");
    h.get_by_label_contains("dropped");
    let dir = test_dir("live-app");
    let mp4 = dir.join("live.mp4");
    h.state_mut().queue(Command::Record(mp4.clone()));
    // Real time: the camera delivers 150 frames in 5 s; the window shows the newest.
    step_while(&mut h, 60, "the camera never ended", |a| {
        !a.tracked_frames().1
    });
    for _ in 0..5 {
        h.step();
    }
    let app = h.state();
    let clip = app.clip();
    let live = clip.live.as_ref().unwrap();
    let dropped = live.counts.dropped;
    assert_eq!(live.counts.delivered, 150);
    assert_eq!(
        live.counts.dropped,
        150 - clip.frames.len(),
        "each frame is tracked or counted dropped"
    );
    assert!(
        clip.tracked() + 10 >= clip.frames.len(),
        "{} with a face",
        clip.tracked()
    );
    // Latency from arrival to display: bounded (a queue would grow it by a frame a frame).
    assert!(
        live.latency.len() >= 30,
        "{} frames shown",
        live.latency.len()
    );
    assert!(
        live.latency.quantile_ms(0.95) < 500.0,
        "latency p95 {} ms",
        live.latency.quantile_ms(0.95)
    );
    assert!(app.errors.is_empty(), "{:?}", app.errors);
    // The recording was written out when the camera ended.
    let rec = app
        .last_recording()
        .expect("the recording was finished")
        .clone();
    assert_eq!(rec.mp4, mp4);
    let first = clip.frames.len() - rec.frames;
    assert!(rec.frames >= 100, "{} frames recorded", rec.frames);
    let live_shapes: Vec<_> = clip.frames[first..].iter().map(|f| f.track.shape).collect();
    // "Build this person's bases": the camera's clip gets its own bases, as a file does.
    wait_settled(&mut h);
    assert_eq!(*h.state().model_source(), ModelSource::OwnRobust);
    // The recording replays like a file, to the same track.
    h.state_mut()
        .queue(Command::Open(Input::File(rec.mp4.clone())));
    h.step();
    step_while(&mut h, 60, "the recording never opened", App::opening);
    wait_tracked(&mut h, usize::MAX);
    let replay = h.state().clip();
    assert!(replay.live.is_none());
    assert_eq!(replay.frames.len(), rec.frames);
    let errors: Vec<f32> = replay
        .frames
        .iter()
        .zip(&live_shapes)
        .filter_map(|(f, l)| {
            Some(facetrace::eval::metrics::nme(
                f.track.shape.as_ref()?,
                l.as_ref()?,
            ))
        })
        .collect();
    assert!(
        errors.len() + 10 >= rec.frames,
        "{} frames compared",
        errors.len()
    );
    let mean = errors.iter().sum::<f32>() / errors.len() as f32;
    eprintln!(
        "replay NME against the live track {:.3} % over {} frames ({} dropped live)",
        100.0 * mean,
        errors.len(),
        dropped
    );
    // Issue 22's target is 0.5 %; measured here 0.21 % (0.42–0.52 % while the tracker's check
    // missed most turned faces and restarted the cascade from a box the coding moves).
    assert!(mean <= 0.004, "replay NME against the live track {mean}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_live_cameras_own_bases_are_built_and_fitted_while_it_runs() {
    let Some(mut h) = harness() else { return };
    open_synthetic_camera(&mut h, 900);
    step_while(&mut h, 60, "too few live frames", |a| {
        a.clip().frames.len() < 60
    });
    // "Build this person's bases" while the camera runs: from the frames so far, then the
    // camera's next frames are fitted with them and the earlier ones refitted.
    h.state_mut()
        .queue(Command::UseModel(ModelSource::OwnRobust));
    step_while(&mut h, 120, "the live bases never came into use", |a| {
        *a.model_source() != ModelSource::OwnRobust
    });
    let clip = h.state().clip();
    assert!(clip.is_live(), "the camera still runs");
    let set = clip.fit_set();
    let built_from = set.bases_from.expect("built while live");
    assert!(built_from >= 60, "bases from {built_from} frames");
    assert!(set
        .label()
        .contains(&format!("from the first {built_from} frames")));
    assert_eq!(
        set.frames.len(),
        clip.frames.len(),
        "every frame has its fit"
    );
    let switched = clip.frames.len();
    step_while(&mut h, 60, "the camera stalled", |a| {
        a.clip().frames.len() < switched + 30
    });
    let clip = h.state().clip();
    let set = clip.fit_set();
    assert_eq!(*h.state().model_source(), ModelSource::OwnRobust);
    assert_eq!(
        set.frames.len(),
        clip.frames.len(),
        "new frames are fitted with it"
    );
    let fitted = set.frames[switched..]
        .iter()
        .filter(|o| o.fit.is_some())
        .count();
    assert!(
        fitted >= 25,
        "{fitted} of 30 new frames fitted with the live bases"
    );
    assert!(h.state().errors.is_empty(), "{:?}", h.state().errors);
    // Stopped, the camera's clip gets bases from all its frames, as a file does.
    h.state_mut().queue(Command::StopTracking);
    wait_settled(&mut h);
    let clip = h.state().clip();
    assert_eq!(*h.state().model_source(), ModelSource::OwnRobust);
    assert_eq!(clip.fit_set().bases_from, None);
    assert_eq!(clip.fit_set().frames.len(), clip.frames.len());
}

#[test]
fn no_camera_shows_an_error_in_the_window_and_the_clip_stays() {
    let Some(mut h) = harness() else { return };
    wait_tracked(&mut h, 5);
    h.get_by_label("Open camera…").click();
    h.step();
    step_while(&mut h, 30, "the cameras were never listed", |a| {
        a.camera_dialog.listing()
    });
    h.step();
    h.step();
    let errors = h.state().errors.clone();
    assert_eq!(errors.len(), 1, "{errors:?}");
    let e = &errors[0];
    assert!(
        e.contains("no camera found") || e.contains("no camera support"),
        "{e}"
    );
    h.get_by_label_contains(&format!("Error: {e}"));
    // A camera asked for by number: its error, and the demo clip stays.
    h.state_mut().queue(Command::Open(Input::Camera {
        index: 7,
        mode: None,
    }));
    h.step();
    step_while(&mut h, 30, "still opening", App::opening);
    h.step();
    let errors = &h.state().errors;
    assert_eq!(errors.len(), 2, "{errors:?}");
    assert!(errors[1].contains("camera"), "{}", errors[1]);
    assert!(h.state().clip().live.is_none());
    assert!(h.state().tracked_frames().0 >= 5);
}
