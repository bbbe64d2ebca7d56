//! facetrace: recover a 3D face from monocular video, after Sun & Yao (2009), "A real-time
//! method for recovering 3D faces from monocular video". The headless core; it depends on no
//! GUI or GPU crate (the app and the renderer are behind the default feature `gui`).
//!
//! # The map
//! The method, in three stages, and the driver that runs them on a video:
//! - [`landmarks`] — stage 1 (§1.1): an Active Shape Model tracks 68 landmarks per frame.
//! - [`bases`] — stage 2 (§1.2): non-rigid structure from motion turns 2D tracks into a 3D mean
//!   face S₀ and deformation bases S₁..S_m (the paper's factorisation and a robust one).
//! - [`fit`] — stage 3 (§1.3): per frame, Levenberg–Marquardt recovers the head pose and the
//!   basis coefficients p₁..p_k.
//! - [`pipeline`] — decode, track and fit, one [`pipeline::FrameResult`] per frame.
//!
//! The shared types: [`shape`] (a 68-point 2D shape, `.pts` files), [`gray`] (grey images),
//! [`camera`] (the pinhole camera), [`pose`] (rotations, one angle convention), [`face3d`] (the
//! 3D model S₀ + Σ pᵢSᵢ) and [`error`]. Around them: [`io`] (video, track CSV, model files),
//! [`pictures`] (mesh, renderer, overlays, charts) and [`eval`] (metrics, synthetic truth,
//! ICT). [`app`] is the desktop app.
//!
//! # The API in one page
//! ```no_run
//! use facetrace::{bases, face3d, fit, io::video, pipeline};
//! # fn main() -> facetrace::Result<()> {
//! // Open a video and track it, fitting each frame with the shipped model and 10 bases.
//! let mut source = video::open("clip.mp4")?;
//! let mut run = pipeline::Pipeline::with_fit(face3d::default_model(), 10);
//! let mut shapes = Vec::new();
//! pipeline::run(source.as_mut(), &mut run, None, &mut |item| {
//!     // A frame that could not be decoded keeps its place, with no shape.
//!     shapes.push(match item {
//!         pipeline::Item::Frame(_, r) => r.track.shape,
//!         pipeline::Item::Damaged { .. } => None,
//!     });
//!     true
//! })?;
//! // Build the clip's own bases from its track (robust NRSfM, 20 bases, corrected for
//! // perspective with the clip's camera), then fit every frame with them.
//! let camera = facetrace::camera::Camera::from_frame_size(source.size().0, source.size().1);
//! let own = bases::Recipe::default().model(&shapes, 20, "clip.mp4's track", Some(camera))?;
//! let fits = fit::sequence(&own, &camera, &shapes, 20, &Default::default())?;
//! // Export one frame's face as a mesh.
//! if let (Some(f), Some(s)) = (&fits.frames[0], &shapes[0]) {
//!     let frame = source.frame_at(0)?;
//!     let mesh = facetrace::pictures::mesh::build(&f.landmarks3d, s, frame.rgb.dimensions(), &Default::default())?;
//!     facetrace::pictures::mesh::write_obj(std::path::Path::new("out"), "face", &mesh, &frame.rgb, "")?;
//! }
//! # Ok(())
//! # }
//! ```

#[cfg(feature = "gui")]
pub mod app;
pub mod bases;
pub mod camera;
pub mod error;
pub mod eval;
pub mod face3d;
pub mod fit;
pub mod gray;
pub mod io;
pub mod landmarks;
pub mod pictures;
pub mod pipeline;
pub mod pose;
pub mod shape;

pub use error::{Error, Result};
