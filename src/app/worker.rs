//! The app's background work, each a [`Task`]: tracking a clip on the library's pipeline (and
//! gathering its texture as it goes),
//! factorising a clip's own bases (NRSfM), and refitting every frame with another model or k.
//! Each sends what it makes; the UI takes it into the [`super::clip::Clip`] it owns.

use super::clip::{FitSet, ModelSource};
use super::frames::FrameImage;
use super::task::{Reporter, Task, Wake};
use crate::bases::{self, Method, Reconstruction};
use crate::camera::Camera;
use crate::eval::synth::{FrameTruth, Synth, SynthOptions, SynthSource};
use crate::fit::FitOptions;
use crate::io::video::{self, FrameSource};
use crate::landmarks::asm::AsmModel;
use crate::landmarks::track::{Tracker, TrackerOptions};
use crate::pictures::texture::{ClipTexture, TextureImages, ATLAS_SIZE, IMAGES_EVERY};
use crate::pipeline::{self, FitOutcome, FitStage, FrameResult, Pipeline};
use crate::shape::Shape;
use std::path::PathBuf;
use std::sync::Arc;

/// What to track.
#[derive(Clone, Debug, PartialEq)]
pub enum Input {
    /// The embedded demo: a synthetic talking head ([`SynthOptions::demo`]), truth known.
    Demo,
    File(PathBuf),
    /// A webcam, live: its number among the cameras found, and its mode (None: the preferred).
    Camera {
        index: usize,
        mode: Option<crate::io::video::camera::CameraMode>,
    },
    /// The stand-in camera: a synthetic talking head delivered in real time.
    SyntheticCamera(Box<crate::eval::synth::live::LiveOptions>),
}

impl Input {
    /// Whether the input is a live stream (no frame count, no seeking, nothing to reopen).
    pub fn is_live(&self) -> bool {
        matches!(self, Input::Camera { .. } | Input::SyntheticCamera(_))
    }
}

/// A clip's frames, and for the demo the generator that knows their truth.
type Opened = (Box<dyn FrameSource>, Option<Arc<Synth>>);

/// Opens what `input` names.
pub fn open_input(input: &Input) -> Result<Opened, String> {
    match input {
        Input::Demo => {
            let s = Synth::new(SynthOptions::demo())
                .map(Arc::new)
                .map_err(|e| format!("cannot make the demo clip: {e}"))?;
            Ok((Box::new(SynthSource::new(s.clone())), Some(s)))
        }
        Input::File(p) => video::open(p)
            .map(|v| (v, None))
            .map_err(|e| format!("cannot open {}: {e}", p.display())),
        Input::Camera { .. } | Input::SyntheticCamera(_) => Err(
            "a live camera's frames are only kept near the newest one: record to replay them"
                .into(),
        ),
    }
}

/// What tracking sends.
pub enum Tracked {
    /// The clip opened: frames per second, size, and the frame count when known.
    Opened {
        fps: f64,
        size: (u32, u32),
        total: Option<usize>,
    },
    Frame(Box<(FrameResult, FrameImage, Option<FrameTruth>)>),
    /// A frame the source could not decode, and why.
    Damaged {
        index: usize,
        timestamp_s: f64,
        reason: String,
    },
    /// The clip texture as gathered so far (every [`IMAGES_EVERY`] gathered frames and at the end).
    Texture(Arc<TextureImages>),
    /// A live camera's news beside its frames.
    Live(super::live::LiveReport),
}

/// How tracking ended: `Ok` with the decode error that ended it early, if one did; `Err` when
/// the clip could not be opened.
pub type TrackEnd = Result<Option<String>, String>;

/// Tracks `input` with the pipeline, fitting every frame with `fits`'s model, k and RMS curves,
/// and gathers the clip texture from the fitted frames.
pub fn track(input: Input, fits: &FitSet, wake: Wake) -> Task<Tracked, TrackEnd> {
    let stage = fit_stage(fits, None);
    Task::spawn("track", wake, move |rep| {
        let (mut source, synth) = open_input(&input)?;
        rep.item(Tracked::Opened {
            fps: source.fps(),
            size: source.size(),
            total: source.frame_count(),
        });
        let mut pipeline = Pipeline {
            tracker: Tracker::new(AsmModel::default_model(), TrackerOptions::default()),
            fit: Some(stage),
        };
        let mut texture = ClipTexture::new(ATLAS_SIZE).map_err(|e| e.to_string())?;
        let mut unsent = 0;
        let summary = pipeline::run(source.as_mut(), &mut pipeline, None, &mut |item| {
            let sent = match item {
                pipeline::Item::Frame(frame, r) => {
                    if let (Some(fit), Some(camera)) = (&r.fit, &r.camera) {
                        // A fit the texture cannot use (behind the camera) only adds nothing.
                        let added = texture.add(&frame.rgb, fit, camera, frame.timestamp_s);
                        unsent += matches!(added, Ok(Some(_))) as usize;
                    }
                    if unsent >= IMAGES_EVERY {
                        unsent = 0;
                        rep.item(Tracked::Texture(Arc::new(texture.images())));
                    }
                    let truth = synth.as_ref().map(|s| s.truth(frame.index));
                    rep.item(Tracked::Frame(Box::new((
                        r.clone(),
                        FrameImage::new(frame.rgb),
                        truth,
                    ))))
                }
                pipeline::Item::Damaged {
                    index,
                    timestamp_s,
                    reason,
                } => rep.item(Tracked::Damaged {
                    index,
                    timestamp_s,
                    reason: reason.to_string(),
                }),
            };
            sent && !rep.cancelled()
        })
        .map_err(|e| e.to_string())?;
        if unsent > 0 {
            rep.item(Tracked::Texture(Arc::new(texture.images())));
        }
        Ok(summary.error)
    })
}

/// The fit stage of a fit set: its model, k and RMS curves, on `camera` when given.
pub(super) fn fit_stage(fits: &FitSet, camera: Option<Camera>) -> FitStage {
    let mut stage = FitStage::new((*fits.model).clone(), fits.k, FitOptions::default(), None)
        .with_curves(&fits.curve_ks);
    if let Some(c) = camera {
        stage.set_camera(c);
    }
    stage
}

/// Fits every frame of a track (`(shape, re-detected)` per frame) with `fits`'s model and k,
/// along the pipeline's warm-start rule; sends `(frame, outcome)` in order.
pub fn refit(
    fits: &FitSet,
    camera: Camera,
    track: Vec<(Option<Shape>, bool)>,
    wake: Wake,
) -> Task<(usize, FitOutcome), ()> {
    let mut stage = fit_stage(fits, Some(camera));
    Task::spawn("refit", wake, move |rep| {
        let n = track.len().max(1);
        for (i, (shape, detected)) in track.iter().enumerate() {
            if rep.cancelled() {
                return;
            }
            let o = stage.fit(&camera, shape.as_ref(), *detected);
            if !rep.item((i, o)) {
                return;
            }
            if i % 64 == 0 {
                rep.progress(i as f32 / n as f32, format!("frame {i} of {n}"));
            }
        }
    })
}

/// Bases factorised from a clip's own track.
pub const OWN_BASES: usize = 20;

/// Factorises the clip's own track (`source` says which method) into [`OWN_BASES`] bases (fewer
/// on a short track), corrected for perspective with `camera` (the command line's `build-bases
/// --track ... --perspective`).
pub fn build_bases(
    source: &ModelSource,
    shapes: Vec<Option<Shape>>,
    camera: Camera,
    wake: Wake,
) -> Task<(), Result<Reconstruction, String>> {
    let method = match source {
        ModelSource::OwnPaper => Method::Paper,
        _ => Method::Robust,
    };
    let what = source.label();
    Task::spawn("nrsfm", wake, move |rep| {
        let frames = shapes.iter().flatten().count();
        let bases = OWN_BASES.min(bases::most_bases(method, frames));
        let options = bases::Options {
            camera: Some(camera),
            cancel: rep.cancel_flag().into(),
            provenance: format!("{what}: NRSfM of the clip's own track, {bases} bases"),
            ..bases::Options::default()
        };
        factorize(&shapes, bases, method, &options, rep)
    })
}

/// One NRSfM run on a track, reporting its progress (the teaching views' builds too).
pub fn factorize(
    shapes: &[Option<Shape>],
    bases: usize,
    method: Method,
    options: &bases::Options,
    rep: &Reporter<(), Result<Reconstruction, String>>,
) -> Result<Reconstruction, String> {
    bases::Measurements::from_shapes(shapes)
        .and_then(|w| {
            bases::factorize_with(&w, bases, method, options, &mut |p| {
                rep.progress(p.fraction as f32, p.stage)
            })
        })
        .map_err(|e| e.to_string())
}
