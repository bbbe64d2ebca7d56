//! The live path up to the device, driven by the paced synthetic camera (no camera exists on
//! these machines): frames dropped, not queued, when tracking falls behind, with the latency
//! bounded; a recording that replays to the same track; clear errors where there is no camera.

use facetrace::eval::metrics::nme;
use facetrace::eval::synth::live::{LiveOptions, SynthLive};
use facetrace::eval::synth::SynthOptions;
use facetrace::io::record::Recorder;
use facetrace::io::track_csv::read_track;
use facetrace::io::video::camera;
use facetrace::io::video::live::Capture;
use facetrace::pipeline::{self, Item, Pipeline};
use facetrace::shape::Shape;
use std::sync::Arc;
use std::time::Duration;

/// A 320 x 240 stand-in camera at `fps`, `frames` frames, one in `late_every` late.
fn camera(fps: f64, frames: usize, late_every: usize) -> Box<SynthLive> {
    Box::new(
        SynthLive::new(LiveOptions {
            clip: SynthOptions {
                size: (320, 240),
                fps,
                ..LiveOptions::default().clip
            },
            distinct: 40,
            late_every,
            frames: Some(frames),
            ..LiveOptions::default()
        })
        .unwrap(),
    )
}

#[test]
fn tracking_that_falls_behind_drops_frames_and_its_latency_stays_bounded() {
    // 60 fps, while each frame takes the consumer at least 50 ms: three frames in four cannot
    // be tracked. Queued, the last frame would wait about 100 x 50 ms = 5 s.
    let capture = Capture::start(camera(60.0, 120, 20)).unwrap();
    let mut pipeline = Pipeline::with_fit(facetrace::face3d::default_model(), 10);
    let mut device = Vec::new();
    let summary = pipeline::run_live(&capture, &mut pipeline, &mut |item| {
        assert_eq!(
            item.frame.index,
            device.len(),
            "tracked frames are numbered 0, 1, ..."
        );
        device.push(item.device_index);
        std::thread::sleep(Duration::from_millis(50));
        true
    });
    assert!(summary.error.is_none(), "{:?}", summary.error);
    assert_eq!(summary.counts.delivered, 120);
    assert_eq!(summary.tracked + summary.counts.dropped, 120);
    assert!(summary.counts.dropped >= 60, "{:?}", summary.counts);
    assert_eq!(*device.last().unwrap(), 119, "the newest frame is tracked");
    // Every frame not tracked was counted dropped.
    let gaps: usize = device.windows(2).map(|w| w[1] - w[0] - 1).sum::<usize>() + device[0];
    assert_eq!(gaps, summary.counts.dropped);
    // Each frame tracked was the newest: at most a frame interval old when taken, plus the
    // tracking itself (a few ms; generous for a loaded machine).
    let l = &summary.latency;
    assert!(l.max_ms() < 500.0, "latency grew: max {} ms", l.max_ms());
    assert!(
        l.quantile_ms(0.5) < 150.0,
        "median {} ms",
        l.quantile_ms(0.5)
    );
}

#[test]
fn a_recording_replays_to_the_same_track() {
    let dir = std::env::temp_dir().join(format!("facetrace-live-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mp4 = dir.join("live.mp4");
    let k = 10;
    let capture = Capture::start(camera(30.0, 90, 25)).unwrap();
    let mut recorder = Recorder::start(&mp4, 320, 240, 30.0, Some(k)).unwrap();
    let mut pipeline = Pipeline::with_fit(facetrace::face3d::default_model(), k);
    let mut live: Vec<(f64, Option<Shape>)> = Vec::new();
    let summary = pipeline::run_live(&capture, &mut pipeline, &mut |item| {
        live.push((item.result.timestamp_s, item.result.track.shape));
        assert!(recorder.add(Arc::new(item.frame.rgb), item.result));
        true
    });
    // What was dropped (if the machine was busy) is in neither the track nor the recording.
    assert_eq!(summary.tracked + summary.counts.dropped, 90);
    let recorded = recorder.finish().unwrap();
    assert_eq!(recorded.frames, live.len());
    assert!(live.iter().filter(|(_, s)| s.is_some()).count() + 10 >= live.len());

    // The track written beside it is the live one, row by row, on the recording's clock.
    let t0 = live[0].0;
    let csv = read_track(&recorded.csv).unwrap();
    assert_eq!(csv.rows.len(), live.len());
    for (row, (t, shape)) in csv.rows.iter().zip(&live) {
        assert!((row.timestamp.unwrap() - (t - t0)).abs() < 1e-4);
        assert_eq!(row.shape.is_some(), shape.is_some());
    }

    // Replayed like any file: the camera's own timing and the same landmarks.
    let mut source = facetrace::io::video::open(&recorded.mp4).unwrap();
    assert_eq!(source.frame_count(), Some(live.len()));
    let mut replay = Pipeline::with_fit(facetrace::face3d::default_model(), k);
    let mut errors = Vec::new();
    pipeline::run(source.as_mut(), &mut replay, None, &mut |item| {
        let Item::Frame(f, r) = item else {
            panic!("the recording decodes");
        };
        let (t, shape) = &live[f.index];
        assert!(
            (f.timestamp_s - (t - t0)).abs() < 1e-4,
            "frame {}: {} s",
            f.index,
            f.timestamp_s
        );
        if let (Some(a), Some(b)) = (r.track.shape.as_ref(), shape) {
            errors.push(nme(a, b));
        }
        true
    })
    .unwrap();
    assert!(
        errors.len() + 10 >= live.len(),
        "{} frames with a face both ways",
        errors.len()
    );
    let mean = errors.iter().sum::<f32>() / errors.len() as f32;
    eprintln!("replay NME against the live track {:.3} %", 100.0 * mean);
    // Measured 0.22 % (issue 22's target: 0.5 %).
    assert!(mean <= 0.004, "replay NME against the live track {mean}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn no_camera_is_a_clear_error() {
    let Err(e) = camera::open(99, None) else {
        panic!("camera 99 opened");
    };
    let e = e.to_string();
    if camera::SUPPORTED {
        assert!(
            e.contains("camera 99") && (e.contains("not found") || e.contains("no camera")),
            "{e}"
        );
    } else {
        assert!(
            e.contains("no camera support") && e.contains("libclang-dev"),
            "{e}"
        );
        assert!(camera::list().is_err());
    }
}
