//! Inputs and outputs: video decoding and the MP4/Y4M writers ([`video`]), landmark tracks as
//! CSV ([`track_csv`]), and the versioned binary model files ([`binio`]). The `.pts` landmark
//! files are read and written by [`crate::shape`].

pub mod binio;
pub mod track_csv;
pub mod video;
