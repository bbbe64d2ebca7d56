//! facetrace: recover a 3D face from monocular video, after Sun & Yao (2009).
//!
//! The headless core, one module per stage of the method. It depends on no GUI or GPU crate.

pub mod error;
pub mod face3d;
pub mod metrics;
pub mod shape;

pub use error::{Error, Result};
