use facetrace::landmarks::detect::Detector;
use facetrace::shape::write_pts;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// The image to search.
    image: PathBuf,
    /// Write the landmarks as a 300-W .pts file.
    #[arg(long)]
    pts: Option<PathBuf>,
    /// Write the image with the landmarks and contours drawn over it.
    #[arg(long)]
    png: Option<PathBuf>,
    #[command(flatten)]
    asm: super::args::AsmArgs,
    /// `paper`: the paper's edge-weighted search; `default`: facetrace's.
    #[arg(long, default_value = "default")]
    mode: super::eval_landmarks::Mode,
    /// Write the search's trace (every level, iteration and landmark) as JSON (the search in
    /// the image, with `--mirror whole`).
    #[arg(long)]
    trace: Option<PathBuf>,
    /// How much of the search also runs on the mirror image, averaged with it; default: the
    /// mode's (the cascade's first stage in the cascade's modes).
    /// `off`, `first-stage` or `whole`.
    #[arg(long)]
    mirror: Option<facetrace::landmarks::asm::Mirror>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let model = a.asm.load()?;
    let rgb = ::image::open(&a.image)
        .map_err(|e| anyhow::anyhow!("{}: {e}", a.image.display()))?
        .to_rgb8();
    let gray = facetrace::gray::GrayImage::from_rgb(&rgb);
    let mut detector = Detector::new();
    let faces = detector.detect(&gray);
    let Some(face) = faces.first() else {
        anyhow::bail!("{}: no face found", a.image.display());
    };
    let mut opts = a.mode.options();
    opts.mirror = a.mirror.unwrap_or(opts.mirror);
    let init = model.shape_in_box(face);
    let t = std::time::Instant::now();
    let found = facetrace::landmarks::asm::search(&model, &gray, &init, &opts);
    let ms = t.elapsed().as_secs_f64() * 1e3;
    if let Some(p) = &a.trace {
        let (_, trace) = facetrace::landmarks::asm::search_traced(&model, &gray, &init, &opts);
        let json = serde_json::to_string(&trace)?;
        std::fs::write(p, json).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
        println!(
            "trace: {} steps written to {}",
            trace.steps.len(),
            p.display()
        );
    }
    println!(
        "{}: {} face(s); landmarks in {ms:.2} ms, {} iterations, profile cost {:.3}, shape cost {:.3}",
        a.image.display(),
        faces.len(),
        found.iterations,
        found.profile_cost,
        found.shape_cost
    );
    if let Some(p) = &a.pts {
        write_pts(p, &found.shape)?;
    }
    if let Some(p) = &a.png {
        let mut canvas = rgb.clone();
        facetrace::pictures::overlay::draw_shape(&mut canvas, &found.shape, [0, 255, 0]);
        facetrace::pictures::overlay::draw_box(&mut canvas, face, [255, 200, 0]);
        canvas
            .save(p)
            .map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
    }
    Ok(())
}
