//! Live video: a camera (or a stand-in for one) that hands out frames as they happen. A live
//! stream has no frame count and no seeking, and its timestamps come from the device; it is not
//! a [`FrameSource`](super::FrameSource).
//!
//! [`Capture`] reads a [`LiveSource`] on a thread of its own and keeps only the newest frame:
//! when the consumer (tracking) falls behind, the frames it had no time for are dropped and
//! counted, never queued, so what it works on is at most one frame old.

use super::Frame;
use crate::error::{Error, Result};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::Instant;

/// What a live source is, once open.
#[derive(Clone, Debug, PartialEq)]
pub struct LiveInfo {
    /// The device's name, e.g. "HD Webcam (/dev/video0)".
    pub name: String,
    pub width: u32,
    pub height: u32,
    /// The frame rate the device was asked for (the frames' own timestamps tell what it does).
    pub fps: f64,
    /// The pixel format on the wire, e.g. "MJPEG", "YUYV".
    pub format: String,
}

/// One frame as it arrived.
#[derive(Clone, Debug)]
pub struct LiveFrame {
    /// `index`: the device's frame number, 0 for the first frame delivered (a gap means the
    /// device or its driver dropped frames); `timestamp_s`: the device's capture time, seconds
    /// since the first frame.
    pub frame: Frame,
    /// When it reached this program: the start of its capture-to-display latency.
    pub arrived: Instant,
}

/// A camera or a stand-in: frames in the order they happen.
pub trait LiveSource: Send {
    fn info(&self) -> &LiveInfo;

    /// Blocks until the next frame; `Ok(None)` when the stream has ended (a stand-in's clip is
    /// over). An `Err` ends the stream (the device was unplugged, or stopped delivering).
    fn next_frame(&mut self) -> Result<Option<LiveFrame>>;
}

/// What the capture thread leaves for the consumer.
#[derive(Default)]
struct Slot {
    newest: Option<LiveFrame>,
    /// Frames replaced in the slot before anyone took them.
    dropped: usize,
    /// Frames the source delivered.
    delivered: usize,
    /// The stream ended: `Some(None)` at its end, `Some(Some(e))` on an error.
    ended: Option<Option<Error>>,
}

struct Shared {
    slot: Mutex<Slot>,
    ready: Condvar,
    stop: AtomicBool,
}

/// A live source read on its own thread, keeping only the newest frame.
pub struct Capture {
    shared: Arc<Shared>,
    info: LiveInfo,
    thread: Option<JoinHandle<()>>,
}

/// How a [`Capture`] stands: frames delivered by the source, and dropped because the consumer
/// was busy.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CaptureCounts {
    pub delivered: usize,
    pub dropped: usize,
}

impl Capture {
    /// Starts reading `source` on a thread.
    pub fn start(mut source: Box<dyn LiveSource>) -> Result<Capture> {
        let info = source.info().clone();
        let shared = Arc::new(Shared {
            slot: Mutex::new(Slot::default()),
            ready: Condvar::new(),
            stop: AtomicBool::new(false),
        });
        let s = shared.clone();
        let thread = std::thread::Builder::new()
            .name("facetrace-capture".into())
            .spawn(move || {
                while !s.stop.load(Ordering::Relaxed) {
                    let got = source.next_frame();
                    let mut slot = s.slot.lock().unwrap_or_else(|p| p.into_inner());
                    match got {
                        Ok(Some(f)) => {
                            slot.delivered += 1;
                            if slot.newest.replace(f).is_some() {
                                slot.dropped += 1;
                            }
                        }
                        Ok(None) => slot.ended = Some(None),
                        Err(e) => slot.ended = Some(Some(e)),
                    }
                    let ended = slot.ended.is_some();
                    drop(slot);
                    s.ready.notify_all();
                    if ended {
                        break;
                    }
                }
            })
            .map_err(|e| Error::Camera {
                device: info.name.clone(),
                msg: format!("cannot start the capture thread: {e}"),
            })?;
        Ok(Capture {
            shared,
            info,
            thread: Some(thread),
        })
    }

    pub fn info(&self) -> &LiveInfo {
        &self.info
    }

    /// Waits for the newest frame not taken yet; `Ok(None)` once the stream has ended (a frame
    /// that came before the end is still handed out first).
    pub fn take(&self) -> Result<Option<LiveFrame>> {
        let mut slot = self.shared.slot.lock().unwrap_or_else(|p| p.into_inner());
        loop {
            if let Some(f) = slot.newest.take() {
                return Ok(Some(f));
            }
            match slot.ended.take() {
                Some(Some(e)) => {
                    // Later calls see a plain end.
                    slot.ended = Some(None);
                    return Err(e);
                }
                Some(None) => {
                    slot.ended = Some(None);
                    return Ok(None);
                }
                None => {}
            }
            slot = self
                .shared
                .ready
                .wait(slot)
                .unwrap_or_else(|p| p.into_inner());
        }
    }

    pub fn counts(&self) -> CaptureCounts {
        let slot = self.shared.slot.lock().unwrap_or_else(|p| p.into_inner());
        CaptureCounts {
            delivered: slot.delivered,
            dropped: slot.dropped,
        }
    }
}

impl Drop for Capture {
    /// Stops the thread; it notices once the source's current frame arrives (at most a frame
    /// interval for a camera).
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Latencies in 0.1 ms steps up to 2 s, in constant memory (a long run keeps no list).
#[derive(Clone, Debug)]
pub struct LatencyStats {
    counts: Vec<u32>,
    n: usize,
    max_ms: f64,
    sum_ms: f64,
}

impl Default for LatencyStats {
    fn default() -> Self {
        LatencyStats {
            counts: vec![0; 20_001],
            n: 0,
            max_ms: 0.0,
            sum_ms: 0.0,
        }
    }
}

impl LatencyStats {
    pub fn add(&mut self, ms: f64) {
        let bin = ((ms.max(0.0) * 10.0).round() as usize).min(self.counts.len() - 1);
        self.counts[bin] += 1;
        self.n += 1;
        self.max_ms = self.max_ms.max(ms);
        self.sum_ms += ms;
    }

    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    pub fn mean_ms(&self) -> f64 {
        self.sum_ms / self.n.max(1) as f64
    }

    pub fn max_ms(&self) -> f64 {
        self.max_ms
    }

    /// The `q` quantile (0..=1), to the 0.1 ms step (2 s for anything longer).
    pub fn quantile_ms(&self, q: f64) -> f64 {
        let rank = ((q.clamp(0.0, 1.0) * self.n as f64).ceil() as usize).max(1);
        let mut seen = 0;
        for (bin, &c) in self.counts.iter().enumerate() {
            seen += c as usize;
            if seen >= rank {
                return bin as f64 / 10.0;
            }
        }
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    /// Frames 0..n, one every `every`, 2 x 2 black.
    struct Ticker {
        info: LiveInfo,
        n: usize,
        next: usize,
        every: Duration,
        fail_at_end: bool,
    }

    impl LiveSource for Ticker {
        fn info(&self) -> &LiveInfo {
            &self.info
        }
        fn next_frame(&mut self) -> Result<Option<LiveFrame>> {
            if self.next == self.n {
                return match self.fail_at_end {
                    true => Err(Error::Camera {
                        device: "ticker".into(),
                        msg: "unplugged".into(),
                    }),
                    false => Ok(None),
                };
            }
            std::thread::sleep(self.every);
            let index = self.next;
            self.next += 1;
            Ok(Some(LiveFrame {
                frame: Frame {
                    index,
                    timestamp_s: index as f64 * self.every.as_secs_f64(),
                    rgb: image::RgbImage::new(2, 2),
                },
                arrived: Instant::now(),
            }))
        }
    }

    fn ticker(n: usize, every_ms: u64, fail_at_end: bool) -> Box<dyn LiveSource> {
        Box::new(Ticker {
            info: LiveInfo {
                name: "ticker".into(),
                width: 2,
                height: 2,
                fps: 1000.0 / every_ms as f64,
                format: "RGB".into(),
            },
            n,
            next: 0,
            every: Duration::from_millis(every_ms),
            fail_at_end,
        })
    }

    #[test]
    fn latency_quantiles_to_a_tenth_of_a_millisecond() {
        let mut l = LatencyStats::default();
        for ms in 1..=100 {
            l.add(ms as f64);
        }
        l.add(5000.0);
        assert_eq!(l.len(), 101);
        assert_eq!(l.quantile_ms(0.5), 51.0);
        assert_eq!(l.quantile_ms(0.95), 96.0);
        assert_eq!(l.quantile_ms(1.0), 2000.0);
        assert_eq!(l.max_ms(), 5000.0);
    }

    #[test]
    fn a_slow_consumer_gets_the_newest_frame_and_the_rest_are_counted_dropped() {
        let c = Capture::start(ticker(30, 2, false)).unwrap();
        let mut taken = Vec::new();
        while let Some(f) = c.take().unwrap() {
            taken.push(f.frame.index);
            std::thread::sleep(Duration::from_millis(9));
        }
        let counts = c.counts();
        assert_eq!(counts.delivered, 30);
        assert!(counts.dropped > 0, "{counts:?}");
        assert_eq!(taken.len() + counts.dropped, 30, "{taken:?} {counts:?}");
        assert!(taken.windows(2).all(|w| w[0] < w[1]), "{taken:?}");
        assert_eq!(
            *taken.last().unwrap(),
            29,
            "the last frame is never dropped"
        );
    }

    #[test]
    fn a_fast_consumer_drops_nothing_and_an_error_ends_the_stream_after_the_frames() {
        let c = Capture::start(ticker(10, 20, true)).unwrap();
        let mut n = 0;
        let err = loop {
            match c.take() {
                Ok(Some(_)) => n += 1,
                Ok(None) => panic!("the error was lost"),
                Err(e) => break e,
            }
        };
        assert_eq!(n, 10);
        assert!(err.to_string().contains("unplugged"), "{err}");
        assert!(c.take().unwrap().is_none());
        assert_eq!(c.counts().dropped, 0);
    }
}
