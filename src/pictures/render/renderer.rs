//! The pipelines, buffers and the prepare/paint split.

use super::{Mode, Scene, DEPTH_FORMAT};
use crate::error::{Error, Result};
use crate::shape::N_POINTS;
use image::RgbImage;

/// Floats per vertex: position 3, normal 3, uv 2, scalar 1.
const VERTEX_FLOATS: usize = 9;
/// Bytes of the uniform block (`Globals` in shader.wgsl): a 4 x 4 matrix and 7 vec4s.
const GLOBALS_BYTES: u64 = (16 + 7 * 4) * 4;
/// How far wireframe and points are lifted off the surface along the normal, cm.
const OVERLAY_OFFSET_CM: f32 = 0.03;

/// Draws a [`Scene`] into a caller's render pass (see the module docs).
#[derive(Debug)]
pub struct FaceRenderer {
    color_format: wgpu::TextureFormat,
    layout: wgpu::BindGroupLayout,
    sampler: wgpu::Sampler,
    globals: wgpu::Buffer,
    surface: wgpu::RenderPipeline,
    lines: wgpu::RenderPipeline,
    points: wgpu::RenderPipeline,
    background: wgpu::RenderPipeline,
    texture: Option<(wgpu::Texture, (u32, u32))>,
    bind_group: Option<wgpu::BindGroup>,
    vertices: Option<wgpu::Buffer>,
    vertex_capacity: u64,
    triangles: Option<wgpu::Buffer>,
    triangle_capacity: u64,
    edges: Option<wgpu::Buffer>,
    edge_capacity: u64,
    draw: Draw,
}

/// What [`FaceRenderer::paint`] records, as decided by the last prepare.
#[derive(Clone, Copy, Debug, Default)]
struct Draw {
    ready: bool,
    triangle_indices: u32,
    edge_indices: u32,
    landmarks: u32,
    wire: bool,
    background: bool,
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn u32_bytes(v: &[u32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

impl FaceRenderer {
    /// Pipelines for a colour target of `color_format` (an sRGB format gives correct blending of
    /// the frame's sRGB texels) with a [`DEPTH_FORMAT`] depth target, single-sampled.
    pub fn new(device: &wgpu::Device, color_format: wgpu::TextureFormat) -> FaceRenderer {
        let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("facetrace face shader"),
            source: wgpu::ShaderSource::Wgsl(include_str!("shader.wgsl").into()),
        });
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("facetrace globals + frame"),
            entries: &[
                wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: wgpu::ShaderStages::VERTEX_FRAGMENT,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: false,
                        min_binding_size: wgpu::BufferSize::new(GLOBALS_BYTES),
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 1,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Float { filterable: true },
                        view_dimension: wgpu::TextureViewDimension::D2,
                        multisampled: false,
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 2,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Filtering),
                    count: None,
                },
            ],
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("facetrace face"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let attributes = wgpu::vertex_attr_array![
            0 => Float32x3, 1 => Float32x3, 2 => Float32x2, 3 => Float32
        ];
        let per_vertex = wgpu::VertexBufferLayout {
            array_stride: (VERTEX_FLOATS * 4) as u64,
            step_mode: wgpu::VertexStepMode::Vertex,
            attributes: &attributes,
        };
        let per_instance = wgpu::VertexBufferLayout {
            step_mode: wgpu::VertexStepMode::Instance,
            ..per_vertex.clone()
        };
        let pipeline = |label: &str,
                        vs: &str,
                        fs: &str,
                        buffers: &[Option<wgpu::VertexBufferLayout>],
                        topology: wgpu::PrimitiveTopology,
                        depth_write: bool,
                        compare: wgpu::CompareFunction| {
            device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
                label: Some(label),
                layout: Some(&pipeline_layout),
                vertex: wgpu::VertexState {
                    module: &shader,
                    entry_point: Some(vs),
                    compilation_options: Default::default(),
                    buffers,
                },
                primitive: wgpu::PrimitiveState {
                    topology,
                    cull_mode: None,
                    ..Default::default()
                },
                depth_stencil: Some(wgpu::DepthStencilState {
                    format: DEPTH_FORMAT,
                    depth_write_enabled: Some(depth_write),
                    depth_compare: Some(compare),
                    stencil: Default::default(),
                    bias: Default::default(),
                }),
                multisample: Default::default(),
                fragment: Some(wgpu::FragmentState {
                    module: &shader,
                    entry_point: Some(fs),
                    compilation_options: Default::default(),
                    targets: &[Some(wgpu::ColorTargetState {
                        format: color_format,
                        blend: None,
                        write_mask: wgpu::ColorWrites::ALL,
                    })],
                }),
                multiview_mask: None,
                cache: None,
            })
        };
        use wgpu::{CompareFunction as C, PrimitiveTopology as T};
        let surface = pipeline(
            "facetrace surface",
            "vs_surface",
            "fs_surface",
            &[Some(per_vertex.clone())],
            T::TriangleList,
            true,
            C::Less,
        );
        let lines = pipeline(
            "facetrace wireframe",
            "vs_line",
            "fs_line",
            &[Some(per_vertex)],
            T::LineList,
            false,
            C::LessEqual,
        );
        let points = pipeline(
            "facetrace landmarks",
            "vs_point",
            "fs_point",
            &[Some(per_instance)],
            T::TriangleList,
            false,
            C::LessEqual,
        );
        let background = pipeline(
            "facetrace background",
            "vs_background",
            "fs_background",
            &[],
            T::TriangleList,
            false,
            C::Always,
        );
        let sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            label: Some("facetrace frame sampler"),
            address_mode_u: wgpu::AddressMode::ClampToEdge,
            address_mode_v: wgpu::AddressMode::ClampToEdge,
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            ..Default::default()
        });
        let globals = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("facetrace globals"),
            size: GLOBALS_BYTES,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        FaceRenderer {
            color_format,
            layout,
            sampler,
            globals,
            surface,
            lines,
            points,
            background,
            texture: None,
            bind_group: None,
            vertices: None,
            vertex_capacity: 0,
            triangles: None,
            triangle_capacity: 0,
            edges: None,
            edge_capacity: 0,
            draw: Draw::default(),
        }
    }

    /// The colour format the pipelines write.
    pub fn color_format(&self) -> wgpu::TextureFormat {
        self.color_format
    }

    /// Uploads `scene` for a `width` x `height` target: mesh, frame texture, matrices.
    ///
    /// Errors: [`Error::Invalid`] for a scene that cannot be drawn (an empty mesh, scalars of the
    /// wrong length, a basis mode without scalars).
    pub fn prepare(
        &mut self,
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        scene: &Scene,
        width: u32,
        height: u32,
    ) -> Result<()> {
        let mesh = scene.mesh;
        let n = mesh.positions.len();
        if n < N_POINTS || mesh.triangles.is_empty() {
            return Err(Error::Invalid(format!(
                "render: a mesh of {n} vertices and {} triangles (it needs the 68 landmarks)",
                mesh.triangles.len()
            )));
        }
        if mesh.normals.len() != n || mesh.uvs.len() != n {
            return Err(Error::Invalid(
                "render: the mesh has normals or uvs missing".into(),
            ));
        }
        if let Some(s) = scene.scalars {
            if s.len() != n {
                return Err(Error::Invalid(format!(
                    "render: {} per-vertex values for {n} vertices",
                    s.len()
                )));
            }
        }
        if matches!(scene.mode, Mode::Basis(_)) && scene.scalars.is_none() {
            return Err(Error::Invalid(
                "render: the basis colour map needs per-vertex values".into(),
            ));
        }
        if width == 0 || height == 0 {
            return Err(Error::Invalid(format!(
                "render: empty target {width} x {height}"
            )));
        }

        // Vertices.
        let mut data = Vec::with_capacity(n * VERTEX_FLOATS);
        for i in 0..n {
            let (p, nn, uv) = (mesh.positions[i], mesh.normals[i], mesh.uvs[i]);
            let s = scene.scalars.map_or(0.0, |s| s[i]);
            data.extend_from_slice(&[p.x, p.y, p.z, nn.x, nn.y, nn.z, uv.x, uv.y, s]);
        }
        let bytes = f32_bytes(&data);
        upload(
            device,
            queue,
            &mut self.vertices,
            &mut self.vertex_capacity,
            &bytes,
            wgpu::BufferUsages::VERTEX,
            "facetrace vertices",
        );
        let tri: Vec<u32> = mesh.triangles.iter().flatten().copied().collect();
        upload(
            device,
            queue,
            &mut self.triangles,
            &mut self.triangle_capacity,
            &u32_bytes(&tri),
            wgpu::BufferUsages::INDEX,
            "facetrace triangles",
        );
        let wire = scene.wireframe || scene.mode == Mode::Wire;
        let mut edge_indices = 0;
        if wire {
            let e: Vec<u32> = mesh.edges().into_iter().flatten().collect();
            edge_indices = e.len() as u32;
            upload(
                device,
                queue,
                &mut self.edges,
                &mut self.edge_capacity,
                &u32_bytes(&e),
                wgpu::BufferUsages::INDEX,
                "facetrace edges",
            );
        }

        // The frame texture (a 1 x 1 grey one without a frame).
        let grey = RgbImage::from_pixel(1, 1, image::Rgb([160, 160, 160]));
        let tex = scene.texture.unwrap_or(&grey);
        self.upload_texture(device, queue, tex);

        // Globals.
        let (clip, eye) = scene.view.matrices(mesh, width, height);
        let (centre, _) = mesh.bounding_sphere();
        let to_eye = (eye - centre).normalize_or(glam::Vec3::NEG_Z);
        // A key light above and to the left of the viewer.
        let right = glam::Vec3::Y.cross(-to_eye).normalize_or(glam::Vec3::X);
        let light = (to_eye - 0.5 * glam::Vec3::Y - 0.35 * right).normalize();
        let max_scalar = scene
            .scalars
            .map_or(0.0, |s| s.iter().copied().fold(0.0f32, f32::max));
        let mode = match scene.mode {
            Mode::Textured => 0.0,
            Mode::Shaded => 1.0,
            Mode::Wire => 2.0,
            Mode::Basis(_) => 3.0,
        };
        let st = &scene.style;
        let surface = if scene.mode == Mode::Wire {
            st.clear
        } else {
            st.surface
        };
        let mut g: Vec<f32> = clip.to_cols_array().to_vec();
        g.extend_from_slice(&[eye.x, eye.y, eye.z, 1.0]);
        g.extend_from_slice(&[light.x, light.y, light.z, 0.0]);
        g.extend_from_slice(&[
            mode,
            if max_scalar > 0.0 {
                1.0 / max_scalar
            } else {
                0.0
            },
            st.point_radius_px,
            OVERLAY_OFFSET_CM,
        ]);
        g.extend_from_slice(&[width as f32, height as f32, 0.0, 0.0]);
        g.extend_from_slice(&surface);
        g.extend_from_slice(&st.wire);
        g.extend_from_slice(&st.points);
        queue.write_buffer(&self.globals, 0, &f32_bytes(&g));

        self.draw = Draw {
            ready: true,
            triangle_indices: tri.len() as u32,
            edge_indices,
            landmarks: if scene.landmarks { N_POINTS as u32 } else { 0 },
            wire,
            background: scene.background && scene.texture.is_some(),
        };
        Ok(())
    }

    fn upload_texture(&mut self, device: &wgpu::Device, queue: &wgpu::Queue, img: &RgbImage) {
        let size = img.dimensions();
        if self.texture.as_ref().map(|t| t.1) != Some(size) {
            let texture = device.create_texture(&wgpu::TextureDescriptor {
                label: Some("facetrace frame"),
                size: wgpu::Extent3d {
                    width: size.0,
                    height: size.1,
                    depth_or_array_layers: 1,
                },
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format: wgpu::TextureFormat::Rgba8UnormSrgb,
                usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
                view_formats: &[],
            });
            let view = texture.create_view(&Default::default());
            self.bind_group = Some(device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("facetrace globals + frame"),
                layout: &self.layout,
                entries: &[
                    wgpu::BindGroupEntry {
                        binding: 0,
                        resource: self.globals.as_entire_binding(),
                    },
                    wgpu::BindGroupEntry {
                        binding: 1,
                        resource: wgpu::BindingResource::TextureView(&view),
                    },
                    wgpu::BindGroupEntry {
                        binding: 2,
                        resource: wgpu::BindingResource::Sampler(&self.sampler),
                    },
                ],
            }));
            self.texture = Some((texture, size));
        }
        let mut rgba = vec![255u8; 4 * img.as_raw().len() / 3];
        for (d, s) in rgba.chunks_exact_mut(4).zip(img.as_raw().chunks_exact(3)) {
            d[..3].copy_from_slice(s);
        }
        let texture = &self.texture.as_ref().expect("created above").0;
        queue.write_texture(
            wgpu::TexelCopyTextureInfo {
                texture,
                mip_level: 0,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::All,
            },
            &rgba,
            wgpu::TexelCopyBufferLayout {
                offset: 0,
                bytes_per_row: Some(4 * size.0),
                rows_per_image: Some(size.1),
            },
            wgpu::Extent3d {
                width: size.0,
                height: size.1,
                depth_or_array_layers: 1,
            },
        );
    }

    /// Records the prepared scene's draws into `pass` (colour attachment of
    /// [`FaceRenderer::color_format`], depth attachment of [`DEPTH_FORMAT`], cleared by the
    /// caller). Draws nothing before the first successful prepare.
    pub fn paint(&self, pass: &mut wgpu::RenderPass<'_>) {
        let d = self.draw;
        let (Some(bind), Some(vertices), Some(triangles)) =
            (&self.bind_group, &self.vertices, &self.triangles)
        else {
            return;
        };
        if !d.ready {
            return;
        }
        pass.set_bind_group(0, bind, &[]);
        if d.background {
            pass.set_pipeline(&self.background);
            pass.draw(0..3, 0..1);
        }
        pass.set_pipeline(&self.surface);
        pass.set_vertex_buffer(0, vertices.slice(..));
        pass.set_index_buffer(triangles.slice(..), wgpu::IndexFormat::Uint32);
        pass.draw_indexed(0..d.triangle_indices, 0, 0..1);
        if d.wire {
            if let Some(edges) = &self.edges {
                pass.set_pipeline(&self.lines);
                pass.set_index_buffer(edges.slice(..), wgpu::IndexFormat::Uint32);
                pass.draw_indexed(0..d.edge_indices, 0, 0..1);
            }
        }
        if d.landmarks > 0 {
            pass.set_pipeline(&self.points);
            pass.set_vertex_buffer(0, vertices.slice(..));
            pass.draw(0..6, 0..d.landmarks);
        }
    }
}

/// Writes `bytes` into `buffer`, replacing it with a larger one when it does not fit.
fn upload(
    device: &wgpu::Device,
    queue: &wgpu::Queue,
    buffer: &mut Option<wgpu::Buffer>,
    capacity: &mut u64,
    bytes: &[u8],
    usage: wgpu::BufferUsages,
    label: &str,
) {
    let len = (bytes.len() as u64).max(4);
    if buffer.is_none() || *capacity < len {
        let size = len.next_power_of_two();
        *buffer = Some(device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size,
            usage: usage | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        }));
        *capacity = size;
    }
    if !bytes.is_empty() {
        queue.write_buffer(buffer.as_ref().expect("created above"), 0, bytes);
    }
}
