//! `facetrace bench-nrsfm`: time of `bases::factorize` on synthetic data (the embedded default
//! model under random poses, with noise, seen under weak perspective or through a close pinhole
//! camera), release build, one thread.

use facetrace::bases::{self, synthetic, Measurements, Method};
use facetrace::camera::Camera;
use facetrace::face3d::default_model;

#[derive(clap::Args)]
pub struct Args {
    /// Number of frames F.
    #[arg(long, default_value_t = 5000)]
    frames: usize,
    /// Number of bases m (generated and recovered).
    #[arg(long, default_value_t = 20)]
    m: usize,
    /// Method to time.
    #[arg(long, default_value = "robust")]
    method: Method,
    /// Gaussian noise on the landmarks, pixels.
    #[arg(long, default_value_t = 0.5)]
    noise: f32,
    /// See the faces through a 60° camera 640 px wide at 35-46 cm and time the factorisation
    /// with its perspective correction (`bases::Options::camera`).
    #[arg(long)]
    perspective: bool,
    /// Timed runs (the best and the median are reported).
    #[arg(long, default_value_t = 3)]
    repeat: usize,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let model = default_model();
    let camera = a.perspective.then(|| Camera::from_frame_size(640, 480));
    let syn = synthetic::sequence_seen_by(&model, a.frames, a.m, a.noise, 42, camera.as_ref());
    let opts = bases::Options {
        camera,
        ..bases::Options::default()
    };
    let t = std::time::Instant::now();
    let w = Measurements::from_shapes(&syn.shapes)?;
    let build_ms = t.elapsed().as_secs_f64() * 1e3;
    let mut times = Vec::new();
    let mut cpu_times = Vec::new();
    let mut last = None;
    for _ in 0..a.repeat.max(1) {
        let c = thread_cpu_ms();
        let t = std::time::Instant::now();
        let rec = bases::factorize_with(&w, a.m, a.method, &opts, &mut |_| {})?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
        if let (Some(c0), Some(c1)) = (c, thread_cpu_ms()) {
            cpu_times.push(c1 - c0);
        }
        last = Some(rec);
    }
    times.sort_by(|x, y| x.total_cmp(y));
    cpu_times.sort_by(|x, y| x.total_cmp(y));
    // On a shared machine the wall time counts other processes' turns; the thread's own CPU
    // time does not.
    let cpu = cpu_times
        .get(cpu_times.len() / 2)
        .map(|c| format!(", CPU median {c:.1} ms"))
        .unwrap_or_default();
    let rec = last.expect("at least one run");
    let s = bases::score(&rec, &syn.truth, &syn.rotations);
    println!(
        "nrsfm {}{} F={} m={} noise={} px: factorize best {:.1} ms, median {:.1} ms over {} runs{} (building W {:.1} ms); {} iterations, e3D {:.4}, pose error {:.2}°",
        a.method,
        if a.perspective {
            " (perspective-corrected)"
        } else {
            ""
        },
        a.frames,
        a.m,
        a.noise,
        times[0],
        times[times.len() / 2],
        times.len(),
        cpu,
        build_ms,
        rec.diagnostics.iterations,
        s.e3d,
        s.rotation_deg
    );
    Ok(())
}

/// This thread's CPU time so far, ms (Linux: the scheduler's count, in ns); None elsewhere.
fn thread_cpu_ms() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    let ns: f64 = s.split_whitespace().next()?.parse().ok()?;
    Some(ns / 1e6)
}
