//! The app on the stand-in camera (a synthetic talking head delivered in real time at 640 x 480,
//! 30 fps, one frame in 50 late by 1.5 intervals), in egui_kittest's harness on wgpu (lavapipe
//! without a GPU), window 1280 x 800, the window drawn at up to 60 Hz as a display would:
//! the latency from a frame's arrival to its display (p50 / p95 / max), the frames dropped,
//! and the frame rates of the camera, tracking and display, with the fit on (k = 10 and the
//! RMS curves). No real camera is involved.
//!
//! `cargo bench --bench live [-- SECONDS]` (default 30 s).

use eframe::egui;
use egui_kittest::Harness;
use facetrace::app::commands::Command;
use facetrace::app::worker::Input;
use facetrace::app::{App, AppOptions};
use std::time::{Duration, Instant};

fn main() {
    // As the program does.
    facetrace::app::limit_heap_arenas();
    let seconds: f64 = std::env::args()
        .skip(1)
        .find(|a| !a.starts_with('-'))
        .map_or(30.0, |s| s.parse().expect("SECONDS is a number"));
    let mut h = Harness::builder()
        .with_size(egui::vec2(1280.0, 800.0))
        .wgpu_setup(facetrace::app::frugal_wgpu(
            egui_kittest::wgpu::default_wgpu_setup(),
        ))
        .build_eframe(|cc| {
            App::new(
                cc,
                AppOptions {
                    fresh_settings: true,
                    ..AppOptions::default()
                },
            )
        });
    let clock = Instant::now();
    h.state_mut()
        .queue(Command::Open(Input::SyntheticCamera(Box::default())));
    let t0 = Instant::now();
    while h.state().opening() || h.state().clip().live.is_none() {
        assert!(t0.elapsed().as_secs() < 300, "the camera never opened");
        h.input_mut().time = Some(clock.elapsed().as_secs_f64());
        h.step();
        std::thread::sleep(Duration::from_millis(5));
    }
    println!(
        "camera open after {:.1} s (rendering its frames)",
        t0.elapsed().as_secs_f64()
    );
    let (t0, mut ui_ms) = (Instant::now(), Vec::new());
    let mut next_report = 10.0;
    while t0.elapsed().as_secs_f64() < seconds {
        let frame = Instant::now();
        h.input_mut().time = Some(clock.elapsed().as_secs_f64());
        h.step();
        ui_ms.push(*h.state().frame_times_ms().last().unwrap_or(&0.0));
        if t0.elapsed().as_secs_f64() >= next_report {
            next_report += 10.0;
            report(&h, t0.elapsed().as_secs_f64(), &mut ui_ms.clone());
        }
        // At most 60 Hz, as a display.
        let spent = frame.elapsed();
        if spent < Duration::from_micros(16_667) {
            std::thread::sleep(Duration::from_micros(16_667) - spent);
        }
    }
    report(&h, t0.elapsed().as_secs_f64(), &mut ui_ms);
}

fn report(h: &Harness<'_, App>, at_s: f64, ui_ms: &mut [f32]) {
    let clip = h.state().clip();
    let live = clip.live.as_ref().expect("a live clip");
    let l = &live.latency;
    let (camera, tracking) = live.rates().unwrap_or((0.0, 0.0));
    ui_ms.sort_by(f32::total_cmp);
    let p95 = ui_ms.get(ui_ms.len() * 95 / 100).copied().unwrap_or(0.0);
    println!(
        "{at_s:5.0} s: latency arrival to display p50 {:.1} ms, p95 {:.1} ms, max {:.1} ms \
         ({} frames shown; a frame interval is 33.3 ms); {} delivered, {} dropped; camera \
         {camera:.1} fps, tracking {tracking:.1} fps, display {:.1} fps; App::ui p95 {p95:.1} ms",
        l.quantile_ms(0.5),
        l.quantile_ms(0.95),
        l.max_ms(),
        l.len(),
        live.counts.delivered,
        live.counts.dropped,
        live.display_fps().unwrap_or(0.0),
    );
}
