//! The whole method on a generated clip read back as a video: frames written as a PNG folder,
//! decoded, tracked, fitted in 3D, and written as the track CSV.

use facetrace::eval::meanface::{embedded, moved_frame};
use facetrace::eval::metrics::nme;
use facetrace::io::track_csv::{parse_track, FitColumns, TrackWriter};
use facetrace::pipeline::{run, Item, Pipeline, Tally};
use glam::Vec2;
use std::path::Path;

#[test]
fn clip_is_decoded_tracked_fitted_and_written() {
    let dir = std::env::temp_dir().join(format!("facetrace-pipeline-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (face, shape) = embedded();
    let mut truths = Vec::new();
    for t in 0..30 {
        let s = t as f32 / 25.0;
        let placement = (
            0.95,
            0.1 * (2.0 * s).sin(),
            Vec2::new(170.0 + 30.0 * s, 145.0),
        );
        let (rgb, truth) = moved_frame(&face, &shape, (360, 288), Some(placement));
        rgb.save(dir.join(format!("frame{t}.png"))).unwrap();
        truths.push(truth.unwrap());
    }
    let mut source = facetrace::io::video::open(&dir).unwrap();
    assert_eq!(source.frame_count(), Some(30));
    let k = 10;
    let mut pipeline = Pipeline::with_fit(facetrace::face3d::default_model(), k);
    let mut writer = TrackWriter::new(Vec::new(), Some(k)).unwrap();
    let mut results = Vec::new();
    let mut tally = Tally::default();
    let summary = run(source.as_mut(), &mut pipeline, None, &mut |item| {
        tally.add(&item);
        let Item::Frame(_, r) = item else {
            panic!("every frame decodes");
        };
        let fit = r.fit.as_ref().map(FitColumns::from);
        writer
            .write(
                r.index,
                r.timestamp_s,
                r.track.shape.as_ref(),
                r.track.confidence,
                fit.as_ref(),
            )
            .unwrap();
        results.push(r.clone());
        true
    })
    .unwrap();
    assert_eq!(summary.frames, 30);
    assert!(summary.error.is_none());
    assert_eq!(
        (
            tally.total(),
            tally.damaged,
            tally.tracked,
            tally.detections
        ),
        (30, 0, 30, 1)
    );
    assert_eq!(tally.fit_failures, 0);
    assert!(tally.times.asm_ms > 0.0 && tally.fps_track() > 0.0);
    for (r, truth) in results.iter().zip(&truths) {
        let found = r.track.shape.expect("every frame shows the face");
        assert!(
            nme(&found, truth) < 0.06,
            "frame {}: NME {:.3}",
            r.index,
            nme(&found, truth)
        );
        let fit = r.fit.as_ref().expect("every tracked frame is fitted");
        // Measured: 1.8-2.0 px with the shipped model (a 256 px mean face at 60° field of view).
        assert!(
            fit.rms_px.is_finite() && fit.rms_px < 3.0,
            "frame {}: RMS {}",
            r.index,
            fit.rms_px
        );
    }
    // Only the first frame needed the full-frame detector.
    assert!(results[0].track.detected);
    assert!(results[1..].iter().all(|r| !r.track.detected));

    let text = String::from_utf8(writer.finish().unwrap()).unwrap();
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    assert_eq!(header.len(), 4 + 2 * 68 + 6 + 3 * 68 + k + 1);
    assert_eq!(
        &header[4 + 136..4 + 136 + 3],
        &["pose_Rx", "pose_Ry", "pose_Rz"]
    );
    assert_eq!(*header.last().unwrap(), "rms");
    let track = parse_track(&text, Path::new("track.csv")).unwrap();
    assert_eq!(track.rows.len(), 30);
    assert!(track.rows.iter().all(|row| row.shape.is_some()));
    let back = track.rows[7].shape.unwrap();
    assert!(back.mean_distance(&results[7].track.shape.unwrap()) < 1e-2);
    std::fs::remove_dir_all(&dir).ok();
}
