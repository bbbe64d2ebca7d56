//! The metrics of DESIGN.md §3, under the names used everywhere: NME, RMS reprojection, e3D,
//! pose error, jitter.

mod shape3d;
pub use shape3d::*;
