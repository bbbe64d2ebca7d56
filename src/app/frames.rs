//! Decoded frames for playback: a window of images around the playhead within a memory budget
//! ([`ImageCache`]), filled by the tracker as it goes and by a frame server ([`FrameServer`])
//! that decodes ahead of the playhead on its own source. The server keeps its decoder between
//! consecutive frames and seeks only on a jump, so playback never asks for one frame at a time
//! from a keyframe.

use super::task::{Reporter, Task, Wake};
use super::worker::{open_input, Input};
use crate::io::video::FrameSource;
use image::RgbImage;
use std::collections::{BTreeMap, VecDeque};
use std::sync::mpsc::{channel, Receiver, Sender};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The default image budget of a clip: 512 MiB, about 580 frames of 640 x 480.
pub const IMAGE_BUDGET_BYTES: usize = 512 << 20;

/// The most frames the server decodes ahead of the playhead.
const MAX_AHEAD: usize = 200;

/// A gap the server closes by decoding forward rather than seeking (a seek decodes from the
/// keyframe before the target, up to a GOP of frames).
const FORWARD_DECODE: usize = 64;

/// How long a frame sent may take to reach the UI's cache (a few UI frames): a want for it
/// within that time is the continuation of the run, not a jump back.
const IN_FLIGHT: Duration = Duration::from_millis(150);

/// A frame larger than this is drawn from a smaller copy: about a 1920 x 1080 screen.
pub const SHOWN_MAX_PIXELS: usize = 1920 * 1080;

/// A decoded frame's image, and the copy the window draws: the image itself, or for a frame
/// larger than [`SHOWN_MAX_PIXELS`] a smaller one made on the decoding thread, so that the UI
/// thread never converts and uploads a 4K frame. The landmarks stay in the full image's pixels
/// (the mesh's texture coordinates are normalised, so either copy textures it the same).
#[derive(Clone, Debug)]
pub struct FrameImage {
    pub full: Arc<RgbImage>,
    pub shown: Arc<RgbImage>,
}

impl FrameImage {
    pub fn new(rgb: RgbImage) -> FrameImage {
        let shown = crate::pictures::sampling::shrink(&rgb, SHOWN_MAX_PIXELS).map(Arc::new);
        let full = Arc::new(rgb);
        FrameImage {
            shown: shown.unwrap_or_else(|| full.clone()),
            full,
        }
    }

    /// The full frame's size, in whose pixels the landmarks are.
    pub fn size(&self) -> (u32, u32) {
        self.full.dimensions()
    }

    /// Bytes held (the smaller copy counted when there is one).
    pub fn bytes(&self) -> usize {
        let shown = if Arc::ptr_eq(&self.full, &self.shown) {
            0
        } else {
            self.shown.as_raw().len()
        };
        self.full.as_raw().len() + shown
    }
}

/// The images kept, nearest the playhead first to stay.
#[derive(Debug)]
pub struct ImageCache {
    pub budget_bytes: usize,
    bytes: usize,
    images: BTreeMap<usize, FrameImage>,
    /// Frames that could not be decoded again, and why.
    failed: BTreeMap<usize, String>,
    playhead: usize,
}

impl ImageCache {
    pub fn new(budget_bytes: usize) -> ImageCache {
        ImageCache {
            budget_bytes,
            bytes: 0,
            images: BTreeMap::new(),
            failed: BTreeMap::new(),
            playhead: 0,
        }
    }

    pub fn get(&self, index: usize) -> Option<&FrameImage> {
        self.images.get(&index)
    }

    /// Why frame `index` could not be decoded, if it could not.
    pub fn failure(&self, index: usize) -> Option<&str> {
        self.failed.get(&index).map(String::as_str)
    }

    /// Bytes of images kept now.
    pub fn bytes(&self) -> usize {
        self.bytes
    }

    /// Frames with an image kept.
    pub fn len(&self) -> usize {
        self.images.len()
    }

    pub fn is_empty(&self) -> bool {
        self.images.is_empty()
    }

    /// The frame shown: the images farthest from it are dropped first.
    pub fn set_playhead(&mut self, index: usize) {
        self.playhead = index;
    }

    /// Keeps `image` as frame `index`'s, then drops the images farthest from the playhead until
    /// the rest fit the budget (`image` itself, when it is the farthest).
    pub fn offer(&mut self, index: usize, image: FrameImage) {
        self.failed.remove(&index);
        self.bytes += image.bytes();
        if let Some(old) = self.images.insert(index, image) {
            self.bytes -= old.bytes();
        }
        while self.bytes > self.budget_bytes {
            let ends = [self.images.first_key_value(), self.images.last_key_value()];
            let Some(far) = ends
                .into_iter()
                .flatten()
                .map(|(&i, _)| i)
                .max_by_key(|&i| self.playhead.abs_diff(i))
            else {
                break;
            };
            if let Some(img) = self.images.remove(&far) {
                self.bytes -= img.bytes();
            }
        }
    }

    pub fn mark_failed(&mut self, index: usize, why: String) {
        self.failed.insert(index, why);
    }

    /// How many frames ahead of the playhead to keep decoded, for frames of `frame_bytes`: half
    /// the budget (the other half keeps the frames just played).
    pub fn ahead(&self, frame_bytes: usize) -> usize {
        (self.budget_bytes / frame_bytes.max(1) / 2).clamp(1, MAX_AHEAD)
    }

    /// The first frame from the playhead on, before `end`, with neither an image nor a failure.
    fn first_missing(&self, end: usize) -> Option<usize> {
        (self.playhead..end).find(|i| !self.images.contains_key(i) && !self.failed.contains_key(i))
    }
}

/// Frames `from..to` wanted, the first the most urgent; `force`: decode from `from` even if it
/// was sent moments ago (it never arrived, or was dropped).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Want {
    from: usize,
    to: usize,
    force: bool,
}

/// How long the UI waits for a frame it asked for before asking again with `force`.
const RESEND: Duration = Duration::from_millis(400);

/// One frame the server decoded, or why it could not.
struct Served {
    index: usize,
    image: Result<FrameImage, String>,
}

/// Decodes frames ahead of the playhead on a thread of its own.
pub struct FrameServer {
    task: Task<Served, ()>,
    wants: Sender<Want>,
    /// The last want sent, and when.
    last: Option<(Want, Instant)>,
}

impl FrameServer {
    pub fn start(input: Input, wake: Wake) -> FrameServer {
        let (wants, rx) = channel();
        FrameServer {
            task: Task::spawn("frames", wake, move |rep| serve(&input, &rx, rep)),
            wants,
            last: None,
        }
    }

    /// Takes in the frames decoded since the last call, then asks for what is missing in the
    /// window ahead of the playhead (among the first `available` frames).
    pub fn update(&mut self, cache: &mut ImageCache, available: usize, frame_bytes: usize) {
        for s in self.task.poll() {
            match s.image {
                Ok(img) => cache.offer(s.index, img),
                Err(why) => cache.mark_failed(s.index, why),
            }
        }
        let to = (cache.playhead + cache.ahead(frame_bytes)).min(available);
        let want = cache.first_missing(to).map(|from| Want {
            from,
            to,
            force: false,
        });
        if let Some(mut w) = want {
            let send = match self.last {
                Some((l, _)) if (l.from, l.to) != (w.from, w.to) => true,
                Some((_, at)) => at.elapsed() >= RESEND,
                None => true,
            };
            if send {
                w.force = self.last.is_some_and(|(l, _)| l.from == w.from);
                let _ = self.wants.send(w);
                self.last = Some((w, Instant::now()));
            }
        }
        if let Some(Err(e)) = self.task.result() {
            // The server is gone (its source could not be opened): say so on the frame shown.
            if let Some(w) = want {
                cache.mark_failed(w.from, e.clone());
            }
        }
    }
}

/// The server's loop: decode sequentially from the most urgent frame wanted, re-planning when a
/// newer want is not the continuation of the frames already sent.
fn serve(input: &Input, wants: &Receiver<Want>, rep: &Reporter<Served, ()>) {
    let Ok(mut want) = wants.recv() else { return };
    let mut source: Option<Box<dyn FrameSource>> = None;
    // The next frame to send, and the frames sent lately with when.
    let mut next = want.from;
    let mut sent: VecDeque<(usize, Instant)> = VecDeque::new();
    // After a decode error the stream is over until a seek.
    let mut broken = false;
    loop {
        while let Ok(w) = wants.try_recv() {
            want = take(w, &mut next, &sent);
        }
        if rep.cancelled() {
            return;
        }
        if next >= want.to {
            match wants.recv() {
                Ok(w) => want = take(w, &mut next, &sent),
                Err(_) => return,
            }
            continue;
        }
        if source.is_none() {
            match open_input(input) {
                Ok((s, _)) => source = Some(s),
                Err(e) => {
                    rep.item(Served {
                        index: next,
                        image: Err(e),
                    });
                    return;
                }
            }
        }
        let src = source.as_mut().expect("opened above");
        let pos = src.position();
        let forward = !broken && pos <= next && next - pos <= FORWARD_DECODE;
        if !forward {
            broken = false;
            if let Err(e) = src.seek(next) {
                broken = true;
                rep.item(Served {
                    index: next,
                    image: Err(e.to_string()),
                });
                next += 1;
                continue;
            }
        }
        let served = match src.next_frame() {
            // The source goes on past a damaged run: each of its frames says why.
            Err(crate::Error::Damaged { damage, .. }) => {
                for index in damage.frames.clone() {
                    rep.item(Served {
                        index,
                        image: Err(damage.reason.clone()),
                    });
                }
                next = damage.frames.end;
                continue;
            }
            Ok(Some(f)) if f.index < next => continue,
            Ok(Some(f)) => Served {
                index: f.index,
                image: Ok(FrameImage::new(f.rgb)),
            },
            Ok(None) => Served {
                index: next,
                image: Err(format!("frame {next} is past the end of the stream")),
            },
            Err(e) => {
                broken = true;
                Served {
                    index: next,
                    image: Err(e.to_string()),
                }
            }
        };
        next = served.index + 1;
        sent.push_back((served.index, Instant::now()));
        while sent.front().is_some_and(|(_, t)| t.elapsed() > IN_FLIGHT) {
            sent.pop_front();
        }
        if !rep.item(served) {
            return;
        }
    }
}

/// Takes a newer want. One that asks for a frame sent moments ago ([`IN_FLIGHT`]) is the
/// continuation of what the UI has not taken in yet, unless forced; anything else is a jump.
fn take(w: Want, next: &mut usize, sent: &VecDeque<(usize, Instant)>) -> Want {
    let in_flight = sent
        .iter()
        .any(|&(i, t)| i == w.from && t.elapsed() <= IN_FLIGHT);
    if w.force || !in_flight {
        *next = w.from;
    }
    w
}
