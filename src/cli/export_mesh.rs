//! `export-mesh`: one frame's textured 3D face as OBJ + MTL + PNG and as a coloured PLY.

use super::face_input::{FaceInput, MeshArgs};
use facetrace::mesh;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    input: FaceInput,
    /// The folder to write <stem>.obj, .mtl, .png (the frame, the texture), .ply and .pts into.
    #[arg(long)]
    out: PathBuf,
    /// File name stem.
    #[arg(long, default_value = "face")]
    stem: String,
    /// Write the mesh where the camera saw it (the fitted pose applied) instead of in the
    /// model's pose-free frame.
    #[arg(long)]
    camera_frame: bool,
    #[command(flatten)]
    mesh: MeshArgs,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let face = a.input.load()?;
    let shape3 = if a.camera_frame {
        face.fit.landmarks_camera()
    } else {
        face.fit.landmarks3d
    };
    let m = mesh::build(&shape3, &face.shape, face.rgb.dimensions(), &a.mesh.options())?;
    let obj = mesh::write_obj(&a.out, &a.stem, &m, &face.rgb)?;
    let ply = a.out.join(format!("{}.ply", a.stem));
    mesh::write_ply(&ply, &m, &m.sample_colors(&face.rgb))?;
    let pts = a.out.join(format!("{}.pts", a.stem));
    facetrace::shape::write_pts(&pts, &face.shape)?;
    println!(
        "{}: {} vertices, {} triangles -> {} (+ .mtl, .png), {}, {}",
        face.name,
        m.positions.len(),
        m.triangles.len(),
        obj.display(),
        ply.display(),
        pts.display()
    );
    Ok(())
}
