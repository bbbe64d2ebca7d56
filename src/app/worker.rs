//! Tracking ahead of playback on a thread: decode, track, fit (the pipeline's k and the extra
//! k curves of the RMS plot), pushing each frame into the shared [`ClipCache`]. Cancelled through
//! a flag checked between frames; dropping the [`Worker`] cancels it.

use super::state::{Entry, Shared};
use crate::camera::Camera;
use crate::face3d::FaceModel3d;
use crate::fit::{pose_and_coeffs, FitOptions, FrameFit};
use crate::pipeline::Pipeline;
use crate::synth::score::compare;
use crate::synth::{Synth, SynthOptions, SynthSource};
use crate::video::{self, FrameSource};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{channel, Receiver, Sender};
use std::sync::Arc;
use std::time::Instant;

/// What to track.
#[derive(Clone, Debug, PartialEq)]
pub enum Input {
    /// The embedded demo: a synthetic talking head ([`SynthOptions::demo`]), truth known.
    Demo,
    File(PathBuf),
}

/// A clip's frames, and for the demo the generator that knows their truth.
type Opened = (Box<dyn FrameSource>, Option<Arc<Synth>>);

/// Opens what `input` names.
fn open_input(input: &Input) -> Result<Opened, String> {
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
    /// Frames whose image fell out of the budget, to decode again.
    reload: Sender<usize>,
}

impl Worker {
    /// Starts tracking `input` with a fit of `k` bases of `model`, keeping at most
    /// `image_budget_bytes` of decoded frames; `wake` is called after every frame (the UI's
    /// repaint request).
    pub fn start(
        input: Input,
        model: FaceModel3d,
        k: usize,
        image_budget_bytes: usize,
        wake: impl Fn() + Send + Sync + 'static,
    ) -> Worker {
        let cache = Shared::default();
        cache.lock().image_budget_bytes = image_budget_bytes;
        let wake = Arc::new(wake);
        let cancel = Arc::new(AtomicBool::new(false));
        {
            let mut c = cache.lock();
            c.name = match &input {
                Input::Demo => "demo clip (synthetic, truth known)".into(),
                Input::File(p) => p
                    .file_name()
                    .map_or_else(|| p.display().to_string(), |n| n.to_string_lossy().into()),
            };
        }
        let (c2, cancel2, input2, wake2) =
            (cache.clone(), cancel.clone(), input.clone(), wake.clone());
        std::thread::Builder::new()
            .name("facetrace-track".into())
            .spawn(move || {
                track(input2, model, k, &c2, &cancel2, &*wake2);
                c2.lock().done = true;
                wake2();
            })
            .expect("spawning the tracking thread");
        let (reload, requests) = channel();
        let (c3, input3) = (cache.clone(), input.clone());
        std::thread::Builder::new()
            .name("facetrace-reload".into())
            .spawn(move || reload_frames(input3, &c3, requests, &*wake))
            .expect("spawning the frame loader");
        Worker {
            input,
            cache,
            cancel,
            reload,
        }
    }

    /// Asks for frame `index`'s image to be decoded again (it comes into the cache, and `wake`
    /// is called). Requests queue up; only the newest is served.
    pub fn request_image(&self, index: usize) {
        let _ = self.reload.send(index);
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

fn track(
    input: Input,
    model: FaceModel3d,
    k: usize,
    cache: &Shared,
    cancel: &AtomicBool,
    wake: &dyn Fn(),
) {
    let (mut source, synth) = match open_input(&input) {
        Ok(s) => s,
        Err(e) => {
            cache.lock().error = Some(e);
            return;
        }
    };
    {
        let mut c = cache.lock();
        c.fps = source.fps();
        c.size = source.size();
        c.total = source.frame_count();
    }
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
    while !cancel.load(Ordering::Relaxed) {
        let t0 = Instant::now();
        let frame = match source.next_frame() {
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
        let ms = t0.elapsed().as_secs_f32() * 1e3;
        {
            let mut c = cache.lock();
            let truth = synth.as_ref().map(|s| {
                let t = s.truth(frame.index);
                let e = compare(&result, &t);
                (t, e)
            });
            let index = c.frames.len();
            c.frames.push(Entry {
                result,
                image: None,
                size: frame.rgb.dimensions(),
                curve_rms,
                truth,
            });
            c.store_image(index, Arc::new(frame.rgb));
            c.worker_ms.push(ms);
        }
        wake();
    }
}

/// Serves [`Worker::request_image`] from a source of its own (opened at the first request) until
/// the worker is dropped.
fn reload_frames(input: Input, cache: &Shared, requests: Receiver<usize>, wake: &dyn Fn()) {
    let mut source: Option<Box<dyn FrameSource>> = None;
    while let Ok(mut index) = requests.recv() {
        while let Ok(newer) = requests.try_recv() {
            index = newer;
        }
        if cache
            .lock()
            .frames
            .get(index)
            .is_none_or(|e| e.image.is_some())
        {
            continue;
        }
        if source.is_none() {
            match open_input(&input) {
                Ok((s, _)) => source = Some(s),
                Err(e) => {
                    cache.lock().error = Some(format!("reloading frames: {e}"));
                    return;
                }
            }
        }
        let src = source.as_mut().expect("opened above");
        match src.frame_at(index) {
            Ok(f) => cache.lock().store_image(index, Arc::new(f.rgb)),
            Err(e) => {
                cache.lock().error = Some(format!("reloading frame {index}: {e}"));
                return;
            }
        }
        wake();
    }
}
