use facetrace::face3d::FaceModel3d;
use facetrace::landmarks::asm::train::list_faces;
use facetrace::landmarks::asm::turn::{fit_photo, turn, TurnOptions};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Folders of annotated faces (.pts + image).
    #[arg(required = true)]
    dirs: Vec<PathBuf>,
    /// The folder to write the turned faces to (one image and .pts each).
    #[arg(long)]
    out: PathBuf,
    /// Yaws to turn each face to, degrees, on the side it already faces (a face is only turned
    /// further from frontal, never back: the far side was not seen).
    #[arg(long, value_delimiter = ',', default_values_t = [30.0])]
    yaws: Vec<f32>,
    /// Basis coefficients of the 3D fit to each annotation.
    #[arg(long, default_value_t = TurnOptions::default().k)]
    k: usize,
    /// Largest turn from a photo's own yaw, degrees.
    #[arg(long, default_value_t = TurnOptions::default().max_turn_deg)]
    max_turn: f32,
}

/// A face is turned only when that takes it at least this much further from frontal (degrees).
const LEAST_TURN_DEG: f32 = 5.0;

pub fn run(a: Args) -> anyhow::Result<()> {
    if let Some(y) = a.yaws.iter().find(|y| y.is_nan() || y.abs() > 80.0) {
        anyhow::bail!("--yaws {y}: each yaw must be a number of degrees within ±80");
    }
    let faces = list_faces(&a.dirs)?;
    std::fs::create_dir_all(&a.out)
        .map_err(|e| anyhow::anyhow!("{}: cannot create the folder: {e}", a.out.display()))?;
    let model = facetrace::face3d::default_model();
    let opts = TurnOptions {
        k: a.k,
        max_turn_deg: a.max_turn,
        ..TurnOptions::default()
    };
    let mut bar = super::progress::ProgressBar::new("turning");
    let (mut written, mut failed) = (0usize, Vec::new());
    for (n, face) in faces.iter().enumerate() {
        match turn_one(&model, face, n, &a, &opts) {
            Ok(w) => written += w,
            Err(e) => failed.push(format!("{}: {e}", face.image.display())),
        }
        bar.update(n + 1, faces.len());
    }
    for f in &failed {
        eprintln!("skipped {f}");
    }
    println!(
        "turned {} faces into {} pictures in {} ({} skipped)",
        faces.len() - failed.len(),
        written,
        a.out.display(),
        failed.len()
    );
    Ok(())
}

/// Writes the turns of one face; returns how many.
fn turn_one(
    model: &FaceModel3d,
    face: &facetrace::landmarks::asm::train::AnnotatedFace,
    n: usize,
    a: &Args,
    opts: &TurnOptions,
) -> anyhow::Result<usize> {
    let image = image::open(&face.image)?.to_rgb8();
    let fitted = fit_photo(model, image.dimensions(), &face.shape, opts)?;
    let from = fitted.yaw_deg();
    // A frontal face turns to either side, alternately.
    let side = if from.abs() >= 3.0 {
        from.signum()
    } else if n.is_multiple_of(2) {
        1.0
    } else {
        -1.0
    };
    let stem = face
        .image
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let mut written = 0;
    for &t in &a.yaws {
        let target = side * t.abs();
        if target.abs() - from.abs() < LEAST_TURN_DEG {
            continue;
        }
        let Some(turned) = turn(&fitted, &image, &face.shape, target, opts)? else {
            continue;
        };
        let path = a.out.join(format!("{stem}_yaw{:+.0}.jpg", target));
        turned
            .image
            .save(&path)
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        facetrace::shape::write_pts(&path.with_extension("pts"), &turned.shape)?;
        written += 1;
    }
    Ok(written)
}
