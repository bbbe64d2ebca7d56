//! A recording of a live stream: the frames tracked, as an H.264 MP4 with the camera's own
//! timing, and their track as the `track` command's CSV, so that what was live replays,
//! exports and factorises later like any file (`facetrace track clip.mp4` gives the same
//! track). Encoding runs on a thread of its own, fed in order: tracking never waits for it.

use crate::error::{Error, Result};
use crate::io::track_csv::{FitColumns, TrackWriter};
use crate::io::video::Mp4Writer;
use crate::pipeline::FrameResult;
use crate::shape::Shape;
use image::RgbImage;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{channel, Sender};
use std::sync::Arc;
use std::thread::JoinHandle;

/// One frame for the recording: its picture and its row of the track.
struct Entry {
    image: Arc<RgbImage>,
    timestamp_s: f64,
    shape: Option<Shape>,
    confidence: f32,
    fit: Option<FitColumns>,
}

/// What a finished recording holds.
#[derive(Clone, Debug, PartialEq)]
pub struct Recorded {
    pub mp4: PathBuf,
    pub csv: PathBuf,
    pub frames: usize,
}

/// A recording under way.
pub struct Recorder {
    tx: Option<Sender<Entry>>,
    thread: Option<JoinHandle<Result<Recorded>>>,
    /// The first frame's timestamp: the recording starts at 0.
    start_s: Option<f64>,
}

/// The track CSV written beside a recording `clip.mp4`: `clip.csv`.
pub fn track_path(mp4: &Path) -> PathBuf {
    mp4.with_extension("csv")
}

impl Recorder {
    /// Creates `mp4` and its track CSV ([`track_path`]) for `width` x `height` frames at about
    /// `fps`; `k`: the fit's basis count (the CSV's 3D columns), None without a fit.
    pub fn start(
        mp4: &Path,
        width: u32,
        height: u32,
        fps: f64,
        k: Option<usize>,
    ) -> Result<Recorder> {
        let csv = track_path(mp4);
        if csv == mp4 {
            return Err(Error::Invalid(format!(
                "{}: a recording is written as .mp4 beside its track .csv",
                mp4.display()
            )));
        }
        let mut video = Mp4Writer::create(mp4, width, height, fps)?;
        // Created now, so that a path that cannot be written is an error before recording.
        std::fs::write(mp4, b"").map_err(|e| Error::io(mp4, e))?;
        let file = std::fs::File::create(&csv).map_err(|e| Error::io(&csv, e))?;
        let mut rows =
            TrackWriter::new(std::io::BufWriter::new(file), k).map_err(|e| Error::io(&csv, e))?;
        let (tx, rx) = channel::<Entry>();
        let (mp4, csv_path) = (mp4.to_path_buf(), csv.clone());
        let thread = std::thread::Builder::new()
            .name("facetrace-record".into())
            .spawn(move || {
                let mut frames = 0;
                for e in rx {
                    video.write_frame_at(&e.image, e.timestamp_s)?;
                    rows.write(
                        frames,
                        e.timestamp_s,
                        e.shape.as_ref(),
                        e.confidence,
                        e.fit.as_ref(),
                    )
                    .map_err(|err| Error::io(&csv_path, err))?;
                    frames += 1;
                }
                rows.finish().map_err(|err| Error::io(&csv_path, err))?;
                video.finish()?;
                Ok(Recorded {
                    mp4,
                    csv: csv_path,
                    frames,
                })
            })
            .map_err(|e| Error::Invalid(format!("cannot start the recording thread: {e}")))?;
        Ok(Recorder {
            tx: Some(tx),
            thread: Some(thread),
            start_s: None,
        })
    }

    /// Adds a tracked frame (in order). False once the recording has failed: [`finish`]
    /// says why.
    ///
    /// [`finish`]: Self::finish
    pub fn add(&mut self, image: Arc<RgbImage>, r: &FrameResult) -> bool {
        let start = *self.start_s.get_or_insert(r.timestamp_s);
        let entry = Entry {
            image,
            timestamp_s: r.timestamp_s - start,
            shape: r.track.shape,
            confidence: r.track.confidence,
            fit: r.fit.as_ref().map(FitColumns::from),
        };
        self.tx.as_ref().is_some_and(|tx| tx.send(entry).is_ok())
    }

    /// Writes out what is still queued and closes both files.
    pub fn finish(mut self) -> Result<Recorded> {
        self.tx = None;
        match self.thread.take().map(|t| t.join()) {
            Some(Ok(r)) => r,
            _ => Err(Error::Invalid(
                "the recording thread stopped in a panic".into(),
            )),
        }
    }
}

impl Drop for Recorder {
    /// A recording dropped unfinished is still written out.
    fn drop(&mut self) {
        self.tx = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
