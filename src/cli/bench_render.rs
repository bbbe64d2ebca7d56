//! `bench-render`: time of an offscreen render + read-back of the textured face.

use facetrace::face3d;
use facetrace::pictures::mesh::{self, MeshOptions};
use facetrace::pictures::render::{
    FaceRenderer, Gpu, GraphicsApi, Mode, Offscreen, Scene, View, OFFSCREEN_FORMAT,
};
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    /// Target size (SIZE x SIZE).
    #[arg(long, default_value_t = 512)]
    size: u32,
    /// Timed renders (after 5 untimed ones).
    #[arg(long, default_value_t = 200)]
    frames: usize,
    /// textured, shaded, wire, or basis:I.
    #[arg(long, default_value = "textured")]
    mode: Mode,
    /// Also draw the wireframe and the landmarks.
    #[arg(long)]
    overlays: bool,
    /// auto (Vulkan, then GL), vulkan or gl.
    #[arg(long, default_value = "auto")]
    backend: GraphicsApi,
    /// Levels of mesh subdivision.
    #[arg(long, default_value_t = 2)]
    subdivisions: u32,
}

fn summary(label: &str, ms: &mut [f64]) {
    ms.sort_by(f64::total_cmp);
    let n = ms.len();
    let mean = ms.iter().sum::<f64>() / n as f64;
    println!(
        "{label}: mean {mean:.2} ms, median {:.2} ms, p95 {:.2} ms, min {:.2} ms ({:.0} fps)",
        ms[n / 2],
        ms[(n * 95 / 100).min(n - 1)],
        ms[0],
        1e3 / mean
    );
}

pub fn run(a: Args) -> anyhow::Result<()> {
    anyhow::ensure!(a.frames > 0, "--frames must be at least 1");
    let model = face3d::default_model();
    let (texture, shape2) = facetrace::eval::meanface::embedded();
    let opts = MeshOptions {
        subdivisions: a.subdivisions,
        ..Default::default()
    };
    let m = mesh::build(&model.mean, &shape2, texture.dimensions(), &opts)?;
    let scalars = match a.mode {
        Mode::Basis(i) => Some(mesh::basis_displacement(&model, i, &opts)?),
        _ => None,
    };
    let gpu = Gpu::new(a.backend)?;
    let mut renderer = FaceRenderer::new(&gpu.device, OFFSCREEN_FORMAT);
    let target = Offscreen::new(&gpu, a.size, a.size)?;
    let scene = Scene {
        scalars: scalars.as_deref(),
        mode: a.mode,
        wireframe: a.overlays,
        landmarks: a.overlays,
        ..Scene::new(&m, Some(&texture), View::orbit_around(&m, 25.0, 10.0))
    };
    println!(
        "{} x {} {:?}, mesh {} vertices / {} triangles, {} texture, on {}",
        a.size,
        a.size,
        a.mode,
        m.positions.len(),
        m.triangles.len(),
        format_args!("{} x {}", texture.width(), texture.height()),
        gpu.describe()
    );
    for _ in 0..5 {
        target.render(&gpu, &mut renderer, &scene)?;
    }
    let mut draw = Vec::with_capacity(a.frames);
    for _ in 0..a.frames {
        let t = Instant::now();
        let img = target.draw_and_read(&gpu, &renderer, scene.style.clear)?;
        draw.push(t.elapsed().as_secs_f64() * 1e3);
        std::hint::black_box(img);
    }
    let mut full = Vec::with_capacity(a.frames);
    for _ in 0..a.frames {
        let t = Instant::now();
        let img = target.render(&gpu, &mut renderer, &scene)?;
        full.push(t.elapsed().as_secs_f64() * 1e3);
        std::hint::black_box(img);
    }
    summary("render + readback", &mut draw);
    summary("upload (mesh + texture) + render + readback", &mut full);
    Ok(())
}
