//! The app under a user's abuse, in egui_kittest's harness on wgpu (lavapipe on a machine
//! without a GPU), window 1280 x 800, stepped with the real clock at about 60 Hz. For each
//! scenario: `App::ui` time per frame (p50 / p95 / max) while it runs, the most resident memory
//! above what the process held before it (against the image budget + 300 MB), and how it ended.
//!
//! - twenty 640 x 480 clips opened two UI frames apart, faster than they load;
//! - a 640 x 480 clip of 2,000 frames whose tracking is stopped half-way;
//! - a 3840 x 2160 clip (48 frames) played;
//! - a folder of 10,000 320 x 240 JPEG frames (a face) dropped on the window;
//! - the window closed while the clip's own bases are being built.
//!
//! `cargo bench --bench abuse` (clips made with the synth module in a temporary folder).

use eframe::egui;
use egui_kittest::Harness;
use facetrace::app::commands::Command;
use facetrace::app::frames::IMAGE_BUDGET_BYTES;
use facetrace::app::worker::Input;
use facetrace::app::{App, AppOptions};
use facetrace::eval::synth::{Synth, SynthOptions};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Resident memory of this process, MB (Linux).
fn rss_mb() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find(|l| l.starts_with("VmRSS:"))
        .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        .map_or(0.0, |kb| kb / 1024.0)
}

/// The UI frame times and the memory of one scenario, as it runs.
struct Watch {
    start: Instant,
    base_mb: f64,
    peak_mb: f64,
    ui_ms: Vec<f32>,
}

impl Watch {
    fn new() -> Watch {
        let base_mb = rss_mb();
        Watch {
            start: Instant::now(),
            base_mb,
            peak_mb: base_mb,
            ui_ms: Vec::new(),
        }
    }

    /// One UI frame at 60 Hz.
    fn step(&mut self, h: &mut Harness<'_, App>, clock: Instant) {
        h.input_mut().time = Some(clock.elapsed().as_secs_f64());
        h.step();
        self.ui_ms
            .push(*h.state().frame_times_ms().last().unwrap_or(&0.0));
        self.peak_mb = self.peak_mb.max(rss_mb());
        std::thread::sleep(Duration::from_millis(16));
    }

    /// Steps until `done` holds; panics after `limit_s`.
    fn until(
        &mut self,
        h: &mut Harness<'_, App>,
        clock: Instant,
        limit_s: f64,
        done: impl Fn(&App) -> bool,
    ) {
        let t0 = Instant::now();
        while !done(h.state()) {
            assert!(t0.elapsed().as_secs_f64() < limit_s, "timed out");
            self.step(h, clock);
        }
    }

    fn report(mut self, what: &str, outcome: String) {
        self.ui_ms.sort_by(f32::total_cmp);
        let at = |q: f64| self.ui_ms[((self.ui_ms.len() - 1) as f64 * q).round() as usize];
        let budget_mb = IMAGE_BUDGET_BYTES as f64 / (1 << 20) as f64;
        println!(
            "{what}: {:.1} s, {} UI frames, App::ui p50 {:.2} ms, p95 {:.2} ms, max {:.1} ms; \
             memory +{:.0} MB at most (budget {budget_mb:.0} MB + 300 MB); {outcome}",
            self.start.elapsed().as_secs_f64(),
            self.ui_ms.len(),
            at(0.5),
            at(0.95),
            self.ui_ms.last().unwrap_or(&0.0),
            self.peak_mb - self.base_mb,
        );
    }
}

/// A synthetic talking head, `distinct` frames rendered at `size`.
fn synth(distinct: usize, size: (u32, u32)) -> Synth {
    Synth::new(SynthOptions {
        frames: distinct,
        size,
        absent: None,
        ..SynthOptions::demo()
    })
    .expect("the synthetic head renders")
}

/// An H.264 clip of `frames` frames (the first `distinct` looped).
fn clip(dir: &Path, name: &str, frames: usize, distinct: usize, size: (u32, u32)) -> PathBuf {
    let p = dir.join(name);
    synth(distinct, size)
        .write_looped_mp4(&p, frames, distinct)
        .expect("the clip is written");
    p
}

fn harness(video: PathBuf) -> Harness<'static, App> {
    Harness::builder()
        .with_size(egui::vec2(1280.0, 800.0))
        .with_step_dt(1.0 / 60.0)
        .wgpu_setup(facetrace::app::frugal_wgpu(
            egui_kittest::wgpu::default_wgpu_setup(),
        ))
        .build_eframe(move |cc| {
            App::new(
                cc,
                AppOptions {
                    video: Some(video),
                    fresh_settings: true,
                    ..AppOptions::default()
                },
            )
        })
}

/// A path dropped on the window, as the windowing layer hands it over.
#[derive(Debug)]
struct Dropped(PathBuf);

impl egui::DroppedFile for Dropped {
    fn path(&self) -> &Path {
        &self.0
    }

    fn bytes(&self) -> Result<Vec<u8>, String> {
        std::fs::read(&self.0).map_err(|e| e.to_string())
    }
}

fn main() {
    // As the program does.
    facetrace::app::limit_heap_arenas();
    let dir = std::env::temp_dir().join(format!("facetrace-bench-abuse-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let small = clip(&dir, "small.mp4", 100, 25, (640, 480));
    let long = clip(&dir, "long.mp4", 2000, 50, (640, 480));
    let uhd = clip(&dir, "uhd.mp4", 48, 12, (3840, 2160));
    let folder = dir.join("frames");
    std::fs::create_dir_all(&folder).unwrap();
    let head = synth(25, (320, 240));
    let jpegs: Vec<Vec<u8>> = (0..25)
        .map(|t| {
            let mut bytes = Vec::new();
            head.frame(t)
                .0
                .rgb
                .write_to(
                    &mut std::io::Cursor::new(&mut bytes),
                    image::ImageFormat::Jpeg,
                )
                .unwrap();
            bytes
        })
        .collect();
    for i in 0..10_000 {
        std::fs::write(folder.join(format!("f{i:05}.jpg")), &jpegs[i % 25]).unwrap();
    }
    println!("clips made in {}", dir.display());

    let clock = Instant::now();
    let mut h = harness(small.clone());
    let mut w = Watch::new();
    w.until(&mut h, clock, 120.0, |a| a.tracked_frames().1);
    w.report(
        "open a 100-frame clip",
        format!("{} faces", h.state().clip().tracked()),
    );

    let mut w = Watch::new();
    for i in 0..20 {
        let p = dir.join(format!("copy{i:02}.mp4"));
        std::fs::copy(&small, &p).unwrap();
        h.state_mut().queue(Command::Open(Input::File(p)));
        w.step(&mut h, clock);
        w.step(&mut h, clock);
    }
    w.until(&mut h, clock, 120.0, |a| {
        !a.opening() && a.tracked_frames().1
    });
    w.report(
        "twenty clips opened two UI frames apart",
        format!(
            "{} shown, {:?} tracked",
            h.state().clip().name,
            h.state().tracked_frames()
        ),
    );

    let mut w = Watch::new();
    h.state_mut().queue(Command::Open(Input::File(long)));
    w.step(&mut h, clock);
    w.until(&mut h, clock, 60.0, |a| !a.opening());
    w.until(&mut h, clock, 600.0, |a| a.tracked_frames().0 >= 1000);
    h.state_mut().queue(Command::StopTracking);
    w.until(&mut h, clock, 60.0, |a| a.tracked_frames().1);
    h.state_mut().queue(Command::TogglePlay);
    for _ in 0..120 {
        w.step(&mut h, clock);
    }
    h.state_mut().queue(Command::Pause);
    w.report(
        "a 2,000-frame clip stopped half-way, then played",
        format!(
            "{:?} tracked, bases being built: {}",
            h.state().tracked_frames(),
            h.state().model_work()
        ),
    );

    let mut w = Watch::new();
    h.state_mut().queue(Command::Open(Input::File(uhd)));
    w.step(&mut h, clock);
    w.until(&mut h, clock, 60.0, |a| !a.opening());
    h.state_mut().queue(Command::TogglePlay);
    w.until(&mut h, clock, 600.0, |a| a.tracked_frames().1);
    h.state_mut().queue(Command::Pause);
    w.report(
        "a 3840 x 2160 clip of 48 frames, played while tracked",
        format!(
            "{} faces, {} MB of images",
            h.state().clip().tracked(),
            h.state().clip().images.bytes() >> 20
        ),
    );

    let mut w = Watch::new();
    h.input_mut()
        .dropped_files
        .push(std::sync::Arc::new(Dropped(folder)));
    w.step(&mut h, clock);
    w.until(&mut h, clock, 60.0, |a| !a.opening());
    h.state_mut().queue(Command::TogglePlay);
    w.until(&mut h, clock, 1200.0, |a| a.tracked_frames().1);
    h.state_mut().queue(Command::Pause);
    w.report(
        "a dropped folder of 10,000 JPEG frames, played while tracked",
        format!(
            "{:?} tracked, {} faces",
            h.state().tracked_frames(),
            h.state().clip().tracked()
        ),
    );

    let mut w = Watch::new();
    h.state_mut().queue(Command::Open(Input::File(small)));
    w.step(&mut h, clock);
    w.until(&mut h, clock, 120.0, App::model_work);
    let t = Instant::now();
    drop(h);
    let closed_ms = t.elapsed().as_secs_f64() * 1e3;
    w.report(
        "the window closed during the clip's NRSfM build",
        format!("closed in {closed_ms:.0} ms"),
    );
    std::fs::remove_dir_all(&dir).ok();
}
