//! A virtual camera that orbits a point, independent of the recovered head pose: for looking at
//! the 3D face from any side. Plain math shared by the GPU renderer and any CPU renderer.
//!
//! World axes are the face model's (camera style: x right, y down, z away from the video
//! camera, cm), so a face in model space looks toward −z. At yaw 0 and pitch 0 the orbit camera
//! sits on the −z side of the target and sees the face frontally, as the video camera would.
//! Positive yaw moves the camera toward +x (the face's left, the viewer's right) around the
//! vertical axis, so the face turns to show its left cheek; positive pitch moves it up (−y).

use crate::camera::Camera;
use glam::{Mat4, Vec3, Vec4};

/// An orbit camera: angles in degrees, distance in cm.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Orbit {
    pub yaw_deg: f32,
    pub pitch_deg: f32,
    /// From the target to the camera, cm.
    pub distance_cm: f32,
    /// Vertical field of view, degrees.
    pub fov_y_deg: f32,
    /// The point the camera looks at and orbits about (cm).
    pub target: Vec3,
}

impl Orbit {
    /// A camera at `yaw`, `pitch` that frames a sphere (`centre`, `radius`) with a margin.
    pub fn framing(centre: Vec3, radius: f32, yaw_deg: f32, pitch_deg: f32) -> Orbit {
        let fov_y_deg = 30.0f32;
        let distance_cm = 1.15 * radius / (0.5 * fov_y_deg).to_radians().sin();
        Orbit {
            yaw_deg,
            pitch_deg,
            distance_cm,
            fov_y_deg,
            target: centre,
        }
    }

    /// Where the camera is, world frame.
    pub fn eye(&self) -> Vec3 {
        let (sy, cy) = self.yaw_deg.to_radians().sin_cos();
        let (sp, cp) = self.pitch_deg.to_radians().sin_cos();
        self.target + self.distance_cm * Vec3::new(cp * sy, -sp, -cp * cy)
    }

    /// World → camera frame (x right, y down, z forward, as [`Camera`] expects), a rigid motion.
    pub fn camera_from_world(&self) -> Mat4 {
        let eye = self.eye();
        let forward = (self.target - eye).normalize();
        // Image "down" follows world +y; right = down × forward keeps the frame right-handed.
        let mut right = Vec3::Y.cross(forward);
        if right.length_squared() < 1e-8 {
            right = Vec3::X;
        }
        let right = right.normalize();
        let down = forward.cross(right);
        let rot = Mat4::from_cols(
            Vec4::new(right.x, down.x, forward.x, 0.0),
            Vec4::new(right.y, down.y, forward.y, 0.0),
            Vec4::new(right.z, down.z, forward.z, 0.0),
            Vec4::W,
        );
        rot * Mat4::from_translation(-eye)
    }

    /// Pinhole intrinsics with this field of view for a `width` x `height` image.
    pub fn intrinsics(&self, width: u32, height: u32) -> Camera {
        let f = 0.5 * height as f32 / (0.5 * self.fov_y_deg).to_radians().tan();
        Camera::with_focal(f, width, height)
    }

    /// Near and far planes that enclose a sphere of `radius` about the target.
    pub fn depth_range(&self, radius: f32) -> (f32, f32) {
        let near = (self.distance_cm - 2.0 * radius).max(0.05 * self.distance_cm);
        (near, self.distance_cm + 2.0 * radius)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frontal_orbit_sees_the_target_at_the_image_centre_and_x_to_the_right() {
        let o = Orbit::framing(Vec3::new(1.0, 2.0, 3.0), 10.0, 0.0, 0.0);
        let m = o.camera_from_world();
        let c = m.transform_point3(o.target);
        assert!(c.truncate().length() < 1e-4 && (c.z - o.distance_cm).abs() < 1e-3);
        let x = m.transform_point3(o.target + Vec3::X);
        assert!(x.x > 0.99 && x.y.abs() < 1e-4);
        let y = m.transform_point3(o.target + Vec3::Y);
        assert!(y.y > 0.99);
    }

    #[test]
    fn positive_yaw_moves_the_camera_toward_plus_x() {
        let o = Orbit::framing(Vec3::ZERO, 10.0, 30.0, 0.0);
        assert!(o.eye().x > 0.0 && o.eye().z < 0.0);
        let up = Orbit::framing(Vec3::ZERO, 10.0, 0.0, 20.0);
        assert!(up.eye().y < 0.0);
    }
}
