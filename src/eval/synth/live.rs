//! A stand-in for a webcam: a synthetic talking head delivered in real time, as a camera would
//! deliver it — each frame at its capture time on a device clock (with a little jitter), now
//! and then one frame late, and timestamps from the device, not from the moment it arrived.
//! It drives the live path (capture, dropping, tracking, display, recording) where no camera
//! exists. Rendering is slow next to a camera, so a stretch of the clip is rendered before the
//! stream starts and played forward and back (the head's motion stays smooth).

use super::{Synth, SynthOptions};
use crate::error::{Error, Result};
use crate::eval::ict::Rng;
use crate::io::video::live::{LiveFrame, LiveInfo, LiveSource};
use crate::io::video::Frame;
use image::RgbImage;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How the stand-in camera behaves.
#[derive(Clone, Debug, PartialEq)]
pub struct LiveOptions {
    /// The clip: its size, frame rate (the camera's), seed and motion.
    pub clip: SynthOptions,
    /// Distinct frames rendered before streaming (at least 2).
    pub distinct: usize,
    /// Every `late_every`-th frame arrives late (0: none is).
    pub late_every: usize,
    /// How late, in frame intervals (the next frame comes on time, right after it).
    pub late_by: f64,
    /// Jitter of the device clock, ± milliseconds.
    pub jitter_ms: f64,
    /// Frames before the stream ends (None: until the consumer stops).
    pub frames: Option<usize>,
}

impl Default for LiveOptions {
    /// A 640 x 480 camera at 30 fps, one frame in 50 arriving 1.5 intervals late, the face
    /// always in view on the demo's moderate head path (yaw ±20°, pitch ±10°, roll ±5°: a
    /// person at a desk).
    fn default() -> Self {
        LiveOptions {
            clip: SynthOptions {
                size: (640, 480),
                fps: 30.0,
                absent: None,
                pose_amplitude_deg: [20.0, 10.0, 5.0],
                ..SynthOptions::default()
            },
            distinct: 60,
            late_every: 50,
            late_by: 1.5,
            jitter_ms: 0.5,
            frames: None,
        }
    }
}

/// The synthetic camera.
pub struct SynthLive {
    options: LiveOptions,
    info: LiveInfo,
    rendered: Vec<RgbImage>,
    /// When frame 0 was captured (set by the first `next_frame`).
    start: Option<Instant>,
    next: usize,
    rng: Rng,
}

impl SynthLive {
    /// Renders the frames (this takes a while: tens of ms per frame) and is ready to stream.
    pub fn new(options: LiveOptions) -> Result<SynthLive> {
        if options.distinct < 2 {
            return Err(Error::Invalid(format!(
                "synthetic camera: {} distinct frames, at least 2",
                options.distinct
            )));
        }
        let sane = |v: f64| v.is_finite() && v >= 0.0;
        if !sane(options.late_by) || !sane(options.jitter_ms) {
            return Err(Error::Invalid(format!(
                "synthetic camera: lateness {} intervals and jitter {} ms must be finite and \
                 not negative",
                options.late_by, options.jitter_ms
            )));
        }
        let clip = SynthOptions {
            frames: options.distinct,
            ..options.clip.clone()
        };
        let synth = Arc::new(Synth::new(clip)?);
        let rendered = (0..options.distinct)
            .map(|t| synth.frame(t).0.rgb)
            .collect();
        let (width, height) = options.clip.size;
        Ok(SynthLive {
            info: LiveInfo {
                name: format!("synthetic camera (seed {})", options.clip.seed),
                width,
                height,
                fps: options.clip.fps,
                format: "RGB".into(),
            },
            rng: Rng::new(options.clip.seed ^ 0x5eed),
            options,
            rendered,
            start: None,
            next: 0,
        })
    }

    /// Which rendered frame the camera shows at frame `t`: forward, then back.
    fn shown(&self, t: usize) -> usize {
        let n = self.rendered.len();
        let p = t % (2 * (n - 1));
        if p < n {
            p
        } else {
            2 * (n - 1) - p
        }
    }

    /// Whether frame `t` arrives late.
    pub fn is_late(&self, t: usize) -> bool {
        self.options.late_every > 0 && t % self.options.late_every == self.options.late_every - 1
    }
}

impl LiveSource for SynthLive {
    fn info(&self) -> &LiveInfo {
        &self.info
    }

    fn next_frame(&mut self) -> Result<Option<LiveFrame>> {
        let t = self.next;
        if self.options.frames.is_some_and(|n| t >= n) {
            return Ok(None);
        }
        let start = *self.start.get_or_insert_with(Instant::now);
        let interval = 1.0 / self.options.clip.fps;
        let jitter = match t {
            0 => 0.0,
            _ => (2.0 * self.rng.uniform() - 1.0) * self.options.jitter_ms * 1e-3,
        };
        let timestamp_s = t as f64 * interval + jitter;
        let late = if self.is_late(t) {
            self.options.late_by * interval
        } else {
            0.0
        };
        let due = start + Duration::from_secs_f64((timestamp_s + late).max(0.0));
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        }
        self.next += 1;
        Ok(Some(LiveFrame {
            frame: Frame {
                index: t,
                timestamp_s,
                rgb: self.rendered[self.shown(t)].clone(),
            },
            arrived: Instant::now(),
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small(frames: usize) -> LiveOptions {
        LiveOptions {
            clip: SynthOptions {
                size: (96, 72),
                fps: 50.0,
                supersample: 1,
                ..LiveOptions::default().clip
            },
            distinct: 4,
            late_every: 5,
            late_by: 2.0,
            frames: Some(frames),
            ..LiveOptions::default()
        }
    }

    #[test]
    fn frames_come_in_real_time_with_device_timestamps_and_a_late_one_now_and_then() {
        let mut cam = SynthLive::new(small(12)).unwrap();
        let mut got = Vec::new();
        while let Some(f) = cam.next_frame().unwrap() {
            got.push(f);
        }
        assert_eq!(got.len(), 12);
        let t0 = got[0].arrived;
        for (t, f) in got.iter().enumerate() {
            assert_eq!(f.frame.index, t);
            // The device clock: 20 ms a frame, within the jitter.
            assert!((f.frame.timestamp_s - t as f64 * 0.02).abs() <= 0.0005 + 1e-9);
            // Never before its time; a late frame at least 2 intervals after it.
            let after = f.arrived.duration_since(t0).as_secs_f64();
            let due = f.frame.timestamp_s + if cam.is_late(t) { 0.04 } else { 0.0 };
            assert!(
                after >= due - 0.001,
                "frame {t} arrived at {after}, due {due}"
            );
        }
        assert!(cam.is_late(4) && cam.is_late(9) && !cam.is_late(5));
        // Forward and back over the 4 rendered frames.
        let order: Vec<usize> = (0..8).map(|t| cam.shown(t)).collect();
        assert_eq!(order, [0, 1, 2, 3, 2, 1, 0, 1]);
        assert!(SynthLive::new(LiveOptions {
            distinct: 1,
            ..small(1)
        })
        .is_err());
    }
}
