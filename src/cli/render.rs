//! `render`: one frame's 3D face drawn offscreen by the wgpu renderer, to PNG.

use super::face_input::{FaceInput, MeshArgs, TextureArgs};
use anyhow::Context;
use facetrace::pictures::mesh;
use facetrace::pictures::render::{
    FaceRenderer, Gpu, GraphicsApi, Mode, Offscreen, Scene, View, OFFSCREEN_FORMAT,
};
use facetrace::pictures::texture::TextureChoice;
use std::path::PathBuf;

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ViewKind {
    /// An orbit camera about the face (--yaw, --pitch), independent of the head pose.
    Orbit,
    /// The recovered pose seen from the video camera, over the frame.
    Camera,
}

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    input: FaceInput,
    /// The PNG to write.
    #[arg(long)]
    out: PathBuf,
    /// Orbit camera yaw, degrees (positive: the camera moves toward the face's left).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    yaw: f32,
    /// Orbit camera pitch, degrees (positive: from above).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pitch: f32,
    /// textured, shaded, wire, or basis:I (how far basis I, 0-based, moves each vertex).
    #[arg(long, default_value = "textured")]
    mode: Mode,
    #[arg(long, value_enum, default_value = "orbit")]
    view: ViewKind,
    /// Image size: SIZE x SIZE for the orbit view; the camera view keeps the frame's aspect
    /// with its longer side SIZE (default: the frame's own size).
    #[arg(long)]
    size: Option<u32>,
    /// Draw the wireframe over the surface.
    #[arg(long)]
    wireframe: bool,
    /// Draw the 68 landmarks.
    #[arg(long)]
    landmarks: bool,
    /// In the camera view, leave the frame out of the background.
    #[arg(long)]
    no_background: bool,
    /// auto (Vulkan, then GL), vulkan or gl.
    #[arg(long, default_value = "auto")]
    backend: GraphicsApi,
    #[command(flatten)]
    texture: TextureArgs,
    #[command(flatten)]
    mesh: MeshArgs,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let opts = a.mesh.options();
    let textured = a.input.load_textured(&a.texture)?;
    let face = &textured.face;
    let frame_size = face.rgb.dimensions();
    let (shape3, view, size) = match a.view {
        ViewKind::Orbit => (face.fit.landmarks3d, None, {
            let s = a.size.unwrap_or(512);
            (s, s)
        }),
        ViewKind::Camera => {
            let (w, h) = frame_size;
            let size = match a.size {
                Some(s) => {
                    let scale = s as f32 / w.max(h) as f32;
                    (
                        ((w as f32 * scale).round() as u32).max(1),
                        ((h as f32 * scale).round() as u32).max(1),
                    )
                }
                None => (w, h),
            };
            (
                face.fit.landmarks_camera(),
                Some(View::Camera {
                    camera: face.camera,
                    frame_size,
                }),
                size,
            )
        }
    };
    let dressed = textured.dress(&shape3, &opts)?;
    let m = &dressed.mesh;
    let view = view.unwrap_or_else(|| View::orbit_around(m, a.yaw, a.pitch));
    let scalars = match a.mode {
        Mode::Basis(i) => Some(mesh::basis_displacement(&face.model, i, &opts)?),
        _ => None,
    };
    let gpu = Gpu::new(a.backend)?;
    let mut renderer = FaceRenderer::new(&gpu.device, OFFSCREEN_FORMAT);
    let target = Offscreen::new(&gpu, size.0, size.1)?;
    let scene = Scene {
        scalars: scalars.as_deref(),
        mode: a.mode,
        wireframe: a.wireframe,
        landmarks: a.landmarks,
        // The renderer holds one texture: with the atlas bound there is no frame to show.
        background: a.view == ViewKind::Camera
            && !a.no_background
            && dressed.choice == TextureChoice::Frame,
        ..Scene::new(m, Some(&dressed.texture), view)
    };
    let t = std::time::Instant::now();
    let img = target.render(&gpu, &mut renderer, &scene)?;
    let ms = t.elapsed().as_secs_f64() * 1e3;
    img.save(&a.out)
        .with_context(|| format!("{}: cannot write the PNG", a.out.display()))?;
    println!(
        "{}: {} x {} on {} in {ms:.1} ms (first render, pipelines included)",
        a.out.display(),
        size.0,
        size.1,
        gpu.describe()
    );
    Ok(())
}
