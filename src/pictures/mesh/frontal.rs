//! A frontal texture accumulated over frames, so the face stays textured where the current
//! frame does not see it (the far cheek of a turned head).
//!
//! The texture is an atlas laid out like [`super::REFERENCE_LAYOUT`] seen frontally. Each frame
//! adds its pixels to the atlas triangle by triangle (a piecewise-affine warp through the mesh),
//! weighted by how squarely the camera sees that triangle: `w = cos⁴ θ` with θ the angle
//! between the triangle's normal and the ray to the camera, 0 below [`MIN_COSINE`]. Frontal
//! views dominate; triangles turned away add nothing. Occlusion (the cheek behind the nose at
//! large yaw) is not tested for: such triangles are already steep and weigh little.

use super::{build, coarse_vertices, Mesh, MeshOptions, REFERENCE_LAYOUT};
use crate::error::{Error, Result};
use crate::face3d::Shape3;
use crate::pictures::sampling::bilinear;
use crate::shape::{Shape, N_POINTS};
use glam::{Vec2, Vec3};
use image::{Rgb, RgbImage};

/// Triangles seen at a cosine below this add nothing.
pub const MIN_COSINE: f32 = 0.2;

/// Colour sums and weights over a square atlas.
#[derive(Clone, Debug)]
pub struct FrontalTexture {
    size: u32,
    opts: MeshOptions,
    /// Per mesh vertex, where it sits in the atlas (0..1, like [`Mesh::uvs`]).
    uvs: Vec<glam::Vec2>,
    sum: Vec<[f32; 3]>,
    weight: Vec<f32>,
    frames: usize,
}

impl FrontalTexture {
    /// An empty `size` x `size` atlas for meshes built with `opts`.
    pub fn new(size: u32, opts: &MeshOptions) -> Result<FrontalTexture> {
        if !(16..=4096).contains(&size) {
            return Err(Error::Invalid(format!(
                "frontal texture: size {size}, expected 16..=4096"
            )));
        }
        let layout = Shape(REFERENCE_LAYOUT.map(|[x, y]| Vec2::new(x, y)));
        let flat3: Shape3 = layout.0.map(|p| p.extend(0.0));
        let (_, coarse) = coarse_vertices(&flat3, &layout, opts.forehead);
        let lo = coarse.iter().copied().fold(Vec2::INFINITY, Vec2::min);
        let hi = coarse.iter().copied().fold(Vec2::NEG_INFINITY, Vec2::max);
        let margin = 0.04 * size as f32;
        let scale = (size as f32 - 2.0 * margin) / (hi - lo).max_element();
        let centre = 0.5 * (lo + hi);
        let half = 0.5 * size as f32 - 0.5;
        let atlas = Shape(layout.0.map(|p| (p - centre) * scale + Vec2::splat(half)));
        let m = build(&flat3, &atlas, (size, size), opts)?;
        let n = (size * size) as usize;
        Ok(FrontalTexture {
            size,
            opts: *opts,
            uvs: m.uvs,
            sum: vec![[0.0; 3]; n],
            weight: vec![0.0; n],
            frames: 0,
        })
    }

    /// Where each vertex of a mesh built with this texture's options lies in the atlas: give
    /// these to a mesh (`mesh.uvs = ft.uvs().to_vec()`) to draw it with [`FrontalTexture::image`].
    pub fn uvs(&self) -> &[Vec2] {
        &self.uvs
    }

    pub fn size(&self) -> u32 {
        self.size
    }

    /// Frames added so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Adds one frame. `mesh` must be built with this texture's options from the frame's 2D
    /// landmarks and the 3D landmarks in the camera frame (the fitted pose applied), so that
    /// its uvs point into `frame` and its normals give the viewing angle (camera at the origin).
    pub fn add(&mut self, frame: &RgbImage, mesh: &Mesh) -> Result<()> {
        if mesh.positions.len() != self.uvs.len() {
            return Err(Error::Invalid(format!(
                "frontal texture: a mesh of {} vertices, expected {} (built with other options?)",
                mesh.positions.len(),
                self.uvs.len()
            )));
        }
        let (fw, fh) = frame.dimensions();
        if fw == 0 || fh == 0 {
            return Err(Error::Invalid("frontal texture: empty frame".into()));
        }
        let s = self.size as f32;
        let fsize = Vec2::new(fw as f32, fh as f32);
        for tri in &mesh.triangles {
            let [a, b, c] = tri.map(|i| i as usize);
            let (pa, pb, pc) = (mesh.positions[a], mesh.positions[b], mesh.positions[c]);
            let normal = (pb - pa).cross(pc - pa).normalize_or_zero();
            let centre = (pa + pb + pc) / 3.0;
            let cos = normal.dot(-centre.normalize_or(Vec3::Z));
            if cos < MIN_COSINE {
                continue;
            }
            let w = cos.powi(4);
            let dst = [a, b, c].map(|i| self.uvs[i] * s - 0.5);
            let src = [a, b, c].map(|i| mesh.uvs[i] * fsize - 0.5);
            let size = (self.size, self.size);
            // A little past the edges, so neighbouring triangles leave no cracks.
            crate::pictures::sampling::scan_triangle(dst, size, 1e-3, |x, y, l| {
                let q = l[0] * src[0] + l[1] * src[1] + l[2] * src[2];
                let Some(rgb) = bilinear(frame, q) else {
                    return;
                };
                let k = (y * self.size + x) as usize;
                for (acc, v) in self.sum[k].iter_mut().zip(rgb) {
                    *acc += w * v;
                }
                self.weight[k] += w;
            });
        }
        self.frames += 1;
        Ok(())
    }

    /// The accumulated atlas; texels no frame has seen are `fill`.
    pub fn image(&self, fill: [u8; 3]) -> RgbImage {
        RgbImage::from_fn(self.size, self.size, |x, y| {
            let k = (y * self.size + x) as usize;
            let w = self.weight[k];
            if w > 0.0 {
                Rgb(self.sum[k].map(|v| (v / w).round().clamp(0.0, 255.0) as u8))
            } else {
                Rgb(fill)
            }
        })
    }

    /// The summed weight at each texel (0 where unseen), row-major.
    pub fn weights(&self) -> &[f32] {
        &self.weight
    }

    /// The options meshes must be built with.
    pub fn options(&self) -> &MeshOptions {
        &self.opts
    }

    /// Where landmark `i` lies in the atlas, pixels.
    pub fn landmark_pixel(&self, i: usize) -> Vec2 {
        assert!(i < N_POINTS);
        self.uvs[i] * self.size as f32 - 0.5
    }
}
