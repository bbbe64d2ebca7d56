//! Tracking ahead of playback on a thread: decode, track, fit (the pipeline's k and the extra
//! k curves of the RMS plot), pushing each frame into the shared [`ClipCache`]. Cancelled through
//! a flag checked between frames; dropping the [`Worker`] cancels it.

use super::state::{ClipCache, Entry, Shared};
use crate::camera::Camera;
use crate::face3d::{self, FaceModel3d};
use crate::fit::{pose_and_coeffs, FitOptions, FrameFit};
use crate::meanface::embedded;
use crate::pipeline::Pipeline;
use crate::video::{self, Frame, FrameSource};
use image::RgbImage;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

/// What to track.
#[derive(Clone, Debug, PartialEq)]
pub enum Input {
    /// The synthetic clip of `facetrace demo`: the embedded mean face moving over a background,
    /// leaving the frame for [`DEMO_ABSENT`].
    Demo,
    File(PathBuf),
}

pub use crate::meanface::{DEMO_ABSENT, DEMO_FPS, DEMO_FRAMES, DEMO_SIZE};

/// Frames are kept in memory; past this many bytes of images the worker stops.
const MEMORY_CAP_BYTES: usize = 2 << 30;

/// The demo clip's frame `t` (the same motion as `facetrace demo`).
pub fn demo_frame(face: &RgbImage, shape: &crate::shape::Shape, t: usize) -> Frame {
    let (rgb, _) = crate::meanface::demo_frame(face, shape, t);
    Frame {
        index: t,
        timestamp_s: t as f64 / DEMO_FPS,
        rgb,
    }
}

enum Source {
    Demo {
        face: Box<RgbImage>,
        shape: Box<crate::shape::Shape>,
        next: usize,
    },
    Video(Box<dyn FrameSource>),
}

impl Source {
    fn next(&mut self) -> crate::error::Result<Option<Frame>> {
        match self {
            Source::Demo { face, shape, next } => {
                if *next >= DEMO_FRAMES {
                    return Ok(None);
                }
                let f = demo_frame(face, shape, *next);
                *next += 1;
                Ok(Some(f))
            }
            Source::Video(v) => v.next_frame(),
        }
    }
}

/// The basis counts drawn in the RMS plot for a model of `m` bases and a pipeline k.
pub fn curve_ks(m: usize, k: usize) -> Vec<usize> {
    let mut ks = vec![0, m / 2, m, k.min(m)];
    ks.sort_unstable();
    ks.dedup();
    ks
}

/// A tracking thread and the cache it fills.
pub struct Worker {
    pub input: Input,
    pub cache: Shared,
    cancel: Arc<AtomicBool>,
}

impl Worker {
    /// Starts tracking `input` with a fit of `k` bases; `wake` is called after every frame (the
    /// UI's repaint request).
    pub fn start(input: Input, k: usize, wake: impl Fn() + Send + 'static) -> Worker {
        let cache = Shared::default();
        let cancel = Arc::new(AtomicBool::new(false));
        {
            let mut c = cache.lock();
            c.name = match &input {
                Input::Demo => "demo clip".into(),
                Input::File(p) => p
                    .file_name()
                    .map_or_else(|| p.display().to_string(), |n| n.to_string_lossy().into()),
            };
        }
        let (c2, cancel2, input2) = (cache.clone(), cancel.clone(), input.clone());
        std::thread::Builder::new()
            .name("facetrace-track".into())
            .spawn(move || {
                track(input2, k, &c2, &cancel2, &wake);
                c2.lock().done = true;
                wake();
            })
            .expect("spawning the tracking thread");
        Worker {
            input,
            cache,
            cancel,
        }
    }

    pub fn cancel(&self) {
        self.cancel.store(true, Ordering::Relaxed);
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        self.cancel();
    }
}

fn track(input: Input, k: usize, cache: &Shared, cancel: &AtomicBool, wake: &dyn Fn()) {
    let mut source = match &input {
        Input::Demo => {
            let (face, shape) = embedded();
            let mut c = cache.lock();
            c.fps = DEMO_FPS;
            c.size = DEMO_SIZE;
            c.total = Some(DEMO_FRAMES);
            Source::Demo {
                face: Box::new(face),
                shape: Box::new(shape),
                next: 0,
            }
        }
        Input::File(p) => match video::open(p) {
            Ok(v) => {
                let mut c = cache.lock();
                c.fps = v.fps();
                c.size = v.size();
                c.total = v.frame_count();
                Source::Video(v)
            }
            Err(e) => {
                cache.lock().error = Some(format!("cannot open {}: {e}", p.display()));
                return;
            }
        },
    };
    let model: FaceModel3d = face3d::default_model();
    let m = model.num_bases();
    let k = k.min(m);
    let ks = curve_ks(m, k);
    {
        let mut c = cache.lock();
        c.k = k;
        c.curve_ks = ks.clone();
    }
    let mut pipeline = Pipeline::with_fit(model.clone(), k);
    let opts = FitOptions::default();
    let mut warm: Vec<Option<FrameFit>> = vec![None; ks.len()];
    let mut bytes = 0usize;
    while !cancel.load(Ordering::Relaxed) {
        let t0 = Instant::now();
        let frame = match source.next() {
            Ok(Some(f)) => f,
            Ok(None) => break,
            Err(e) => {
                cache.lock().error = Some(format!("decoding stopped: {e}"));
                break;
            }
        };
        let decode_ms = t0.elapsed().as_secs_f64() * 1e3;
        let result = pipeline.process(&frame, decode_ms);
        let (w, h) = frame.rgb.dimensions();
        let camera = Camera::from_frame_size(w, h);
        let mut curve_rms = Vec::with_capacity(ks.len());
        for (j, &kk) in ks.iter().enumerate() {
            let rms = if kk == k {
                warm[j] = result.fit.clone();
                result.fit.as_ref().map(|f| f.rms_px)
            } else if let Some(shape) = &result.track.shape {
                let start = if result.track.detected {
                    None
                } else {
                    warm[j].as_ref()
                };
                match pose_and_coeffs(&model, &camera, shape, kk, &opts, start) {
                    Ok(f) => {
                        let r = f.rms_px;
                        warm[j] = Some(f);
                        Some(r)
                    }
                    Err(_) => None,
                }
            } else {
                warm[j] = None;
                None
            };
            curve_rms.push(rms);
        }
        bytes += frame.rgb.as_raw().len();
        let ms = t0.elapsed().as_secs_f32() * 1e3;
        {
            let mut c = cache.lock();
            c.frames.push(Entry {
                result,
                image: Arc::new(frame.rgb),
                curve_rms,
            });
            c.worker_ms.push(ms);
            if bytes > MEMORY_CAP_BYTES {
                c.error = Some(format!(
                    "stopped after {} frames: the app keeps frames in memory (2 GiB cap)",
                    c.frames.len()
                ));
                break;
            }
        }
        wake();
    }
}

/// A finished cache for tests and tools: tracks `input` on this thread.
pub fn track_blocking(input: Input, k: usize) -> ClipCache {
    let cache = Shared::default();
    track(input, k, &cache, &AtomicBool::new(false), &|| {});
    let mut c = std::mem::take(&mut *cache.lock());
    c.done = true;
    c
}
