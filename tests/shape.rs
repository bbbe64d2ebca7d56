//! The 68-point shape and the 300-W `.pts` format.

use facetrace::shape::{format_pts, parse_pts, Shape, N_POINTS};
use facetrace::Error;
use glam::Vec2;
use std::path::Path;

fn sample_shape() -> Shape {
    let mut s = Shape::default();
    for i in 0..N_POINTS {
        let a = i as f32 * 0.37;
        s[i] = Vec2::new(
            100.0 + 40.0 * a.cos() + i as f32 * 0.25,
            120.0 + 55.0 * a.sin(),
        );
    }
    s
}

fn pts_error(text: &str) -> (usize, String) {
    match parse_pts(text, Path::new("face.pts")) {
        Err(Error::Pts { line, msg, path }) => {
            assert_eq!(path, Path::new("face.pts"));
            (line, msg)
        }
        other => panic!("expected a .pts error, got {other:?}"),
    }
}

#[test]
fn pts_round_trip_is_one_based_on_disk() {
    let s = sample_shape();
    let text = format_pts(&s);
    // 1-based on disk: point 0 is written one pixel further right and down.
    let first = text.lines().nth(3).unwrap();
    let xy: Vec<f32> = first
        .split_whitespace()
        .map(|v| v.parse().unwrap())
        .collect();
    assert!((xy[0] - (s[0].x + 1.0)).abs() < 1e-3 && (xy[1] - (s[0].y + 1.0)).abs() < 1e-3);
    let back = parse_pts(&text, Path::new("x.pts")).unwrap();
    assert!(back.mean_distance(&s) < 1e-3);
}

#[test]
fn malformed_pts_name_the_line_and_the_fault() {
    let good = format_pts(&sample_shape());
    let lines: Vec<&str> = good.lines().collect();

    // 67 points.
    let mut short: Vec<&str> = lines.clone();
    short.remove(10);
    let (_, msg) = pts_error(&short.join("\n"));
    assert!(msg.contains("found 67 points"), "{msg}");

    // A bad number on the fifth point (line 8 of the file).
    let mut bad = lines.clone();
    bad[7] = "12.5 abc";
    let (line, msg) = pts_error(&bad.join("\n"));
    assert_eq!(line, 8);
    assert!(
        msg.contains("not a number") && msg.contains("\"abc\""),
        "{msg}"
    );

    // NaN and absurd values.
    let mut nan = lines.clone();
    nan[5] = "NaN 3";
    assert!(pts_error(&nan.join("\n"))
        .1
        .contains("not a usable coordinate"));
    let mut huge = lines.clone();
    huge[5] = "1e30 3";
    assert!(pts_error(&huge.join("\n"))
        .1
        .contains("not a usable coordinate"));

    // Missing braces.
    let no_open: Vec<&str> = lines.iter().copied().filter(|l| *l != "{").collect();
    assert!(pts_error(&no_open.join("\n"))
        .1
        .contains("expected a 'key: value'"));
    let no_close: Vec<&str> = lines.iter().copied().filter(|l| *l != "}").collect();
    assert!(pts_error(&no_close.join("\n"))
        .1
        .contains("missing closing '}'"));

    // Wrong declared count, empty file.
    let wrong = good.replace("n_points: 68", "n_points: 39");
    assert!(pts_error(&wrong).1.contains("n_points is 39"));
    assert!(pts_error("").1.contains("missing '{'"));
}

#[test]
fn mirroring_twice_is_the_identity() {
    let s = sample_shape();
    let m = s.mirrored(180.0);
    assert!(m.mirrored(180.0).mean_distance(&s) < 1e-4);
    // The mirrored face's outer right eye corner is the mirror of the left one.
    assert!((m[36].x - (360.0 - s[45].x)).abs() < 1e-4);
}
