//! facetrace: recover a 3D face from monocular video, after Sun & Yao (2009).
//!
//! The headless core, one module per stage of the method. It depends on no GUI or GPU crate.

/// The desktop app (issue 7): eframe/egui on wgpu.
#[cfg(feature = "gui")]
pub mod app;
pub mod asm;
pub mod binio;
pub mod camera;
pub mod chart;
pub mod detect;
pub mod error;
pub mod face3d;
pub mod fit;
pub mod gray;
pub mod ict;
pub mod meanface;
pub mod mesh;
pub mod metrics;
pub mod nrsfm;
pub mod orbit;
pub mod overlay;
pub mod pipeline;
pub mod pose;
// The wgpu renderer of the 3D face (feature `gui`).
#[cfg(feature = "gui")]
pub mod render;
pub mod sampling;
pub mod shape;
pub mod synth;
pub mod track;
pub mod track_csv;
pub mod video;

pub use error::{Error, Result};
