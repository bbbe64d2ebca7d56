//! `facetrace bench-nrsfm`: time of `nrsfm::factorize` on synthetic data (the embedded default
//! model under random poses, with noise), release build, one thread.

use facetrace::face3d::default_model;
use facetrace::nrsfm::{self, synthetic, Measurements, Method};

#[derive(clap::Args)]
pub struct Args {
    /// Number of frames F.
    #[arg(long, default_value_t = 5000)]
    frames: usize,
    /// Number of bases m (generated and recovered).
    #[arg(long, default_value_t = 20)]
    bases: usize,
    /// Method to time.
    #[arg(long, default_value = "robust")]
    method: Method,
    /// Gaussian noise on the landmarks, pixels.
    #[arg(long, default_value_t = 0.5)]
    noise: f32,
    /// Timed runs (the best and the median are reported).
    #[arg(long, default_value_t = 3)]
    repeat: usize,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let model = default_model();
    let syn = synthetic::sequence(&model, a.frames, a.bases, a.noise, 42);
    let t = std::time::Instant::now();
    let w = Measurements::from_shapes(&syn.shapes)?;
    let build_ms = t.elapsed().as_secs_f64() * 1e3;
    let mut times = Vec::new();
    let mut last = None;
    for _ in 0..a.repeat.max(1) {
        let t = std::time::Instant::now();
        let rec = nrsfm::factorize(&w, a.bases, a.method, &mut |_| {})?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
        last = Some(rec);
    }
    times.sort_by(|x, y| x.total_cmp(y));
    let rec = last.expect("at least one run");
    let s = nrsfm::score(&rec, &syn.truth, &syn.rotations);
    println!(
        "nrsfm {} F={} m={} noise={} px: factorize best {:.1} ms, median {:.1} ms over {} runs (building W {:.1} ms); {} iterations, e3D {:.4}, pose error {:.2}°",
        a.method,
        a.frames,
        a.bases,
        a.noise,
        times[0],
        times[times.len() / 2],
        times.len(),
        build_ms,
        rec.diagnostics.iterations,
        s.e3d,
        s.rotation_deg
    );
    Ok(())
}
