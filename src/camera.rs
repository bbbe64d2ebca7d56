//! The pinhole camera: intrinsics A = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], no skew, no lens
//! distortion.
//!
//! Axes are the camera's (OpenCV convention, as in [`crate::face3d`]): x toward image right, y
//! toward image down, z away from the camera along the optical axis. A point `(x, y, z)` with
//! `z > 0` lands on pixel `(fx·x/z + cx, fy·y/z + cy)`, in the 0-based pixel-centre coordinates
//! that [`crate::shape::Shape`] uses. Plain data and plain functions, shared by the fit and the
//! renderers.

use glam::{DVec2, DVec3, Mat4, Vec2, Vec3, Vec4};

/// The horizontal field of view assumed when only the frame size is known, in degrees.
pub const DEFAULT_HFOV_DEG: f32 = 60.0;

/// Pinhole intrinsics in pixels.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Camera {
    /// Focal length along x, pixels.
    pub fx: f32,
    /// Focal length along y, pixels.
    pub fy: f32,
    /// Principal point x, pixels (0-based pixel centres).
    pub cx: f32,
    /// Principal point y, pixels (0-based pixel centres).
    pub cy: f32,
}

impl Camera {
    pub fn new(fx: f32, fy: f32, cx: f32, cy: f32) -> Camera {
        Camera { fx, fy, cx, cy }
    }

    /// The default camera for a `width` x `height` frame: square pixels, a 60° horizontal field
    /// of view ([`DEFAULT_HFOV_DEG`], so `fx = fy = (width / 2) / tan(30°) ≈ 0.866 · width`) and
    /// the principal point at the image centre, `((width − 1) / 2, (height − 1) / 2)` in 0-based
    /// pixel-centre coordinates. The paper calibrates A once; without a calibration this is the
    /// assumption, overridable with [`Camera::with_focal`].
    pub fn from_frame_size(width: u32, height: u32) -> Camera {
        let f = 0.5 * width as f32 / (0.5 * DEFAULT_HFOV_DEG).to_radians().tan();
        Camera::with_focal(f, width, height)
    }

    /// Square pixels with focal length `focal_px`, principal point at the image centre.
    pub fn with_focal(focal_px: f32, width: u32, height: u32) -> Camera {
        Camera {
            fx: focal_px,
            fy: focal_px,
            cx: 0.5 * (width as f32 - 1.0),
            cy: 0.5 * (height as f32 - 1.0),
        }
    }

    /// The same camera for an image resampled by `sx` horizontally and `sy` vertically (a
    /// target of another size, or a supersampled one): pixel centres stay pixel centres.
    pub fn scaled(&self, sx: f32, sy: f32) -> Camera {
        Camera::new(
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
        )
    }

    /// Horizontal field of view in degrees for a frame `width` pixels wide.
    pub fn hfov_deg(&self, width: u32) -> f32 {
        (2.0 * (0.5 * width as f32 / self.fx).atan()).to_degrees()
    }

    /// The 3 x 3 intrinsic matrix A (column-major, as glam stores it).
    pub fn matrix(&self) -> glam::Mat3 {
        glam::Mat3::from_cols(
            Vec3::new(self.fx, 0.0, 0.0),
            Vec3::new(0.0, self.fy, 0.0),
            Vec3::new(self.cx, self.cy, 1.0),
        )
    }

    /// Pixel of a camera-frame point (cm or any unit: only ratios matter). Not finite for
    /// `p.z == 0`; a point behind the camera (`p.z < 0`) projects mirrored, so check
    /// `p.z > 0` where that matters.
    pub fn project(&self, p: Vec3) -> Vec2 {
        Vec2::new(self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy)
    }

    /// [`Camera::project`] in f64, for the fit.
    pub fn project_d(&self, p: DVec3) -> DVec2 {
        let (fx, fy, cx, cy) = self.f64s();
        DVec2::new(fx * p.x / p.z + cx, fy * p.y / p.z + cy)
    }

    /// The projection and its 2 x 3 derivative with respect to the point:
    /// `∂u/∂p = (fx/z, 0, −fx·x/z²)`, `∂v/∂p = (0, fy/z, −fy·y/z²)`, returned as the rows
    /// `(∂u/∂p, ∂v/∂p)`.
    pub fn project_with_jacobian_d(&self, p: DVec3) -> (DVec2, [DVec3; 2]) {
        let (fx, fy, cx, cy) = self.f64s();
        let iz = 1.0 / p.z;
        let xn = p.x * iz;
        let yn = p.y * iz;
        let uv = DVec2::new(fx * xn + cx, fy * yn + cy);
        let du = DVec3::new(fx * iz, 0.0, -fx * xn * iz);
        let dv = DVec3::new(0.0, fy * iz, -fy * yn * iz);
        (uv, [du, dv])
    }

    /// The camera-frame point at depth `z` that projects to `pixel` (the inverse of
    /// [`Camera::project`] along a ray).
    pub fn unproject(&self, pixel: Vec2, z: f32) -> Vec3 {
        Vec3::new(
            (pixel.x - self.cx) / self.fx * z,
            (pixel.y - self.cy) / self.fy * z,
            z,
        )
    }

    /// A clip-space projection matrix for a GPU renderer that draws a `width` x `height`
    /// target (wgpu/D3D/Metal conventions: NDC x right, y up, depth 0 at `near`, 1 at `far`).
    /// It takes camera-frame points (x right, y down, z forward) as they are, so that the pixel
    /// the rasteriser puts a point on is the pixel [`Camera::project`] gives, and larger z is
    /// farther.
    pub fn clip_from_camera(&self, width: u32, height: u32, near: f32, far: f32) -> Mat4 {
        let (w, h) = (width as f32, height as f32);
        // Pixel-centre u ∈ [−0.5, w − 0.5] maps to NDC x ∈ [−1, 1]; v likewise with y flipped.
        let sx = 2.0 * self.fx / w;
        let ox = 2.0 * (self.cx + 0.5) / w - 1.0;
        let sy = -2.0 * self.fy / h;
        let oy = 1.0 - 2.0 * (self.cy + 0.5) / h;
        // Depth: z_ndc = (a·z + b) / z with 0 at near and 1 at far.
        let a = far / (far - near);
        let b = -far * near / (far - near);
        Mat4::from_cols(
            Vec4::new(sx, 0.0, 0.0, 0.0),
            Vec4::new(0.0, sy, 0.0, 0.0),
            Vec4::new(ox, oy, a, 1.0),
            Vec4::new(0.0, 0.0, b, 0.0),
        )
    }

    fn f64s(&self) -> (f64, f64, f64, f64) {
        (
            self.fx as f64,
            self.fy as f64,
            self.cx as f64,
            self.cy as f64,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_camera_has_a_60_degree_horizontal_field_of_view() {
        let c = Camera::from_frame_size(360, 288);
        assert!((c.hfov_deg(360) - 60.0).abs() < 1e-4);
        assert!((c.fx - 311.769).abs() < 1e-2);
        assert_eq!((c.cx, c.cy), (179.5, 143.5));
        // The optical axis hits the principal point.
        assert_eq!(
            c.project(Vec3::new(0.0, 0.0, 50.0)),
            Vec2::new(179.5, 143.5)
        );
    }

    #[test]
    fn projection_jacobian_matches_finite_differences() {
        let c = Camera::new(400.0, 380.0, 160.0, 120.0);
        let p = DVec3::new(3.0, -2.0, 45.0);
        let (uv, [du, dv]) = c.project_with_jacobian_d(p);
        assert!((uv - c.project_d(p)).length() < 1e-12);
        let h = 1e-6;
        for (axis, e) in [DVec3::X, DVec3::Y, DVec3::Z].into_iter().enumerate() {
            let fd = (c.project_d(p + e * h) - c.project_d(p - e * h)) / (2.0 * h);
            assert!((fd.x - du[axis]).abs() < 1e-6, "du/d{axis}");
            assert!((fd.y - dv[axis]).abs() < 1e-6, "dv/d{axis}");
        }
    }

    #[test]
    fn unproject_inverts_project() {
        let c = Camera::from_frame_size(640, 480);
        let p = Vec3::new(-4.0, 6.0, 60.0);
        let q = c.unproject(c.project(p), p.z);
        assert!((p - q).length() < 1e-4);
    }

    #[test]
    fn clip_matrix_lands_on_the_projected_pixel() {
        let (w, h) = (360, 288);
        let c = Camera::new(300.0, 310.0, 170.0, 150.0);
        let (near, far) = (1.0, 200.0);
        let m = c.clip_from_camera(w, h, near, far);
        for p in [Vec3::new(3.0, -2.0, 40.0), Vec3::new(-7.0, 5.0, 90.0)] {
            let clip = m * p.extend(1.0);
            let ndc = clip.truncate() / clip.w;
            let pixel = Vec2::new(
                (ndc.x + 1.0) * 0.5 * w as f32 - 0.5,
                (1.0 - ndc.y) * 0.5 * h as f32 - 0.5,
            );
            assert!(
                (pixel - c.project(p)).length() < 1e-3,
                "{pixel} vs {}",
                c.project(p)
            );
            assert!(ndc.z > 0.0 && ndc.z < 1.0);
        }
        let at = |z: f32| {
            let c = m * Vec4::new(0.0, 0.0, z, 1.0);
            c.z / c.w
        };
        assert!(at(near).abs() < 1e-6 && (at(far) - 1.0).abs() < 1e-5);
    }
}
