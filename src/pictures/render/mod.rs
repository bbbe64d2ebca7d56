//! The GPU renderer of the 3D face (wgpu; feature `gui`): the mesh lit and textured with the
//! video frame, shaded, or colour-mapped by a per-vertex value (how far a basis moves each
//! vertex); a wireframe overlay; the landmark points; seen by an orbit camera or by the video
//! camera over the frame.
//!
//! One renderer, two targets. [`FaceRenderer::prepare`] uploads a [`Scene`] and
//! [`FaceRenderer::paint`] records its draws into a render pass that the caller owns, with a
//! colour attachment of the renderer's format and a [`DEPTH_FORMAT`] depth attachment; so the
//! same code draws into [`Offscreen`] (render to a texture, read back, PNG) and into a GUI's
//! own colour + depth texture. [`Gpu::new`] finds an adapter: Vulkan first (Mesa's lavapipe on a
//! machine without a GPU), then GL (llvmpipe); without either it returns an error and the
//! headless core is unaffected.

mod offscreen;
mod renderer;

pub use offscreen::{Offscreen, OFFSCREEN_FORMAT};
pub use renderer::FaceRenderer;

use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::pictures::mesh::Mesh;
use crate::pictures::orbit::Orbit;
use glam::{Mat4, Vec3};
use image::RgbImage;

/// The depth attachment format every pipeline expects.
pub const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;

/// Which graphics API to look for an adapter on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum GraphicsApi {
    /// Vulkan, then GL.
    #[default]
    Auto,
    Vulkan,
    Gl,
}

impl std::str::FromStr for GraphicsApi {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<GraphicsApi, String> {
        match s.to_ascii_lowercase().as_str() {
            "auto" => Ok(GraphicsApi::Auto),
            "vulkan" | "vk" => Ok(GraphicsApi::Vulkan),
            "gl" | "gles" | "opengl" => Ok(GraphicsApi::Gl),
            _ => Err(format!("unknown backend {s:?} (auto, vulkan, gl)")),
        }
    }
}

/// A device and queue on one adapter.
#[derive(Debug)]
pub struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub adapter: wgpu::Adapter,
    pub info: wgpu::AdapterInfo,
}

impl Gpu {
    /// Opens an adapter on `backend` (for [`GraphicsApi::Auto`]: Vulkan, else GL). Software
    /// adapters (lavapipe, llvmpipe) are accepted.
    ///
    /// Errors: [`Error::Invalid`] naming the backends tried when none has an adapter, or when
    /// the device cannot be created.
    pub fn new(backend: GraphicsApi) -> Result<Gpu> {
        let order: &[wgpu::Backends] = match backend {
            GraphicsApi::Auto => &[wgpu::Backends::VULKAN, wgpu::Backends::GL],
            GraphicsApi::Vulkan => &[wgpu::Backends::VULKAN],
            GraphicsApi::Gl => &[wgpu::Backends::GL],
        };
        let mut tried = Vec::new();
        for &backends in order {
            let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
            desc.backends = backends;
            let instance = wgpu::Instance::new(desc);
            let adapter =
                match pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
                    power_preference: wgpu::PowerPreference::HighPerformance,
                    ..Default::default()
                })) {
                    Ok(a) => a,
                    Err(e) => {
                        tried.push(format!("{backends:?}: {e}"));
                        continue;
                    }
                };
            let info = adapter.get_info();
            let (device, queue) =
                pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
                    label: Some("facetrace"),
                    required_limits:
                        wgpu::Limits::downlevel_defaults().using_resolution(adapter.limits()),
                    ..Default::default()
                }))
                .map_err(|e| {
                    Error::Invalid(format!(
                        "GPU: cannot open a device on {} ({:?}): {e}",
                        info.name, info.backend
                    ))
                })?;
            return Ok(Gpu {
                device,
                queue,
                adapter,
                info,
            });
        }
        Err(Error::Invalid(format!(
            "GPU: no graphics adapter found ({}). On a machine without a GPU install Mesa's \
             software drivers (Debian: mesa-vulkan-drivers for Vulkan/lavapipe; libegl1 and \
             libgl1-mesa-dri for GL/llvmpipe). Headless commands (export-mesh, fitting) do not \
             need one.",
            tried.join("; ")
        )))
    }

    /// "name (backend, device type)", e.g. "llvmpipe (LLVM 15.0.6, 256 bits) (Vulkan, Cpu)".
    pub fn describe(&self) -> String {
        format!(
            "{} ({:?}, {:?})",
            self.info.name, self.info.backend, self.info.device_type
        )
    }
}

/// How the surface is coloured.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// The frame mapped on the mesh through its texture coordinates, lit.
    Textured,
    /// A plain lit surface.
    Shaded,
    /// Hidden-line wireframe: the surface in the background colour, its visible edges drawn.
    Wire,
    /// The per-vertex values of [`Scene::scalars`] as a colour map (blue 0 to red at the
    /// largest value), lit.
    Basis(usize),
}

impl std::str::FromStr for Mode {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Mode, String> {
        match s {
            "textured" => Ok(Mode::Textured),
            "shaded" => Ok(Mode::Shaded),
            "wire" => Ok(Mode::Wire),
            _ => match s.strip_prefix("basis:").map(str::parse::<usize>) {
                Some(Ok(i)) => Ok(Mode::Basis(i)),
                _ => Err(format!(
                    "unknown mode {s:?} (textured, shaded, wire, basis:i with i from 0)"
                )),
            },
        }
    }
}

/// Where the face is seen from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum View {
    /// An orbit camera about the mesh, independent of the head pose (mesh in model space).
    Orbit(Orbit),
    /// The video camera: the mesh must be in the camera frame (the fitted pose applied); the
    /// target is taken to show the whole frame of `frame_size`, scaled to the target's size.
    Camera {
        camera: Camera,
        frame_size: (u32, u32),
    },
}

impl View {
    /// A frontal orbit view at `yaw`, `pitch` (degrees) that frames `mesh`.
    pub fn orbit_around(mesh: &Mesh, yaw_deg: f32, pitch_deg: f32) -> View {
        let (c, r) = mesh.bounding_sphere();
        View::Orbit(Orbit::framing(c, r, yaw_deg, pitch_deg))
    }

    /// The clip-from-world matrix for a `width` x `height` target and the camera's position.
    pub fn matrices(&self, mesh: &Mesh, width: u32, height: u32) -> (Mat4, Vec3) {
        match self {
            View::Orbit(o) => {
                let (_, r) = mesh.bounding_sphere();
                let (near, far) = o.depth_range(r);
                let proj = o
                    .intrinsics(width, height)
                    .clip_from_camera(width, height, near, far);
                (proj * o.camera_from_world(), o.eye())
            }
            View::Camera { camera, frame_size } => {
                let sx = width as f32 / frame_size.0 as f32;
                let sy = height as f32 / frame_size.1 as f32;
                let scaled = camera.scaled(sx, sy);
                let (c, r) = mesh.bounding_sphere();
                let near = (c.z - 2.0 * r).max(0.5);
                let far = (c.z + 2.0 * r).max(near + 1.0);
                (
                    scaled.clip_from_camera(width, height, near, far),
                    Vec3::ZERO,
                )
            }
        }
    }
}

/// What to draw.
#[derive(Clone, Copy, Debug)]
pub struct Scene<'a> {
    pub mesh: &'a Mesh,
    /// The frame the mesh's texture coordinates point into (textured mode and background).
    pub texture: Option<&'a RgbImage>,
    /// One value per vertex for [`Mode::Basis`] (e.g. [`crate::pictures::mesh::basis_displacement`]).
    pub scalars: Option<&'a [f32]>,
    pub mode: Mode,
    pub view: View,
    /// Draw the mesh's edges over the surface.
    pub wireframe: bool,
    /// Draw the 68 landmark vertices as discs.
    pub landmarks: bool,
    /// Draw the frame behind the face (meant for [`View::Camera`]).
    pub background: bool,
    pub style: Style,
}

impl<'a> Scene<'a> {
    /// A textured scene seen by `view`, with default style and no overlays.
    pub fn new(mesh: &'a Mesh, texture: Option<&'a RgbImage>, view: View) -> Scene<'a> {
        Scene {
            mesh,
            texture,
            scalars: None,
            mode: Mode::Textured,
            view,
            wireframe: false,
            landmarks: false,
            background: false,
            style: Style::default(),
        }
    }
}

/// Colours (linear RGBA) and sizes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Style {
    pub clear: [f32; 4],
    pub surface: [f32; 4],
    pub wire: [f32; 4],
    pub points: [f32; 4],
    /// Landmark disc radius in pixels.
    pub point_radius_px: f32,
}

impl Default for Style {
    fn default() -> Self {
        Style {
            clear: [0.02, 0.02, 0.03, 1.0],
            surface: [0.72, 0.62, 0.55, 1.0],
            wire: [0.1, 0.9, 0.3, 1.0],
            points: [1.0, 0.25, 0.1, 1.0],
            point_radius_px: 3.0,
        }
    }
}
