//! `export-mesh`: one frame's textured 3D face as OBJ + MTL + PNG and as a coloured PLY.

use super::face_input::{FaceInput, MeshArgs, TextureArgs};
use facetrace::pictures::mesh;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    input: FaceInput,
    /// The folder to write <stem>.obj, .mtl, .png (the texture), .ply (coloured), .pts (the
    /// 2D landmarks) and .json (pose, coefficients, camera) into.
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
    texture: TextureArgs,
    #[command(flatten)]
    mesh: MeshArgs,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let opts = a.mesh.options();
    let textured = a.input.load_textured(&a.texture)?;
    let face = &textured.face;
    let shape3 = if a.camera_frame {
        face.fit.landmarks_camera()
    } else {
        face.fit.landmarks3d
    };
    let dressed = textured.dress(&shape3, &opts)?;
    let (m, texture) = (&dressed.mesh, dressed.texture.as_ref());
    let note = format!(
        "3D model: {}, k = {}",
        face.model.provenance,
        face.fit.coeffs.len()
    );
    let obj = mesh::write_obj(&a.out, &a.stem, m, texture, &note)?;
    let ply = a.out.join(format!("{}.ply", a.stem));
    mesh::write_ply(&ply, m, &m.sample_colors(texture), &note)?;
    let pts = a.out.join(format!("{}.pts", a.stem));
    facetrace::shape::write_pts(&pts, &face.shape)?;
    // What reproduces the mesh: the fit, the camera it was fitted under and the model.
    let json = a.out.join(format!("{}.json", a.stem));
    let record = serde_json::json!({
        "source": face.name,
        "frame_size": [face.rgb.width(), face.rgb.height()],
        "camera": face.camera,
        "pose_angles_deg": face.fit.pose.angles_deg,
        "translation_cm": face.fit.pose.translation_cm.to_array(),
        "coeffs": face.fit.coeffs,
        "rms_px": face.fit.rms_px,
        "positions": if a.camera_frame { "camera frame" } else { "model space" },
        "texture": dressed.choice.name(),
        "model": face.model.provenance,
    });
    std::fs::write(&json, serde_json::to_string_pretty(&record)?)
        .map_err(|e| facetrace::Error::io(&json, e))?;
    println!(
        "{}: {} vertices, {} triangles -> {} (+ .mtl, .png), {}, {} (+ .json)",
        face.name,
        m.positions.len(),
        m.triangles.len(),
        obj.display(),
        ply.display(),
        pts.display()
    );
    Ok(())
}
