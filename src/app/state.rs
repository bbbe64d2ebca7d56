//! The settings that persist between runs (eframe storage). What is known of a clip lives in
//! [`super::clip`].

use std::path::PathBuf;

/// How the 3D face is coloured (the renderer's modes; the basis index comes from the inspector).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Mode3d {
    Textured,
    Shaded,
    Wire,
    Basis,
}

/// Everything that persists between runs (eframe storage).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct Settings {
    pub show_points: bool,
    pub show_contours: bool,
    pub show_box: bool,
    pub show_raw: bool,
    /// The true landmarks of a synthetic clip.
    pub show_truth: bool,
    pub k: usize,
    pub basis: usize,
    pub mode: Mode3d,
    /// The texture the textured face wears.
    pub texture: crate::pictures::texture::TextureChoice,
    pub wireframe: bool,
    pub landmarks3d: bool,
    pub camera_view: bool,
    pub yaw_deg: f32,
    pub pitch_deg: f32,
    pub zoom: f32,
    /// Videos opened, newest first (at most [`RECENT_FILES`]).
    pub recent_files: Vec<PathBuf>,
}

/// How many recent files the settings keep.
pub const RECENT_FILES: usize = 8;

impl Settings {
    /// Puts `path` first in the recent files.
    pub fn remember(&mut self, path: &std::path::Path) {
        self.recent_files.retain(|p| p != path);
        self.recent_files.insert(0, path.to_path_buf());
        self.recent_files.truncate(RECENT_FILES);
    }
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            show_points: true,
            show_contours: true,
            show_box: true,
            show_raw: false,
            show_truth: true,
            k: 10,
            basis: 0,
            mode: Mode3d::Textured,
            texture: Default::default(),
            wireframe: false,
            landmarks3d: false,
            camera_view: false,
            yaw_deg: 25.0,
            pitch_deg: 5.0,
            zoom: 1.0,
            recent_files: Vec::new(),
        }
    }
}

/// The eframe storage key of [`Settings`].
pub const SETTINGS_KEY: &str = "facetrace.settings";
