use facetrace::landmarks::asm::train::list_faces;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Folders of annotated faces (.pts + image).
    #[arg(required = true)]
    dirs: Vec<PathBuf>,
    /// The PNG to write; its landmarks go beside it as a .pts of the same name.
    #[arg(long)]
    out: PathBuf,
    /// Image side, pixels.
    #[arg(long, default_value_t = 256)]
    size: u32,
    /// RMS radius of the mean shape in the image, pixels.
    #[arg(long, default_value_t = 64.0)]
    radius: f32,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let faces = list_faces(&a.dirs)?;
    let mut bar = super::progress::ProgressBar::new("averaging");
    let (img, shape) =
        facetrace::eval::meanface::build(&faces, a.size, a.radius, &mut |d, t| bar.update(d, t))?;
    img.save(&a.out)
        .map_err(|e| anyhow::anyhow!("{}: {e}", a.out.display()))?;
    let pts = a.out.with_extension("pts");
    facetrace::shape::write_pts(&pts, &shape)?;
    println!(
        "averaged {} faces into {} and {}",
        faces.len(),
        a.out.display(),
        pts.display()
    );
    Ok(())
}
