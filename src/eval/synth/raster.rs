//! A small CPU rasteriser for the synthetic frames: triangles in the camera frame, projected by
//! [`Camera::project`] (the same projection the fit and the wgpu renderer use), z-buffered,
//! perspective-correct, Lambert-lit, supersampled. Deterministic to the bit on every machine,
//! so tests need no GPU.

use crate::camera::Camera;
use crate::pictures::sampling::{bilinear, scan_triangle};
use glam::{Vec2, Vec3};
use image::RgbImage;

/// A directional light with an ambient term (linear intensities, 1 = the texture as it is).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Light {
    /// Unit vector from the surface toward the light, camera frame.
    pub toward: Vec3,
    pub ambient: f32,
    pub diffuse: f32,
}

impl Default for Light {
    fn default() -> Self {
        Light {
            toward: Vec3::new(-0.3, -0.4, -1.0).normalize(),
            ambient: 0.45,
            diffuse: 0.65,
        }
    }
}

impl Light {
    fn shade(&self, normal: Vec3) -> f32 {
        self.ambient + self.diffuse * normal.dot(self.toward).max(0.0)
    }
}

/// How a triangle set is coloured.
#[derive(Clone, Copy, Debug)]
pub enum Material<'a> {
    /// Bilinear samples of the image at the vertices' texture coordinates (0..1, y down).
    Texture(&'a RgbImage),
    /// One colour (0..255 per channel).
    Flat([f32; 3]),
}

/// A colour and depth buffer `factor` times the size of the output in each direction. Samples
/// nothing covers show the background at [`Canvas::finish`].
pub struct Canvas {
    width: u32,
    height: u32,
    factor: u32,
    camera: Camera,
    color: Vec<[f32; 3]>,
    depth: Vec<f32>,
}

impl Canvas {
    /// A `width` x `height` output seen by `camera` (intrinsics of that size), drawn at
    /// `factor` x `factor` samples per output pixel.
    pub fn new(width: u32, height: u32, camera: &Camera, factor: u32) -> Canvas {
        let factor = factor.max(1);
        let (w, h) = (width * factor, height * factor);
        let n = (w * h) as usize;
        Canvas {
            width: w,
            height: h,
            factor,
            camera: camera.scaled(factor as f32, factor as f32),
            color: vec![[0.0; 3]; n],
            depth: vec![f32::INFINITY; n],
        }
    }

    /// Draws the triangles whose front faces the camera. `positions` and `normals` are in the
    /// camera frame (z forward, cm); `uvs` are texture coordinates (only read for a texture).
    /// A triangle is front-facing when `(b − a) × (c − a)` points toward the camera.
    pub fn draw(
        &mut self,
        positions: &[Vec3],
        normals: &[Vec3],
        uvs: &[Vec2],
        triangles: &[[u32; 3]],
        material: Material,
        light: &Light,
    ) {
        let screen: Vec<Vec2> = positions.iter().map(|&p| self.camera.project(p)).collect();
        for t in triangles {
            let [a, b, c] = t.map(|i| i as usize);
            let (pa, pb, pc) = (positions[a], positions[b], positions[c]);
            // Behind the camera or not finite: not drawn.
            let s = [screen[a], screen[b], screen[c]];
            if !(pa.z > 0.0 && pb.z > 0.0 && pc.z > 0.0 && s.iter().all(|v| v.is_finite())) {
                continue;
            }
            if (pb - pa).cross(pc - pa).dot(pa) >= 0.0 {
                continue;
            }
            let inv_z = [1.0 / pa.z, 1.0 / pb.z, 1.0 / pc.z];
            let (width, depth, color) = (self.width, &mut self.depth, &mut self.color);
            scan_triangle(s, (self.width, self.height), 0.0, |x, y, l| {
                // Screen-space barycentrics to perspective-corrected ones.
                let q = [l[0] * inv_z[0], l[1] * inv_z[1], l[2] * inv_z[2]];
                let sum = q[0] + q[1] + q[2];
                let z = 1.0 / sum;
                let i = (y * width + x) as usize;
                if z >= depth[i] {
                    return;
                }
                let q = q.map(|v| v / sum);
                let n =
                    (q[0] * normals[a] + q[1] * normals[b] + q[2] * normals[c]).normalize_or_zero();
                let base = match material {
                    Material::Flat(c) => c,
                    Material::Texture(img) => {
                        let uv = q[0] * uvs[a] + q[1] * uvs[b] + q[2] * uvs[c];
                        texel(img, uv)
                    }
                };
                depth[i] = z;
                color[i] = base.map(|c| c * light.shade(n));
            });
        }
    }

    /// The depth (cm) of the nearest surface drawn at output pixel position `p` (0-based
    /// pixel centres), from the sample under it; None where nothing was drawn or outside.
    pub fn depth_at(&self, p: Vec2) -> Option<f32> {
        let f = self.factor as f32;
        let (x, y) = ((p.x + 0.5) * f, (p.y + 0.5) * f);
        if !(x >= 0.0 && y >= 0.0 && x < self.width as f32 && y < self.height as f32) {
            return None;
        }
        let d = self.depth[y as usize * self.width as usize + x as usize];
        d.is_finite().then_some(d)
    }

    /// The picture at output size over `background` (of that size): each pixel the mean of
    /// its samples.
    pub fn finish(&self, background: &RgbImage) -> RgbImage {
        let f = self.factor;
        let norm = 1.0 / (f * f) as f32;
        let mut out = background.clone();
        for (x, y, px) in out.enumerate_pixels_mut() {
            let back = px.0.map(|c| c as f32);
            let mut acc = [0.0f32; 3];
            for dy in 0..f {
                let row = ((y * f + dy) * self.width + x * f) as usize;
                for i in row..row + f as usize {
                    let c = if self.depth[i].is_finite() {
                        &self.color[i]
                    } else {
                        &back
                    };
                    for k in 0..3 {
                        acc[k] += c[k];
                    }
                }
            }
            // `as u8` saturates, so this rounds and clamps.
            px.0 = acc.map(|v| (v * norm + 0.5) as u8);
        }
        out
    }
}

/// Bilinear sample at texture coordinate `uv` ((0, 0) the image's top-left corner), clamped
/// to the image.
fn texel(img: &RgbImage, uv: Vec2) -> [f32; 3] {
    let max = Vec2::new(img.width() as f32 - 1.0, img.height() as f32 - 1.0);
    let p = (uv * Vec2::new(img.width() as f32, img.height() as f32) - 0.5).clamp(Vec2::ZERO, max);
    bilinear(img, p).unwrap_or([0.0; 3])
}
