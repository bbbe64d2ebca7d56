//! Inputs and outputs: video decoding and the MP4/Y4M writers ([`video`]), landmark tracks as
//! CSV ([`track_csv`]), recordings of a live camera ([`record`]), and the versioned binary model files ([`binio`]). The `.pts` landmark
//! files are read and written by [`crate::shape`].

pub mod binio;
pub mod record;
pub mod track_csv;
pub mod video;
