//! Pictures of the results: the face mesh and its exports ([`mesh`]), the wgpu renderer
//! ([`render`], feature `gui`), landmark overlays ([`overlay`]), the evaluation charts
//! ([`chart`]), the shared triangle sampling ([`sampling`]), the orbit camera ([`orbit`]) and
//! the clip's gathered texture with the expression ratio image ([`texture`]).

pub mod chart;
pub mod mesh;
pub mod orbit;
pub mod overlay;
#[cfg(feature = "gui")]
pub mod render;
pub mod sampling;
pub mod texture;
