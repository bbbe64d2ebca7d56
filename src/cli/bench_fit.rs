//! `facetrace bench-fit`: time of the warm-started per-frame fit, µs per frame, on a synthetic
//! sequence drawn from the model itself (smooth head motion and coefficient paths, projected
//! through the default camera of a 640 x 480 frame, with 0.5 px landmark noise). One thread;
//! build with `--release`.

use super::args::ModelArgs;
use facetrace::camera::Camera;
use facetrace::face3d::FaceModel3d;
use facetrace::fit::{self, FitOptions, FrameFit};
use facetrace::pose::Pose;
use facetrace::shape::Shape;
use glam::{Vec2, Vec3};
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub model: ModelArgs,
    /// Numbers of bases to time.
    #[arg(long, value_delimiter = ',', default_value = "0,5,10,20")]
    pub k: Vec<usize>,
    /// Frames in the sequence.
    #[arg(long, default_value_t = 2000)]
    pub frames: usize,
    /// Passes over the sequence (the best pass is reported, the others absorb noise).
    #[arg(long, default_value_t = 5)]
    pub repeats: usize,
    /// Tikhonov weight λ (px²).
    #[arg(long, default_value_t = 0.0)]
    pub lambda: f32,
    /// Print JSON instead of the table.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let ks = &args.k;
    let model = args.model.load()?;
    let camera = Camera::from_frame_size(640, 480);
    let kmax = ks.iter().copied().max().unwrap_or(0).min(model.num_bases());
    let shapes = synthetic_sequence(&model, &camera, kmax, args.frames.max(2));
    let opts = FitOptions {
        lambda: args.lambda,
        ..FitOptions::default()
    };
    let mut rows = Vec::new();
    for &k in ks {
        let mut best = f64::INFINITY;
        let mut iters = 0.0;
        let mut rms = 0.0;
        for _ in 0..args.repeats.max(1) {
            // The first frame starts cold; time the warm-started ones.
            let mut warm: Option<FrameFit> = Some(fit::pose_and_coeffs(
                &model, &camera, &shapes[0], k, &opts, None,
            )?);
            let mut it = 0u64;
            let mut rsum = 0.0;
            let t0 = Instant::now();
            for s in &shapes[1..] {
                let f = fit::pose_and_coeffs(&model, &camera, s, k, &opts, warm.as_ref())?;
                it += f.iterations as u64;
                rsum += f.rms_px as f64;
                warm = Some(f);
            }
            let us = t0.elapsed().as_secs_f64() * 1e6 / (shapes.len() - 1) as f64;
            if us < best {
                best = us;
                iters = it as f64 / (shapes.len() - 1) as f64;
                rms = rsum / (shapes.len() - 1) as f64;
            }
        }
        rows.push((k, best, iters, rms));
    }
    if args.json {
        let out = serde_json::json!({
            "k": rows.iter().map(|r| r.0).collect::<Vec<_>>(),
            "us_per_frame": rows.iter().map(|r| r.1).collect::<Vec<_>>(),
            "iterations": rows.iter().map(|r| r.2).collect::<Vec<_>>(),
            "rms_px": rows.iter().map(|r| r.3).collect::<Vec<_>>(),
        });
        println!("{out}");
        return Ok(());
    }
    println!(
        "bench-fit: {} frames, warm-started, best of {} passes, λ = {}, one thread{}",
        shapes.len() - 1,
        args.repeats.max(1),
        args.lambda,
        if cfg!(debug_assertions) {
            " (DEBUG BUILD: use --release)"
        } else {
            ""
        }
    );
    println!(
        "{:>4} {:>10} {:>7} {:>8}",
        "k", "µs/frame", "iters", "RMS px"
    );
    for (k, us, it, rms) in rows {
        println!("{k:>4} {us:>10.1} {it:>7.2} {rms:>8.3}");
    }
    Ok(())
}

/// Frames of a face moving smoothly (±30° yaw, ±15° pitch, ±10° roll, a few cm) with each of
/// the first `k` coefficients following its own slow sinusoid at one standard deviation,
/// projected through `camera` with 0.5 px Gaussian noise (fixed seed).
fn synthetic_sequence(model: &FaceModel3d, camera: &Camera, k: usize, frames: usize) -> Vec<Shape> {
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut gauss = move || {
        // SplitMix64 then Box–Muller: deterministic noise with no extra dependency.
        let mut next = || {
            state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        };
        let (u, v) = (next().max(1e-300), next());
        ((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
    };
    (0..frames)
        .map(|f| {
            let t = f as f32 / 25.0;
            let pose = Pose {
                angles_deg: [
                    15.0 * (0.9 * t).sin(),
                    30.0 * (0.6 * t).sin(),
                    10.0 * (0.4 * t).cos(),
                ],
                translation_cm: Vec3::new(
                    3.0 * (0.3 * t).sin(),
                    2.0 * (0.5 * t).cos(),
                    55.0 + 5.0 * (0.2 * t).sin(),
                ),
            };
            let coeffs: Vec<f32> = (0..k)
                .map(|j| model.variances[j].sqrt() * (t * (0.5 + 0.13 * j as f32) + j as f32).sin())
                .collect();
            let mut s = fit::project_shape(camera, &pose, &model.shape(&coeffs));
            for p in s.0.iter_mut() {
                *p += Vec2::new(0.5 * gauss(), 0.5 * gauss());
            }
            s
        })
        .collect()
}
