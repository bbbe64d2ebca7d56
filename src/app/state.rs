//! The one source of truth for a clip: every tracked frame's [`FrameResult`] with its image and
//! the RMS of the extra k curves, filled by the worker thread and read by every panel; plus the
//! settings that persist between runs.

use crate::pipeline::FrameResult;
use crate::synth::score::FrameError;
use crate::synth::FrameTruth;
use image::RgbImage;
use std::collections::BTreeSet;
use std::path::PathBuf;
use std::sync::{Arc, Mutex, MutexGuard};

/// One tracked frame.
#[derive(Clone, Debug)]
pub struct Entry {
    pub result: FrameResult,
    /// The decoded frame, while it is in the image budget ([`ClipCache::store_image`]); the
    /// worker's loader decodes it again when it is wanted.
    pub image: Option<Arc<RgbImage>>,
    /// Frame width and height in pixels.
    pub size: (u32, u32),
    /// RMS reprojection error (px) of the fit with each of [`ClipCache::curve_ks`] bases; None
    /// where that fit failed or there was no face.
    pub curve_rms: Vec<Option<f32>>,
    /// The exact answer and the errors against it, for a synthetic clip.
    pub truth: Option<(FrameTruth, FrameError)>,
}

/// What is known about the clip being tracked.
#[derive(Debug)]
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
    /// At most this many bytes of decoded frames are kept.
    pub image_budget_bytes: usize,
    /// Bytes of decoded frames kept now.
    pub image_bytes: usize,
    /// Frames whose image is kept.
    with_image: BTreeSet<usize>,
    /// The frame the UI shows: images far from it go first.
    pub playhead: usize,
}

/// The default image budget of a clip: 512 MiB, about a thousand 480 x 360 frames.
pub const IMAGE_BUDGET_BYTES: usize = 512 << 20;

impl Default for ClipCache {
    fn default() -> Self {
        ClipCache {
            name: String::new(),
            fps: 0.0,
            size: (0, 0),
            total: None,
            frames: Vec::new(),
            curve_ks: Vec::new(),
            k: 0,
            done: false,
            error: None,
            worker_ms: Vec::new(),
            image_budget_bytes: IMAGE_BUDGET_BYTES,
            image_bytes: 0,
            with_image: BTreeSet::new(),
            playhead: 0,
        }
    }
}

impl ClipCache {
    /// Frames with a face found.
    pub fn tracked(&self) -> usize {
        self.frames
            .iter()
            .filter(|e| e.result.track.shape.is_some())
            .count()
    }

    /// Keeps `image` as frame `index`'s, then drops the images farthest from the playhead
    /// until the kept ones fit the budget (the newest one always stays).
    pub fn store_image(&mut self, index: usize, image: Arc<RgbImage>) {
        let Some(entry) = self.frames.get_mut(index) else {
            return;
        };
        if entry.image.is_none() {
            self.image_bytes += image.as_raw().len();
            self.with_image.insert(index);
        }
        entry.image = Some(image);
        while self.image_bytes > self.image_budget_bytes {
            let ends = [self.with_image.first(), self.with_image.last()];
            let Some(far) = ends
                .into_iter()
                .flatten()
                .copied()
                .filter(|&i| i != index)
                .max_by_key(|&i| self.playhead.abs_diff(i))
            else {
                break;
            };
            self.with_image.remove(&far);
            if let Some(img) = self.frames[far].image.take() {
                self.image_bytes -= img.as_raw().len();
            }
        }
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
    /// The true landmarks of a synthetic clip.
    pub show_truth: bool,
    pub k: usize,
    pub basis: usize,
    pub mode: Mode3d,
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
