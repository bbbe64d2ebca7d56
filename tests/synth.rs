//! Synthetic talking heads (src/synth): the renderer agrees with the truth, the same seed gives
//! the same frames, and the whole pipeline (detect, track, fit) recovers the truth.

use facetrace::eval::meanface::embedded;
use facetrace::eval::synth::score::Scorecard;
use facetrace::eval::synth::{Synth, SynthOptions, SynthSource};
use facetrace::face3d::default_model;
use facetrace::io::video::FrameSource;
use facetrace::pipeline::Pipeline;
use glam::Vec2;
use image::RgbImage;
use std::sync::Arc;

fn quiet(opts: SynthOptions) -> SynthOptions {
    SynthOptions {
        noise_sigma: 0.0,
        lighting_change: false,
        ..opts
    }
}

/// Centroid of the dark core in a window around `p` (each pixel weighted by how far it falls
/// below 60 % of the window's brightest grey, so that shading does not count), or None if the
/// window leaves the image or has no core.
fn dark_centroid(img: &RgbImage, p: Vec2, r: i32) -> Option<Vec2> {
    let mut px = Vec::new();
    for dy in -r..=r {
        for dx in -r..=r {
            let (x, y) = (p.x.round() as i32 + dx, p.y.round() as i32 + dy);
            if x < 0 || y < 0 || x >= img.width() as i32 || y >= img.height() as i32 {
                return None;
            }
            let c = img.get_pixel(x as u32, y as u32).0;
            let grey = (c[0] as f32 + c[1] as f32 + c[2] as f32) / 3.0;
            px.push((Vec2::new(x as f32, y as f32), grey));
        }
    }
    let top = px.iter().map(|p| p.1).fold(0.0, f32::max);
    let (mut sum, mut acc) = (0.0f32, Vec2::ZERO);
    for (q, grey) in px {
        let w = (0.6 * top - grey).max(0.0);
        sum += w;
        acc += w * q;
    }
    (sum > 0.0).then(|| acc / sum)
}

#[test]
fn rendered_landmarks_land_on_the_truth() {
    // A white texture with a black dot at each landmark: wherever the renderer draws a dot is
    // where it put that landmark.
    let (_, shape) = embedded();
    let mut texture = RgbImage::from_pixel(256, 256, image::Rgb([255, 255, 255]));
    for (x, y, px) in texture.enumerate_pixels_mut() {
        let q = Vec2::new(x as f32, y as f32);
        let d2 = shape
            .0
            .iter()
            .map(|p| (*p - q).length_squared())
            .fold(f32::MAX, f32::min);
        px.0 = [(255.0 * (1.0 - (-d2 / 1.0).exp())) as u8; 3];
    }
    let opts = quiet(SynthOptions {
        expressions: false,
        pose_amplitude_deg: [20.0, 10.0, 8.0],
        ..SynthOptions::default()
    });
    let synth = Synth::with_model(opts, default_model(), texture, shape).unwrap();
    let mut checked = 0;
    for t in [0, 40, 80, 120] {
        let (frame, truth) = synth.frame(t);
        let truth = truth.landmarks.expect("the face is in view");
        // Brows and nose: inside the mesh, away from its openings. Not the brow ends, which
        // turn toward the silhouette, nor the nose tip: the surface folds away under it, which
        // pulls a dot's centroid off the vertex.
        for i in (18..=25).chain(27..=35).filter(|&i| i != 30) {
            let Some(c) = dark_centroid(&frame.rgb, truth[i], 3) else {
                continue;
            };
            let d = (c - truth[i]).length();
            assert!(
                d < 1.0,
                "frame {t}, landmark {i}: drawn {c}, truth {}, {d:.2} px apart",
                truth[i]
            );
            checked += 1;
        }
    }
    assert!(checked >= 50, "only {checked} landmark dots were found");
}

#[test]
fn the_same_seed_gives_the_same_frames() {
    let opts = SynthOptions {
        frames: 10,
        size: (160, 120),
        ..SynthOptions::default()
    };
    let a = Synth::new(opts.clone()).unwrap();
    let b = Synth::new(opts.clone()).unwrap();
    let c = Synth::new(SynthOptions { seed: 2, ..opts }).unwrap();
    for t in [0, 7] {
        let (fa, ta) = a.frame(t);
        let (fb, tb) = b.frame(t);
        assert_eq!(fa, fb);
        assert_eq!(ta, tb);
        assert_ne!(fa.rgb, c.frame(t).0.rgb);
    }
}

#[test]
fn the_clip_plays_as_a_video_and_bad_options_are_errors() {
    let synth = Arc::new(
        Synth::new(SynthOptions {
            frames: 5,
            size: (128, 96),
            ..SynthOptions::default()
        })
        .unwrap(),
    );
    let mut src = SynthSource::new(synth.clone());
    assert_eq!(src.frame_count(), Some(5));
    assert_eq!(src.size(), (128, 96));
    let mut n = 0;
    while let Some(f) = src.next_frame().unwrap() {
        assert_eq!(f, synth.frame(n).0);
        n += 1;
    }
    assert_eq!(n, 5);
    assert_eq!(src.frame_at(3).unwrap().index, 3);
    assert!(src.seek(6).is_err());
    for bad in [
        SynthOptions {
            frames: 0,
            ..SynthOptions::default()
        },
        SynthOptions {
            size: (0, 100),
            ..SynthOptions::default()
        },
        SynthOptions {
            size: (100_000, 100),
            ..SynthOptions::default()
        },
        SynthOptions {
            distance_cm: f32::NAN,
            ..SynthOptions::default()
        },
        SynthOptions {
            noise_sigma: -1.0,
            ..SynthOptions::default()
        },
    ] {
        let e = Synth::new(bad)
            .err()
            .expect("invalid options are refused")
            .to_string();
        assert!(e.contains("synthetic clip"), "{e}");
    }
}

#[test]
fn expressions_move_the_mouth_and_the_eyelids() {
    let synth = Synth::new(quiet(SynthOptions::default())).unwrap();
    let neutral = synth.model.shape(&vec![0.0; synth.model.num_bases()]);
    let by = |name: &str| synth.expressions.iter().find(|e| e.name == name).unwrap();
    let open = synth.model.shape(&by("mouth open").coeffs);
    let gap = |s: &facetrace::face3d::Shape3| (s[66] - s[62]).length();
    assert!(
        gap(&open) > gap(&neutral) + 0.3,
        "mouth gap {} vs {}",
        gap(&open),
        gap(&neutral)
    );
    let blink = synth.model.shape(&by("blink").coeffs);
    let lid = |s: &facetrace::face3d::Shape3| (s[41] - s[37]).length() + (s[46] - s[44]).length();
    assert!(
        lid(&blink) < lid(&neutral),
        "eyelids {} vs {}",
        lid(&blink),
        lid(&neutral)
    );
    for e in &synth.expressions {
        assert!(
            e.carried > 0.2 && e.carried <= 1.05,
            "{}: carried {}",
            e.name,
            e.carried
        );
    }
}

/// Detect, track and fit the clip; the scores against its truth.
fn run(opts: SynthOptions) -> Scorecard {
    let synth = Synth::new(opts).unwrap();
    let mut pipeline = Pipeline::with_fit(synth.model.clone(), 10);
    let mut score = Scorecard::default();
    for t in 0..synth.options.frames {
        let (frame, truth) = synth.frame(t);
        score.add(&pipeline.process(&frame, 0.0), &truth);
    }
    score
}

#[test]
fn the_pipeline_recovers_a_moderate_head_path() {
    let s = run(SynthOptions {
        frames: 100,
        pose_amplitude_deg: [20.0, 10.0, 5.0],
        ..SynthOptions::default()
    });
    let (nme, rot) = (s.nme(), s.rotation());
    assert_eq!(s.missed(), 0);
    // Measured: NME 2.9 %, rotation error 1.4° mean.
    assert!(nme.mean < 0.035, "NME {:.2} %", 100.0 * nme.mean);
    assert!(rot.mean < 2.0, "rotation error {:.2}°", rot.mean);
}

#[test]
fn the_pipeline_follows_the_full_head_path() {
    // Yaw ±35°, pitch ±20°, roll ±10°: at full yaw the tracker puts the far jaw on the
    // silhouette (as 300-W annotators do) where the truth has the hidden 3D point.
    let s = run(SynthOptions {
        frames: 100,
        ..SynthOptions::default()
    });
    let (nme, rot) = (s.nme(), s.rotation());
    assert_eq!(s.missed(), 0);
    // Measured: NME 3.3 %, rotation error 2.7° mean (the bounds: 5 %, 3°).
    assert!(nme.mean < 0.045, "NME {:.2} %", 100.0 * nme.mean);
    assert!(rot.mean < 3.0, "rotation error {:.2}°", rot.mean);
}

#[test]
fn a_face_that_leaves_for_30_frames_is_lost_then_found_again() {
    let s = run(SynthOptions {
        frames: 100,
        absent: Some(40..70),
        ..SynthOptions::default()
    });
    assert_eq!(s.absent, 30);
    assert_eq!(
        s.false_tracks(),
        0,
        "frames without a face reported as tracked"
    );
    assert_eq!(s.reacquired_after.len(), 1);
    let delay = s.reacquired_after[0].expect("the face is found again");
    assert!(
        delay <= 5,
        "re-acquired {delay} frames after the face returned"
    );
}

#[test]
fn the_synth_command_writes_a_video_and_its_truth() {
    let dir = std::env::temp_dir().join(format!("facetrace-synth-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mp4 = dir.join("clip.mp4");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_facetrace"))
        .args(["synth", "--frames", "12", "--size", "160x120", "--out"])
        .arg(&mp4)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut video = facetrace::io::video::open(&mp4).unwrap();
    assert_eq!(video.frame_count(), Some(12));
    let synth = Synth::new(SynthOptions {
        frames: 12,
        size: (160, 120),
        ..SynthOptions::default()
    })
    .unwrap();
    let decoded = video.frame_at(5).unwrap().rgb;
    let drawn = synth.frame(5).0.rgb;
    let diff: f64 = decoded
        .as_raw()
        .iter()
        .zip(drawn.as_raw())
        .map(|(&a, &b)| (a as f64 - b as f64).abs())
        .sum::<f64>()
        / drawn.as_raw().len() as f64;
    assert!(
        diff < 6.0,
        "decoded frame differs by {diff:.1} grey levels on average"
    );
    let track = facetrace::io::track_csv::read_track(&dir.join("clip.csv")).unwrap();
    assert_eq!(track.rows.len(), 12);
    let truth = synth.truth(5);
    let row = &track.rows[5];
    let shape = row.shape.expect("the face is in view");
    assert!((shape[30] - truth.landmarks.unwrap()[30]).length() < 0.01);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_demo_fits_with_a_model_file_and_names_a_bad_one() {
    let dir = std::env::temp_dir().join(format!("facetrace-demo-bases-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let demo = |extra: &[&std::ffi::OsStr]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_facetrace"))
            .args([
                "demo",
                "--frames",
                "15",
                "--always-present",
                "--k",
                "5",
                "--json",
            ])
            .args(extra)
            .output()
            .unwrap()
    };
    // The embedded model written to a file fits exactly as the embedded one.
    let file = dir.join("model.ftb");
    facetrace::face3d::default_model().save(&file).unwrap();
    let embedded = demo(&[]);
    let from_file = demo(&["--bases".as_ref(), file.as_os_str()]);
    assert!(
        from_file.status.success(),
        "{}",
        String::from_utf8_lossy(&from_file.stderr)
    );
    let rotation = |out: &std::process::Output| {
        let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        r["rotation_deg"]["mean"].as_f64().unwrap()
    };
    assert_eq!(rotation(&embedded), rotation(&from_file));
    // A corrupt model file is an error that names it.
    let bad = dir.join("bad.ftb");
    std::fs::write(&bad, b"not a model").unwrap();
    let out = demo(&["--bases".as_ref(), bad.as_os_str()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("bad.ftb"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}
