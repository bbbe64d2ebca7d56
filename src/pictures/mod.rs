//! Pictures of the results: the face mesh and its exports ([`mesh`]), the wgpu renderer
//! ([`render`], feature `gui`), landmark overlays ([`overlay`]), the evaluation charts
//! ([`chart`]), the shared triangle sampling ([`sampling`]) and the orbit camera ([`orbit`]).

pub mod chart;
pub mod mesh;
pub mod orbit;
pub mod overlay;
#[cfg(feature = "gui")]
pub mod render;
pub mod sampling;
