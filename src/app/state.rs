//! The one source of truth for a clip: every tracked frame's [`FrameResult`] with its image and
//! the RMS of the extra k curves, filled by the worker thread and read by every panel; plus the
//! settings that persist between runs.

use crate::pipeline::FrameResult;
use image::RgbImage;
use std::path::PathBuf;
use std::sync::{Arc, Mutex, MutexGuard};

/// One tracked frame.
#[derive(Clone, Debug)]
pub struct Entry {
    pub result: FrameResult,
    pub image: Arc<RgbImage>,
    /// RMS reprojection error (px) of the fit with each of [`ClipCache::curve_ks`] bases; None
    /// where that fit failed or there was no face.
    pub curve_rms: Vec<Option<f32>>,
}

/// What is known about the clip being tracked.
#[derive(Debug, Default)]
pub struct ClipCache {
    /// A name to show: the file name, or "demo clip".
    pub name: String,
    pub fps: f64,
    pub size: (u32, u32),
    /// Frame count when the container says so.
    pub total: Option<usize>,
    /// Frames in order, 0.. (the worker tracks sequentially).
    pub frames: Vec<Entry>,
    /// The basis counts of the RMS curves (the pipeline's own k among them).
    pub curve_ks: Vec<usize>,
    /// The pipeline's basis count.
    pub k: usize,
    /// The worker has stopped (end of clip, error, cancel or memory cap).
    pub done: bool,
    /// Why the worker stopped early (open or decode error), if it did.
    pub error: Option<String>,
    /// Time the worker spent per frame (tracking + fits), ms.
    pub worker_ms: Vec<f32>,
}

impl ClipCache {
    /// Frames with a face found.
    pub fn tracked(&self) -> usize {
        self.frames
            .iter()
            .filter(|e| e.result.track.shape.is_some())
            .count()
    }

    /// Progress in 0..=1 when the frame count is known.
    pub fn progress(&self) -> Option<f32> {
        self.total
            .filter(|&t| t > 0)
            .map(|t| (self.frames.len() as f32 / t as f32).min(1.0))
    }
}

/// The cache shared between the worker (writer) and the UI (reader).
#[derive(Clone, Debug, Default)]
pub struct Shared(Arc<Mutex<ClipCache>>);

impl Shared {
    pub fn lock(&self) -> MutexGuard<'_, ClipCache> {
        // A worker that panicked leaves the frames it pushed; keep showing them.
        self.0.lock().unwrap_or_else(|e| e.into_inner())
    }
}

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
    pub k: usize,
    pub basis: usize,
    pub mode: Mode3d,
    pub wireframe: bool,
    pub landmarks3d: bool,
    pub camera_view: bool,
    pub yaw_deg: f32,
    pub pitch_deg: f32,
    pub zoom: f32,
    pub last_file: Option<PathBuf>,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            show_points: true,
            show_contours: true,
            show_box: true,
            show_raw: false,
            k: 10,
            basis: 0,
            mode: Mode3d::Textured,
            wireframe: false,
            landmarks3d: false,
            camera_view: false,
            yaw_deg: 25.0,
            pitch_deg: 5.0,
            zoom: 1.0,
            last_file: None,
        }
    }
}

/// The eframe storage key of [`Settings`].
pub const SETTINGS_KEY: &str = "facetrace.settings";
