//! Render to a texture and read it back: the CLI's and the tests' target.

use super::{FaceRenderer, Gpu, Scene, DEPTH_FORMAT};
use crate::error::{Error, Result};
use image::RgbaImage;

/// The colour format of offscreen renders (sRGB, so PNGs hold display values).
pub const OFFSCREEN_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8UnormSrgb;

/// A colour + depth target of a fixed size with a read-back buffer.
#[derive(Debug)]
pub struct Offscreen {
    width: u32,
    height: u32,
    color: wgpu::Texture,
    color_view: wgpu::TextureView,
    depth_view: wgpu::TextureView,
    readback: wgpu::Buffer,
    padded_row: u32,
}

impl Offscreen {
    /// A `width` x `height` target (for a renderer made with [`OFFSCREEN_FORMAT`]).
    pub fn new(gpu: &Gpu, width: u32, height: u32) -> Result<Offscreen> {
        let max = gpu.device.limits().max_texture_dimension_2d;
        if width == 0 || height == 0 || width > max || height > max {
            return Err(Error::Invalid(format!(
                "render: target {width} x {height} (each side 1..={max})"
            )));
        }
        let extent = wgpu::Extent3d {
            width,
            height,
            depth_or_array_layers: 1,
        };
        let texture = |label, format, usage| {
            gpu.device.create_texture(&wgpu::TextureDescriptor {
                label: Some(label),
                size: extent,
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format,
                usage,
                view_formats: &[],
            })
        };
        let color = texture(
            "facetrace offscreen colour",
            OFFSCREEN_FORMAT,
            wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
        );
        let depth = texture(
            "facetrace offscreen depth",
            DEPTH_FORMAT,
            wgpu::TextureUsages::RENDER_ATTACHMENT,
        );
        let align = wgpu::COPY_BYTES_PER_ROW_ALIGNMENT;
        let padded_row = (4 * width).div_ceil(align) * align;
        let readback = gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("facetrace readback"),
            size: padded_row as u64 * height as u64,
            usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
            mapped_at_creation: false,
        });
        Ok(Offscreen {
            width,
            height,
            color_view: color.create_view(&Default::default()),
            depth_view: depth.create_view(&Default::default()),
            color,
            readback,
            padded_row,
        })
    }

    pub fn size(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    /// Prepares `scene`, draws it and reads the image back.
    pub fn render(
        &self,
        gpu: &Gpu,
        renderer: &mut FaceRenderer,
        scene: &Scene,
    ) -> Result<RgbaImage> {
        renderer.prepare(&gpu.device, &gpu.queue, scene, self.width, self.height)?;
        self.draw_and_read(gpu, renderer, scene.style.clear)
    }

    /// Draws what `renderer` last prepared (cleared to `clear`, linear RGBA) and reads it back.
    pub fn draw_and_read(
        &self,
        gpu: &Gpu,
        renderer: &FaceRenderer,
        clear: [f32; 4],
    ) -> Result<RgbaImage> {
        if renderer.color_format() != OFFSCREEN_FORMAT {
            return Err(Error::Invalid(format!(
                "render: the renderer writes {:?}, the offscreen target is {OFFSCREEN_FORMAT:?}",
                renderer.color_format()
            )));
        }
        let mut encoder = gpu
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("facetrace offscreen"),
            });
        {
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("facetrace offscreen"),
                color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                    view: &self.color_view,
                    depth_slice: None,
                    resolve_target: None,
                    ops: wgpu::Operations {
                        load: wgpu::LoadOp::Clear(wgpu::Color {
                            r: clear[0] as f64,
                            g: clear[1] as f64,
                            b: clear[2] as f64,
                            a: clear[3] as f64,
                        }),
                        store: wgpu::StoreOp::Store,
                    },
                })],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &self.depth_view,
                    depth_ops: Some(wgpu::Operations {
                        load: wgpu::LoadOp::Clear(1.0),
                        store: wgpu::StoreOp::Discard,
                    }),
                    stencil_ops: None,
                }),
                ..Default::default()
            });
            renderer.paint(&mut pass);
        }
        encoder.copy_texture_to_buffer(
            wgpu::TexelCopyTextureInfo {
                texture: &self.color,
                mip_level: 0,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::All,
            },
            wgpu::TexelCopyBufferInfo {
                buffer: &self.readback,
                layout: wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some(self.padded_row),
                    rows_per_image: Some(self.height),
                },
            },
            wgpu::Extent3d {
                width: self.width,
                height: self.height,
                depth_or_array_layers: 1,
            },
        );
        gpu.queue.submit([encoder.finish()]);
        let slice = self.readback.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        let gpu_err = |e: String| Error::Invalid(format!("render: reading the image back: {e}"));
        gpu.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| gpu_err(e.to_string()))?;
        rx.recv()
            .map_err(|e| gpu_err(e.to_string()))?
            .map_err(|e| gpu_err(e.to_string()))?;
        let mut out = Vec::with_capacity((4 * self.width * self.height) as usize);
        {
            let view = slice
                .get_mapped_range()
                .map_err(|e| gpu_err(e.to_string()))?;
            for row in view.chunks_exact(self.padded_row as usize) {
                out.extend_from_slice(&row[..(4 * self.width) as usize]);
            }
        }
        self.readback.unmap();
        RgbaImage::from_raw(self.width, self.height, out)
            .ok_or_else(|| gpu_err("wrong buffer size".into()))
    }
}
