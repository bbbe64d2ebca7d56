//! Animated GIF, through the `gif` crate; frames are composited onto the logical screen.
//!
//! Opening scans the frame headers without decompressing (count and delays); decoding keeps one
//! canvas. GIF has no keyframes, so seeking decodes from the first frame. The canvas starts
//! black and "restore to background" clears to black (transparency has no meaning in RGB).
//!
//! A frame whose pixels cannot be decoded is lost: the decoder starts again past it and the next
//! frame is drawn on the canvas as it was before. Damage to the block structure itself hides
//! how many frames follow, so it ends the stream after the frames before it.

use std::fs::File;
use std::io::BufReader;
use std::path::Path;

use gif::{ColorOutput, DecodeOptions, DisposalMethod};
use image::RgbImage;

use super::{
    check_dimensions, check_seek, damaged, fps_from_timestamps, video_err, Backend, Frame,
    FrameSource, VideoInfo,
};
use crate::error::{Error, Result};

/// Delays under 20 ms mean "as fast as possible"; players (and FFmpeg) show them at 100 ms.
fn effective_delay_cs(d: u16) -> u16 {
    if d < 2 {
        10
    } else {
        d
    }
}

pub struct GifSource {
    info: VideoInfo,
    timestamps: Vec<f64>,
    tail_damage: Option<String>,
    decoder: Option<gif::Decoder<BufReader<File>>>,
    /// RGB canvas of the logical screen.
    canvas: Vec<u8>,
    /// Disposal of the frame last drawn, applied before the next one.
    dispose: Option<(DisposalMethod, [u32; 4])>,
    saved: Vec<u8>,
    /// Frames composited so far by `decoder`.
    decoded: usize,
    pos: usize,
    failed: bool,
}

fn options(scan: bool) -> DecodeOptions {
    let mut o = DecodeOptions::new();
    o.set_color_output(ColorOutput::RGBA);
    o.skip_frame_decoding(scan);
    o
}

impl GifSource {
    pub fn open(path: &Path) -> Result<GifSource> {
        let file = File::open(path).map_err(|e| Error::io(path, e))?;
        let mut scan = options(true)
            .read_info(BufReader::new(file))
            .map_err(|e| video_err(path, format!("GIF header unreadable: {e}")))?;
        let (w, h) = (scan.width() as u32, scan.height() as u32);
        check_dimensions(path, w, h)?;
        let mut timestamps = Vec::new();
        let mut t_cs = 0u64;
        let mut tail_damage = None;
        loop {
            // With skip_frame_decoding this reads the descriptor and skips the LZW data.
            match scan.read_next_frame() {
                Ok(Some(f)) => {
                    timestamps.push(t_cs as f64 / 100.0);
                    t_cs += effective_delay_cs(f.delay) as u64;
                }
                Ok(None) => break,
                Err(e) => {
                    tail_damage = Some(format!(
                        "GIF data damaged after frame {}: {e}",
                        timestamps.len()
                    ));
                    break;
                }
            }
        }
        if timestamps.is_empty() && tail_damage.is_none() {
            return Err(video_err(path, "GIF holds no frames"));
        }
        let fps = fps_from_timestamps(&timestamps, 10.0);
        let mut s = GifSource {
            info: VideoInfo {
                path: path.to_path_buf(),
                container: "GIF".into(),
                codec: "GIF (LZW, palette)".into(),
                backend: Backend::Native,
                width: w,
                height: h,
                fps,
                frame_count: Some(timestamps.len()),
            },
            timestamps,
            tail_damage,
            decoder: None,
            canvas: Vec::new(),
            dispose: None,
            saved: Vec::new(),
            decoded: 0,
            pos: 0,
            failed: false,
        };
        s.restart()?;
        Ok(s)
    }

    /// A new decoder at the first frame.
    fn reopen(&mut self) -> Result<gif::Decoder<BufReader<File>>> {
        let path = &self.info.path;
        let file = File::open(path).map_err(|e| Error::io(path, e))?;
        options(false)
            .read_info(BufReader::new(file))
            .map_err(|e| video_err(path, format!("GIF header unreadable: {e}")))
    }

    fn restart(&mut self) -> Result<()> {
        self.decoder = Some(self.reopen()?);
        let (w, h) = (self.info.width as usize, self.info.height as usize);
        self.canvas.clear();
        self.canvas.resize(w * h * 3, 0);
        self.dispose = None;
        self.decoded = 0;
        self.failed = false;
        Ok(())
    }

    /// Goes on after damaged frame `k`: a new decoder passes over frames 0..=k without
    /// decoding them, and the canvas stays as it was before frame `k`.
    fn skip_past(&mut self, k: usize) -> std::result::Result<(), String> {
        let mut dec = self.reopen().map_err(|e| e.to_string())?;
        for i in 0..=k {
            match dec.next_frame_info() {
                Ok(Some(_)) => {}
                Ok(None) => return Err(format!("GIF ended at frame {i} while skipping damage")),
                Err(e) => return Err(format!("GIF frame {i} is unreadable: {e}")),
            }
        }
        self.decoder = Some(dec);
        self.decoded = k + 1;
        Ok(())
    }

    /// Composites the next frame onto the canvas; `false` at the end.
    fn advance(&mut self) -> std::result::Result<bool, String> {
        let (cw, ch) = (self.info.width, self.info.height);
        if let Some((method, [l, t, fw, fh])) = self.dispose.take() {
            match method {
                DisposalMethod::Background => {
                    for y in t..(t + fh).min(ch) {
                        for x in l..(l + fw).min(cw) {
                            let i = (y * cw + x) as usize * 3;
                            self.canvas[i..i + 3].fill(0);
                        }
                    }
                }
                DisposalMethod::Previous => self.canvas.copy_from_slice(&self.saved),
                _ => {}
            }
        }
        let dec = self.decoder.as_mut().ok_or("GIF decoder is closed")?;
        let frame = match dec.read_next_frame() {
            Ok(Some(f)) => f,
            Ok(None) => return Ok(false),
            Err(e) => return Err(format!("GIF frame {} is damaged: {e}", self.decoded)),
        };
        let (l, t, fw, fh) = (
            frame.left as u32,
            frame.top as u32,
            frame.width as u32,
            frame.height as u32,
        );
        if frame.buffer.len() < (fw * fh * 4) as usize {
            return Err(format!("GIF frame {} has short pixel data", self.decoded));
        }
        if frame.dispose == DisposalMethod::Previous {
            self.saved.clone_from(&self.canvas);
        }
        for y in 0..fh {
            let cy = t + y;
            if cy >= ch {
                break;
            }
            for x in 0..fw {
                let cx = l + x;
                if cx >= cw {
                    break;
                }
                let s = ((y * fw + x) * 4) as usize;
                let px = &frame.buffer[s..s + 4];
                // Transparent pixels leave the canvas as it was.
                if px[3] != 0 {
                    let d = ((cy * cw + cx) * 3) as usize;
                    self.canvas[d..d + 3].copy_from_slice(&px[..3]);
                }
            }
        }
        self.dispose = Some((frame.dispose, [l, t, fw, fh]));
        self.decoded += 1;
        Ok(true)
    }
}

impl FrameSource for GifSource {
    fn info(&self) -> &VideoInfo {
        &self.info
    }

    fn timestamp_s(&self, index: usize) -> Option<f64> {
        self.timestamps.get(index).copied()
    }

    fn position(&self) -> usize {
        self.pos
    }

    fn next_frame(&mut self) -> Result<Option<Frame>> {
        if self.failed {
            return Ok(None);
        }
        if self.pos >= self.timestamps.len() {
            self.failed = true;
            return match self.tail_damage.clone() {
                Some(m) => Err(video_err(&self.info.path, m)),
                None => Ok(None),
            };
        }
        while self.decoded <= self.pos {
            let k = self.decoded;
            let fatal = match self.advance() {
                Ok(true) => continue,
                Ok(false) => format!("GIF ended after {k} frames"),
                Err(m) => match self.skip_past(k) {
                    // A frame before the one asked for (after a seek) is only left undrawn.
                    Ok(()) if k < self.pos => continue,
                    Ok(()) => {
                        self.pos = k + 1;
                        return Err(damaged(&self.info.path, k..k + 1, m));
                    }
                    Err(skip) => format!("{m}; {skip}"),
                },
            };
            self.failed = true;
            return Err(video_err(&self.info.path, fatal));
        }
        let index = self.pos;
        self.pos += 1;
        let rgb = RgbImage::from_raw(self.info.width, self.info.height, self.canvas.clone())
            .expect("canvas matches size");
        Ok(Some(Frame {
            index,
            timestamp_s: self.timestamps[index],
            rgb,
        }))
    }

    fn seek(&mut self, index: usize) -> Result<()> {
        let n = self.timestamps.len();
        check_seek(&self.info.path, index, n)?;
        // Compositing depends on every earlier frame: going back means starting over.
        if index < self.decoded || self.failed {
            self.restart()?;
        }
        self.pos = index;
        Ok(())
    }
}
