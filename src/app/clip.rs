//! What the app knows of a clip, owned by the UI thread (no lock): every tracked frame, the fits
//! of each 3D model the clip was fitted with (each [`FitSet`] holds its model and k; the clip
//! holds its camera), the texture gathered over it, and a window of decoded images around the
//! playhead. Background tasks
//! send what they make; [`Clip`] takes it in at the start of a UI frame.

use super::frames::{FrameImage, ImageCache};
use super::worker::Input;
use crate::camera::Camera;
use crate::eval::synth::FrameTruth;
use crate::face3d::FaceModel3d;
use crate::landmarks::track::TrackedFrame;
use crate::pictures::texture::TextureImages;
use crate::pipeline::{FitOutcome, FrameResult, Times};
use crate::shape::Shape;
use std::path::PathBuf;
use std::sync::Arc;

/// One tracked frame (its fits are in each [`FitSet`]).
#[derive(Clone, Debug)]
pub struct FrameRecord {
    pub index: usize,
    pub timestamp_s: f64,
    pub track: TrackedFrame,
    pub times: Times,
    /// The exact answer, for a synthetic clip.
    pub truth: Option<FrameTruth>,
    /// Why the frame could not be decoded, when it could not (it has no shape and no fit).
    pub damage: Option<String>,
}

/// Where a 3D model came from: what the model selector offers.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ModelSource {
    /// This clip's own bases: robust NRSfM of its track, corrected for perspective with its
    /// camera (the paper's pipeline, §1.2, in the form that holds on real tracks).
    OwnRobust,
    /// The paper's own NRSfM (§1.2: rank-3(m+1) SVD, corrective G completed rotations first)
    /// of this clip's track.
    OwnPaper,
    /// The model shipped in `assets/` (NRSfM of 300-W faces).
    Shipped,
    /// A face3d model file.
    File(PathBuf),
    /// Bases built in the teaching views (their description).
    Teaching(String),
}

impl ModelSource {
    pub fn label(&self) -> String {
        match self {
            ModelSource::OwnRobust => "this clip's bases (robust NRSfM)".into(),
            ModelSource::OwnPaper => "the paper's NRSfM on this clip".into(),
            ModelSource::Shipped => "the shipped 300-W model".into(),
            ModelSource::File(p) => p
                .file_name()
                .map_or_else(|| p.display().to_string(), |n| n.to_string_lossy().into()),
            ModelSource::Teaching(what) => format!("teaching view: {what}"),
        }
    }
}

/// The basis counts drawn in the RMS plot for a model of `m` bases fitted with k.
pub fn curve_ks(m: usize, k: usize) -> Vec<usize> {
    let mut ks = vec![0, m / 2, m, k.min(m)];
    ks.sort_unstable();
    ks.dedup();
    ks
}

/// Every frame of the clip fitted with one model and k.
#[derive(Clone, Debug)]
pub struct FitSet {
    pub source: ModelSource,
    pub model: Arc<FaceModel3d>,
    pub k: usize,
    /// The basis counts of each frame's [`FitOutcome::curve_rms`], k first.
    pub curve_ks: Vec<usize>,
    /// By frame index; shorter than the clip while it is being filled.
    pub frames: Vec<FitOutcome>,
    /// Bases built from the clip's first this many frames, while its camera was live (the
    /// whole clip's are built when the camera stops).
    pub bases_from: Option<usize>,
}

impl FitSet {
    pub fn new(source: ModelSource, model: Arc<FaceModel3d>, k: usize) -> FitSet {
        let k = k.min(model.num_bases());
        let mut curve_ks = curve_ks(model.num_bases(), k);
        // The fit's own k first, as the fit stage orders them.
        curve_ks.retain(|&c| c != k);
        curve_ks.insert(0, k);
        FitSet {
            source,
            model,
            k,
            curve_ks,
            frames: Vec::new(),
            bases_from: None,
        }
    }

    /// "the shipped 300-W model, k = 10".
    pub fn label(&self) -> String {
        match self.bases_from {
            Some(n) => format!(
                "{} from the first {n} frames, k = {}",
                self.source.label(),
                self.k
            ),
            None => format!("{}, k = {}", self.source.label(), self.k),
        }
    }
}

/// A clip and everything it was fitted with.
#[derive(Debug)]
pub struct Clip {
    pub input: Input,
    /// A name to show: the file name, or "demo clip".
    pub name: String,
    pub fps: f64,
    pub size: (u32, u32),
    /// Frame count when the container says so.
    pub total: Option<usize>,
    /// The camera every fit of this clip uses (known from its first tracked frame).
    pub camera: Option<Camera>,
    /// Frames in order, 0.. (tracking is sequential).
    pub frames: Vec<FrameRecord>,
    /// The fits; the first is the tracking's own.
    pub fits: Vec<FitSet>,
    /// The fit set in use (by the 3D view, the plot, the inspector and the exports).
    pub active: usize,
    pub images: ImageCache,
    /// Tracking has stopped (end of clip, error or cancel).
    pub tracking_done: bool,
    /// Why tracking stopped early (open or decode error), if it did.
    pub error: Option<String>,
    /// The texture gathered over the tracked frames (and its neutral face), as last sent.
    pub texture: Option<Arc<TextureImages>>,
    /// Frames with a face found (counted as they come: read on every UI frame).
    tracked: usize,
    /// The runs of frames that could not be decoded, in order.
    damage: Vec<std::ops::Range<usize>>,
    /// A live camera's read-outs and recording (None for a file).
    pub live: Option<super::live::LiveState>,
    /// The fit set tracked frames' fits go to (a live camera's changes with its 3D model).
    live_set: usize,
    /// Fits of live frames that came while the frames before them were being refitted into
    /// `live_set`: they join it when that refit is done.
    live_tail: Vec<FitOutcome>,
}

impl Clip {
    pub fn new(input: Input, tracking: FitSet, image_budget_bytes: usize) -> Clip {
        let name = match &input {
            Input::Demo => "demo clip (synthetic, truth known)".into(),
            Input::File(p) => p
                .file_name()
                .map_or_else(|| p.display().to_string(), |n| n.to_string_lossy().into()),
            Input::Camera { index, .. } => format!("camera {index}"),
            Input::SyntheticCamera(_) => "synthetic camera (stand-in)".into(),
        };
        let live = input.is_live().then(super::live::LiveState::default);
        Clip {
            input,
            name,
            fps: 0.0,
            size: (0, 0),
            total: None,
            camera: None,
            frames: Vec::new(),
            fits: vec![tracking],
            active: 0,
            images: ImageCache::new(image_budget_bytes),
            tracking_done: false,
            error: None,
            texture: None,
            tracked: 0,
            damage: Vec::new(),
            live,
            live_set: 0,
            live_tail: Vec::new(),
        }
    }

    /// Takes in one tracked frame with its image and, for a synthetic clip, its truth.
    pub fn push(&mut self, r: FrameResult, image: FrameImage, truth: Option<FrameTruth>) {
        if self.camera.is_none() {
            self.camera = r.camera;
        }
        let index = self.frames.len();
        self.tracked += r.track.shape.is_some() as usize;
        self.push_fit(FitOutcome {
            fit: r.fit,
            error: r.fit_error,
            curve_rms: r.curve_rms,
        });
        self.frames.push(FrameRecord {
            index: r.index,
            timestamp_s: r.timestamp_s,
            track: r.track,
            times: r.times,
            truth,
            damage: None,
        });
        self.images.offer(index, image);
    }

    /// A live camera that is still running.
    pub fn is_live(&self) -> bool {
        self.live.is_some() && !self.tracking_done
    }

    /// The fit set tracked frames' fits go to.
    pub fn live_set(&self) -> usize {
        self.live_set
    }

    /// The fit of the frame about to be pushed, into the set tracking fits with.
    fn push_fit(&mut self, o: FitOutcome) {
        let set = &mut self.fits[self.live_set];
        if set.frames.len() == self.frames.len() && self.live_tail.is_empty() {
            set.frames.push(o);
        } else {
            self.live_tail.push(o);
        }
    }

    /// From the next frame on, tracked frames' fits go to `fits` (a live camera's new 3D
    /// model); its frames so far are refitted (then [`Clip::join_live_tail`]).
    pub fn follow_live(&mut self, fits: FitSet) {
        self.fits.push(fits);
        self.live_set = self.fits.len() - 1;
        self.live_tail.clear();
    }

    /// Appends the live fits that waited for the refit of the frames before them.
    pub fn join_live_tail(&mut self) {
        let set = &mut self.fits[self.live_set];
        if set.frames.len() + self.live_tail.len() == self.frames.len() {
            set.frames.append(&mut self.live_tail);
        }
    }

    /// Takes in a frame the source could not decode: it stays in its place, lost, with why.
    pub fn push_damaged(&mut self, timestamp_s: f64, reason: String) {
        let index = self.frames.len();
        match self.damage.last_mut() {
            Some(run) if run.end == index => run.end += 1,
            _ => self.damage.push(index..index + 1),
        }
        self.push_fit(FitOutcome::default());
        self.images.mark_failed(index, reason.clone());
        self.frames.push(FrameRecord {
            index,
            timestamp_s,
            track: TrackedFrame::default(),
            times: Times::default(),
            truth: None,
            damage: Some(reason),
        });
    }

    /// The runs of frames that could not be decoded.
    pub fn damage_spans(&self) -> &[std::ops::Range<usize>] {
        &self.damage
    }

    /// Frames that could not be decoded.
    pub fn damaged(&self) -> usize {
        self.damage.iter().map(|r| r.len()).sum()
    }

    /// The camera of the fits: the tracking's, or one from the frame size before it is known.
    pub fn camera(&self) -> Camera {
        self.camera
            .unwrap_or_else(|| Camera::from_frame_size(self.size.0.max(1), self.size.1.max(1)))
    }

    pub fn fit_set(&self) -> &FitSet {
        &self.fits[self.active]
    }

    /// Frame `index`'s fit with the model in use.
    pub fn outcome(&self, index: usize) -> Option<&FitOutcome> {
        self.fit_set().frames.get(index)
    }

    /// Whether fit set `i` has every frame tracked so far.
    pub fn complete(&self, i: usize) -> bool {
        self.fits[i].frames.len() == self.frames.len()
    }

    /// Drops the fit sets a cancelled refit left part-filled, and those a live camera stopped
    /// filling when its 3D model changed; keeps the one in use and the one tracking fills.
    pub fn drop_incomplete(&mut self) {
        let n = self.frames.len();
        let keep: Vec<bool> = (0..self.fits.len())
            .map(|i| i == self.active || i == self.live_set || self.fits[i].frames.len() == n)
            .collect();
        let kept_before = |i: usize| keep[..i].iter().filter(|&&k| k).count();
        (self.active, self.live_set) = (kept_before(self.active), kept_before(self.live_set));
        let mut keep = keep.into_iter();
        self.fits.retain(|_| keep.next().unwrap_or(true));
    }

    /// The tracked shapes, None where the face was lost.
    pub fn shapes(&self) -> Vec<Option<Shape>> {
        self.frames.iter().map(|f| f.track.shape).collect()
    }

    /// Frames with a face found.
    pub fn tracked(&self) -> usize {
        self.tracked
    }

    /// Tracking progress in 0..=1 when the frame count is known.
    pub fn progress(&self) -> Option<f32> {
        self.total
            .filter(|&t| t > 0)
            .map(|t| (self.frames.len() as f32 / t as f32).min(1.0))
    }

    /// Bytes of one decoded frame, with the smaller copy a frame larger than a screen is drawn
    /// from (as [`super::frames::FrameImage::bytes`] counts them).
    pub fn frame_bytes(&self) -> usize {
        let (w, h) = (self.size.0 as usize, self.size.1 as usize);
        let shown = crate::pictures::sampling::shrunk_size(w, h, super::frames::SHOWN_MAX_PIXELS)
            .map_or(0, |(_, sw, sh)| sw * sh * 3);
        (w * h * 3 + shown).max(1)
    }
}
