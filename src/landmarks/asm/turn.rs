//! Training faces turned in 3D (the "face profiling" behind 300W-LP): an annotated photo is
//! fitted with the 3D model, its face is meshed and textured from the photo, turned about the
//! head's vertical axis to a larger yaw, and drawn again over the photo's surroundings, warped to
//! follow the face's new outline. The landmarks are re-projected with 300-W's convention for the
//! contour: a jaw point the turn hides slides onto the face's silhouette.
//!
//! 300-W has few faces turned past 30°, and a cascade learns the shapes it is shown. The turned
//! faces are real faces (their texture, lighting and surroundings are the photo's); only what the
//! turn brings into view that the photo did not show is stretched from the nearest part it did.
//!
//! Per face ([`turn`]):
//! 1. Fit pose and the first [`TurnOptions::k`] basis coefficients to the annotation (the
//!    contour read as a silhouette, [`ContourRule::Silhouette`]), with the default camera; move
//!    each fitted point across the view onto its annotated one, so that the 3D landmarks project
//!    exactly onto the annotation.
//! 2. Mesh the fitted 3D landmarks ([`mesh::build`], eyes and lips closed so the photo's eyes
//!    and mouth are drawn), texture coordinates from the annotation.
//! 3. Turn the yaw angle by the difference to the target and draw the mesh with the CPU
//!    rasteriser, unlit (the photo's own shading is kept).
//! 4. The landmarks: the turned 3D landmarks projected, except a contour point (jaw, or a
//!    forehead vertex for the outline) that the face itself now hides: it moves outward across
//!    the face, horizontally in the face's frame, to where the drawn face ends.
//! 5. Around the face, every pixel takes the photo's pixel moved back by the outline's
//!    displacement near it (inverse-distance weighted over the outline points, fading to none a
//!    face's size away), so hair, ears and background follow the face without a seam.

use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::eval::synth::raster::{Canvas, Light, Material};
use crate::face3d::{FaceModel3d, Shape3};
use crate::fit::{self, ContourRule, FitOptions};
use crate::pictures::mesh::{self, MeshOptions, N_COARSE};
use crate::pictures::sampling::bilinear;
use crate::pose::Pose;
use crate::shape::{Shape, N_POINTS};
use glam::{Vec2, Vec3};
use image::RgbImage;

/// How faces are turned.
#[derive(Clone, Debug, PartialEq)]
pub struct TurnOptions {
    /// Basis coefficients fitted to each annotation.
    pub k: usize,
    /// Prior weight of that fit, px² (keeps a 300-W contour from bending the face).
    pub lambda: f32,
    /// Largest turn away from the photo's own yaw, degrees: beyond it too much of what comes
    /// into view was never seen.
    pub max_turn_deg: f32,
    /// Samples per pixel along each axis when drawing.
    pub supersample: u32,
}

impl Default for TurnOptions {
    fn default() -> Self {
        TurnOptions {
            k: 10,
            lambda: 200.0,
            max_turn_deg: 40.0,
            supersample: 2,
        }
    }
}

/// A turned face: the picture, its landmarks, and the yaws before and after.
#[derive(Clone, Debug)]
pub struct TurnedFace {
    pub image: RgbImage,
    pub shape: Shape,
    /// The contour points the turn hid, moved onto the silhouette.
    pub slid: [bool; N_POINTS],
    /// The photo's yaw as fitted, and the yaw it was turned to (degrees).
    pub from_yaw_deg: f32,
    pub yaw_deg: f32,
}

/// An annotated photo's 3D fit (step 1), made once and turned to as many yaws as wanted.
#[derive(Clone, Debug)]
pub struct FittedPhoto {
    pose: Pose,
    /// The 3D landmarks (model space) that project exactly onto the annotation.
    shape3: Shape3,
    camera: Camera,
    size: (u32, u32),
}

impl FittedPhoto {
    /// The photo's yaw (degrees) as the fit reads it.
    pub fn yaw_deg(&self) -> f32 {
        self.pose.angles_deg[1]
    }
}

/// Fits the 3D model to the annotation `shape` of a photo of `size` (step 1).
///
/// Errors: [`Error::Invalid`] for an empty photo; the fit's errors (a degenerate annotation).
pub fn fit_photo(
    model: &FaceModel3d,
    size: (u32, u32),
    shape: &Shape,
    opts: &TurnOptions,
) -> Result<FittedPhoto> {
    let (w, h) = size;
    if w == 0 || h == 0 {
        return Err(Error::Invalid("turn: empty image".into()));
    }
    let camera = Camera::from_frame_size(w, h);
    let fit_opts = FitOptions {
        lambda: opts.lambda,
        contour: ContourRule::Silhouette,
        ..FitOptions::default()
    };
    let k = opts.k.min(model.num_bases());
    let f = fit::pose_and_coeffs(model, &camera, shape, k, &fit_opts, None)?;
    // Each fitted point moved across the view, at its depth, onto the annotated one: the turned
    // landmarks keep the annotation's detail instead of the fit's residual (px).
    let r = f.pose.rotation();
    let t = f.pose.translation_cm;
    let shape3 = std::array::from_fn(|i| {
        let z = (r * f.landmarks3d[i] + t).z;
        r.transpose() * (camera.unproject(shape[i], z) - t)
    });
    Ok(FittedPhoto {
        pose: f.pose,
        shape3,
        camera,
        size,
    })
}

/// Turns the face of `image` (annotated by `shape`, fitted as `fitted`) to yaw `yaw_deg`
/// (signed, as [`Pose::angles_deg`] reads it). None when that is more than
/// [`TurnOptions::max_turn_deg`] from the photo's own yaw.
///
/// Errors: [`Error::Invalid`] for an image of another size than the fitted photo's; the mesh's
/// errors; [`Error::Numeric`] for a turned landmark that is not finite.
pub fn turn(
    fitted: &FittedPhoto,
    image: &RgbImage,
    shape: &Shape,
    yaw_deg: f32,
    opts: &TurnOptions,
) -> Result<Option<TurnedFace>> {
    let (w, h) = image.dimensions();
    if (w, h) != fitted.size {
        return Err(Error::Invalid(format!(
            "turn: the image is {w} x {h}, the fitted photo {} x {}",
            fitted.size.0, fitted.size.1
        )));
    }
    let FittedPhoto {
        pose,
        shape3,
        camera,
        ..
    } = fitted;
    let from_yaw_deg = fitted.yaw_deg();
    let turn_deg = (yaw_deg - from_yaw_deg).abs();
    if turn_deg.is_nan() || turn_deg > opts.max_turn_deg {
        return Ok(None);
    }
    let mesh_opts = MeshOptions {
        closed_eyes: true,
        closed_lips: true,
        ..MeshOptions::default()
    };
    let m = mesh::build(shape3, shape, (w, h), &mesh_opts)?;
    let [pitch, _, roll] = pose.angles_deg;
    let turned = Pose {
        angles_deg: [pitch, yaw_deg, roll],
        translation_cm: pose.translation_cm,
    };
    let r = turned.rotation();
    let positions: Vec<Vec3> = m.positions.iter().map(|&p| turned.apply(p)).collect();
    let normals: Vec<Vec3> = m.normals.iter().map(|&n| r * n).collect();
    let mut canvas = Canvas::new(w, h, camera, opts.supersample);
    let unlit = Light {
        ambient: 1.0,
        diffuse: 0.0,
        ..Light::default()
    };
    canvas.draw(
        &positions,
        &normals,
        &m.uvs,
        &m.triangles,
        Material::Texture(image),
        &unlit,
    );

    // The landmarks and the outline (jaw, then the forehead row), where the turned face shows
    // them; a face's x axis in the image says which way "outward" is.
    let mid_x = (27..=30).map(|i| shape3[i].x).sum::<f32>() / 4.0;
    let visible_at = |i: usize| {
        let p = m.positions[i];
        let q = positions[i];
        let px = camera.project(q);
        let side = if p.x < mid_x { -1.0 } else { 1.0 };
        let outward = camera.project(turned.apply(p + side * Vec3::X)) - px;
        silhouette(&canvas, px, q.z, outward.normalize_or_zero())
    };
    let mut new_shape = Shape(std::array::from_fn(|i| camera.project(positions[i])));
    let mut slid = [false; N_POINTS];
    for i in 0..=16 {
        let shown = visible_at(i);
        slid[i] = shown != new_shape[i];
        new_shape.0[i] = shown;
    }
    if !new_shape.is_finite() {
        return Err(Error::Numeric {
            stage: "turn",
            msg: "a turned landmark is not finite".into(),
        });
    }
    let old_outline = mesh::coarse_pixels(shape, mesh_opts.forehead);
    let outline: Vec<usize> = (0..=16).chain(N_POINTS..N_COARSE).collect();
    let moves: Vec<(Vec2, Vec2)> = outline
        .iter()
        .map(|&i| {
            let new = if i < N_POINTS {
                new_shape[i]
            } else {
                visible_at(i)
            };
            (new, new - old_outline[i])
        })
        .collect();
    let background = warped_surroundings(image, &moves, 1.5 * shape.rms_radius());
    Ok(Some(TurnedFace {
        image: canvas.finish(&background),
        shape: new_shape,
        slid,
        from_yaw_deg,
        yaw_deg,
    }))
}

/// Where a point drawn at `px` (depth `z`) shows: itself when the drawn face there is not in
/// front of it, else the first pixel along `outward` past which nothing of the face is drawn.
fn silhouette(canvas: &Canvas, px: Vec2, z: f32, outward: Vec2) -> Vec2 {
    // A point lies on the surface it is drawn with: only a nearer one by more than this hides it.
    const HIDDEN_BY_CM: f32 = 0.3;
    if outward == Vec2::ZERO || canvas.depth_at(px).is_none_or(|d| d > z - HIDDEN_BY_CM) {
        return px;
    }
    let mut p = px;
    for _ in 0..2000 {
        let next = p + 0.5 * outward;
        if canvas.depth_at(next).is_none() {
            return next;
        }
        p = next;
    }
    p
}

/// The photo around the face moved with its outline: `moves` are (new position, displacement)
/// of the outline points; a pixel at q shows the photo at q − D(q), D the inverse-square-distance
/// weighted mean of the displacements, faded by exp(−(d/`reach`)²) with d the distance to the
/// nearest outline point.
fn warped_surroundings(image: &RgbImage, moves: &[(Vec2, Vec2)], reach: f32) -> RgbImage {
    let (w, h) = image.dimensions();
    let max = Vec2::new(w as f32 - 1.0, h as f32 - 1.0);
    let mut out = RgbImage::new(w, h);
    for (x, y, px) in out.enumerate_pixels_mut() {
        let q = Vec2::new(x as f32, y as f32);
        let (mut sum, mut weight, mut nearest) = (Vec2::ZERO, 0.0f32, f32::INFINITY);
        for &(at, d) in moves {
            let r2 = (q - at).length_squared();
            let wgt = 1.0 / (r2 * r2 + 1.0);
            sum += wgt * d;
            weight += wgt;
            nearest = nearest.min(r2);
        }
        let fade = (-nearest / (reach * reach)).exp();
        let from = (q - fade * sum / weight).clamp(Vec2::ZERO, max);
        let c = bilinear(image, from).unwrap_or([0.0; 3]);
        px.0 = c.map(|v| (v + 0.5) as u8);
    }
    out
}
