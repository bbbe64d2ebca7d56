//! The track CSV reader: never panics, accepts only finite numbers, and every track it accepts
//! writes back (TrackWriter) and reads again to the same frames.
#![no_main]

use facetrace::io::track_csv::{parse_track, TrackWriter};
use facetrace::shape::{Shape, N_POINTS};
use glam::Vec2;
use libfuzzer_sys::fuzz_target;
use std::path::Path;
use std::sync::OnceLock;

/// Two small valid files: facetrace's dialect (a lost frame in the middle) and dlib's.
fn bases() -> &'static [Vec<u8>; 2] {
    static B: OnceLock<[Vec<u8>; 2]> = OnceLock::new();
    B.get_or_init(|| {
        let s = Shape(std::array::from_fn(|i| {
            Vec2::new(i as f32 * 2.5, 100.0 - i as f32)
        }));
        let mut w = TrackWriter::new(Vec::new(), None).unwrap();
        w.write(0, 0.0, Some(&s), 0.9, None).unwrap();
        w.write(1, 0.04, None, 0.0, None).unwrap();
        w.write(2, 0.08, Some(&s), 0.7, None).unwrap();
        let ours = w.finish().unwrap();
        let mut dlib = String::from("frame");
        for i in 0..N_POINTS {
            dlib.push_str(&format!(",x{i},y{i}"));
        }
        dlib.push_str("\n5");
        for p in s.0 {
            dlib.push_str(&format!(",{},{}", p.x, p.y));
        }
        dlib.push('\n');
        [ours, dlib.into_bytes()]
    })
}

fuzz_target!(|data: &[u8]| {
    let which = data.first().map_or(0, |m| (m >> 1) as usize % 2);
    let (file, _) = facetrace_fuzz::file_from(data, &bases()[which]);
    let text = String::from_utf8_lossy(&file);
    let Ok(track) = parse_track(&text, Path::new("fuzz.csv")) else {
        return;
    };
    let mut w = TrackWriter::new(Vec::new(), None).unwrap();
    for r in &track.rows {
        if let Some(s) = &r.shape {
            assert!(s.is_finite());
        }
        w.write(
            r.frame as usize,
            r.timestamp.unwrap_or(0.0),
            r.shape.as_ref(),
            r.confidence.unwrap_or(1.0),
            None,
        )
        .expect("an accepted row writes back");
    }
    let back = String::from_utf8(w.finish().unwrap()).unwrap();
    let again = parse_track(&back, Path::new("back.csv")).expect("a written track reads back");
    assert_eq!(again.rows.len(), track.rows.len());
    for (a, b) in again.rows.iter().zip(&track.rows) {
        assert_eq!(a.frame, b.frame);
        assert_eq!(a.shape.is_some(), b.shape.is_some());
    }
});
