//! Every other container and codec, through the system FFmpeg (ffmpeg-next; feature `ffmpeg`).
//!
//! Debian packages needed to build (FFmpeg 5.1 on bookworm; ffmpeg-next 9 binds it):
//!   apt-get install -y libavcodec-dev libavformat-dev libavutil-dev libswscale-dev \
//!     libswresample-dev libavfilter-dev libavdevice-dev libclang-dev pkg-config
//! and at run time the matching libav* shared libraries (pulled in by the -dev packages).
//!
//! Opening demuxes the whole video stream once without decoding (milliseconds): that gives the
//! exact frame count, every presentation timestamp and the keyframes, which WebM does not store
//! up front. Decoding is single-threaded, so speed numbers compare with the native paths.

use std::collections::VecDeque;
use std::path::Path;
use std::sync::Once;

use ff::format::Pixel;
use ff::software::scaling::{self, Flags};
use ffmpeg_next as ff;
use image::RgbImage;

use super::{
    check_dimensions, check_seek, fps_from_timestamps, video_err, Backend, Frame, FrameSource,
    VideoInfo,
};
use crate::error::Result;

fn init() {
    static INIT: Once = Once::new();
    INIT.call_once(|| {
        // Errors come back to us as values; FFmpeg's own warnings would only clutter the terminal.
        let _ = ff::init();
        ff::log::set_level(ff::log::Level::Fatal);
    });
}

/// swscale context owned by one source.
struct Scaler(scaling::Context);
// SAFETY: an SwsContext has no thread affinity; it is only ever used through `&mut self` of the
// one source that owns it, so moving it to another thread is sound.
unsafe impl Send for Scaler {}

pub struct FfmpegSource {
    info: VideoInfo,
    input: ff::format::context::Input,
    stream: usize,
    decoder: ff::decoder::Video,
    scaler: Option<(Scaler, Pixel, u32, u32)>,
    time_base: f64,
    /// Presentation timestamps of every packet of the stream, sorted (display order).
    pts: Vec<i64>,
    /// Keyframe packet timestamps, sorted.
    key_pts: Vec<i64>,
    tail_damage: Option<String>,
    next_index: usize,
    skip_until: usize,
    pos: usize,
    pending: VecDeque<Frame>,
    pending_err: Option<String>,
    eof_sent: bool,
    ended: bool,
    frame: ff::frame::Video,
    packet: ff::Packet,
}

fn ff_err(path: &Path, what: &str, e: ff::Error) -> crate::Error {
    video_err(path, format!("{what}: {e}"))
}

impl FfmpegSource {
    pub fn open(path: &Path) -> Result<FfmpegSource> {
        init();
        let mut input =
            ff::format::input(path).map_err(|e| ff_err(path, "FFmpeg cannot open it", e))?;
        let st = input
            .streams()
            .best(ff::media::Type::Video)
            .ok_or_else(|| video_err(path, "no video stream"))?;
        let stream = st.index();
        let tb = st.time_base();
        let time_base = tb.numerator() as f64 / tb.denominator().max(1) as f64;
        let declared_frames = st.frames();
        let rate = st.avg_frame_rate();
        let mut ctx = ff::codec::context::Context::from_parameters(st.parameters())
            .map_err(|e| ff_err(path, "unusable codec parameters", e))?;
        ctx.set_threading(ff::threading::Config {
            kind: ff::threading::Type::Frame,
            count: 1,
            ..Default::default()
        });
        let decoder = ctx
            .decoder()
            .video()
            .map_err(|e| ff_err(path, "no FFmpeg decoder for this video", e))?;
        let (w, h) = (decoder.width(), decoder.height());
        check_dimensions(path, w, h)?;
        let codec = decoder
            .codec()
            .map(|c| format!("{} ({})", c.description(), c.name()))
            .unwrap_or_else(|| format!("{:?}", decoder.id()));
        let container = format!(
            "{} (FFmpeg {})",
            input.format().description(),
            input.format().name()
        );
        let format_duration = input.duration();

        // Demux-only pass: count, timestamps, keyframes.
        let mut pts = Vec::new();
        let mut key_pts = Vec::new();
        let mut tail_damage = None;
        let mut packet = ff::Packet::empty();
        let mut last_end = i64::MIN;
        loop {
            match packet.read(&mut input) {
                Ok(()) => {
                    if packet.stream() != stream {
                        continue;
                    }
                    let Some(t) = packet.pts().or(packet.dts()) else {
                        continue;
                    };
                    pts.push(t);
                    if packet.is_key() {
                        key_pts.push(t);
                    }
                    last_end = last_end.max(t + packet.duration().max(0));
                }
                Err(ff::Error::Eof) => break,
                Err(e) => {
                    tail_damage =
                        Some(format!("container damaged after {} frames: {e}", pts.len()));
                    break;
                }
            }
        }
        pts.sort_unstable();
        key_pts.sort_unstable();
        if pts.is_empty() {
            return Err(video_err(
                path,
                tail_damage.unwrap_or_else(|| "the video stream holds no frames".into()),
            ));
        }
        let t0 = pts[0];
        let ts: Vec<f64> = pts.iter().map(|&p| (p - t0) as f64 * time_base).collect();
        let fps = if rate.numerator() > 0 && rate.denominator() > 0 {
            rate.numerator() as f64 / rate.denominator() as f64
        } else {
            fps_from_timestamps(&ts, 25.0)
        };
        if tail_damage.is_none() {
            // A cut file ends cleanly at EOF for the demuxer; the header still says how long
            // it should be.
            if declared_frames > 0 && (declared_frames as usize) > pts.len() {
                tail_damage = Some(format!(
                    "the stream ends after {} of the {declared_frames} frames its header \
                     declares: the file is truncated",
                    pts.len()
                ));
            } else if format_duration > 0 {
                let declared_s = format_duration as f64 / ff::ffi::AV_TIME_BASE as f64;
                let scanned_s = (last_end - t0) as f64 * time_base;
                if declared_s - scanned_s > 1.0 + 2.0 / fps {
                    tail_damage = Some(format!(
                        "the stream ends at {scanned_s:.2} s but its header declares \
                         {declared_s:.2} s: the file is truncated"
                    ));
                }
            }
        }
        let n = pts.len();
        let mut src = FfmpegSource {
            info: VideoInfo {
                path: path.to_path_buf(),
                container,
                codec,
                backend: Backend::Ffmpeg,
                width: w,
                height: h,
                fps,
                frame_count: Some(n),
            },
            input,
            stream,
            decoder,
            scaler: None,
            time_base,
            pts,
            key_pts,
            tail_damage,
            next_index: 0,
            skip_until: 0,
            pos: 0,
            pending: VecDeque::new(),
            pending_err: None,
            eof_sent: false,
            ended: false,
            frame: ff::frame::Video::empty(),
            packet,
        };
        src.seek_to_pts(t0, 0)?;
        Ok(src)
    }

    fn seek_to_pts(&mut self, key: i64, first_index: usize) -> Result<()> {
        // SAFETY: plain FFI call on the live format context we own.
        let ret = unsafe {
            ff::ffi::av_seek_frame(
                self.input.as_mut_ptr(),
                self.stream as i32,
                key,
                ff::ffi::AVSEEK_FLAG_BACKWARD,
            )
        };
        if ret < 0 {
            return Err(ff_err(&self.info.path, "seek failed", ff::Error::from(ret)));
        }
        self.decoder.flush();
        self.pending.clear();
        self.pending_err = None;
        self.eof_sent = false;
        self.ended = false;
        self.next_index = first_index;
        Ok(())
    }

    fn convert(&mut self) -> std::result::Result<RgbImage, String> {
        let (w, h, fmt) = (self.frame.width(), self.frame.height(), self.frame.format());
        if (w, h) != (self.info.width, self.info.height) {
            return Err(format!(
                "frame is {w}x{h} but the stream is {}x{}",
                self.info.width, self.info.height
            ));
        }
        let stale =
            !matches!(&self.scaler, Some((_, f, sw, sh)) if *f == fmt && *sw == w && *sh == h);
        if stale {
            let ctx = scaling::Context::get(fmt, w, h, Pixel::RGB24, w, h, Flags::BILINEAR)
                .map_err(|e| format!("no conversion from {fmt:?} to RGB: {e}"))?;
            self.scaler = Some((Scaler(ctx), fmt, w, h));
        }
        let mut rgb = ff::frame::Video::empty();
        let (scaler, ..) = self.scaler.as_mut().expect("scaler was just set");
        scaler
            .0
            .run(&self.frame, &mut rgb)
            .map_err(|e| format!("pixel conversion failed: {e}"))?;
        let (wu, hu) = (w as usize, h as usize);
        let stride = rgb.stride(0);
        let data = rgb.data(0);
        let mut out = Vec::with_capacity(wu * hu * 3);
        for y in 0..hu {
            out.extend_from_slice(&data[y * stride..y * stride + wu * 3]);
        }
        Ok(RgbImage::from_raw(w, h, out).expect("buffer matches size"))
    }

    /// One step of the decode loop: takes a frame out of the decoder or feeds it a packet.
    fn step(&mut self) {
        match self.decoder.receive_frame(&mut self.frame) {
            Ok(()) => {
                let index = self
                    .frame
                    .timestamp()
                    .and_then(|t| self.pts.binary_search(&t).ok())
                    .unwrap_or(self.next_index);
                self.next_index = index + 1;
                if index < self.skip_until {
                    return;
                }
                match self.convert() {
                    Ok(rgb) => {
                        let timestamp_s = self
                            .timestamp_s(index)
                            .unwrap_or(index as f64 / self.info.fps);
                        self.pending.push_back(Frame {
                            index,
                            timestamp_s,
                            rgb,
                        });
                    }
                    Err(m) => self.fail(format!("frame {index}: {m}")),
                }
                return;
            }
            Err(ff::Error::Eof) => {
                self.ended = true;
                if let Some(m) = self.tail_damage.clone() {
                    self.pending_err = Some(m);
                } else if self.next_index < self.pts.len() && self.skip_until < self.pts.len() {
                    self.pending_err = Some(format!(
                        "the stream ended after {} of {} frames (damaged data)",
                        self.next_index,
                        self.pts.len()
                    ));
                }
                return;
            }
            Err(ff::Error::Other { errno }) if errno == ff::error::EAGAIN => {}
            Err(e) => {
                self.fail(format!(
                    "decoder error after frame {}: {e}",
                    self.next_index
                ));
                return;
            }
        }
        if self.eof_sent {
            // The decoder wants input after EOF: nothing more will come.
            self.ended = true;
            return;
        }
        match self.packet.read(&mut self.input) {
            Ok(()) => {
                if self.packet.stream() != self.stream {
                    return;
                }
                if let Err(e) = self.decoder.send_packet(&self.packet) {
                    self.fail(format!(
                        "frame data after frame {} is damaged: {e}",
                        self.next_index
                    ));
                }
            }
            Err(e) => {
                if e != ff::Error::Eof && self.tail_damage.is_none() {
                    self.tail_damage =
                        Some(format!("read error after frame {}: {e}", self.next_index));
                }
                self.eof_sent = true;
                let _ = self.decoder.send_eof();
            }
        }
    }

    /// Drains what the decoder still holds, then reports `msg`.
    fn fail(&mut self, msg: String) {
        let _ = self.decoder.send_eof();
        self.eof_sent = true;
        while self.decoder.receive_frame(&mut self.frame).is_ok() {
            let index = self.next_index;
            self.next_index += 1;
            if index >= self.skip_until {
                if let Ok(rgb) = self.convert() {
                    let timestamp_s = self.timestamp_s(index).unwrap_or(0.0);
                    self.pending.push_back(Frame {
                        index,
                        timestamp_s,
                        rgb,
                    });
                }
            }
        }
        // Damage found while opening (a cut file) explains most decode failures at the end.
        self.pending_err = Some(match &self.tail_damage {
            Some(t) => format!("{msg}; {t}"),
            None => msg,
        });
        self.ended = true;
    }
}

impl FrameSource for FfmpegSource {
    fn info(&self) -> &VideoInfo {
        &self.info
    }

    fn timestamp_s(&self, index: usize) -> Option<f64> {
        self.pts
            .get(index)
            .map(|&p| (p - self.pts[0]) as f64 * self.time_base)
    }

    fn position(&self) -> usize {
        self.pos
    }

    fn next_frame(&mut self) -> Result<Option<Frame>> {
        loop {
            if let Some(f) = self.pending.pop_front() {
                self.pos = f.index + 1;
                return Ok(Some(f));
            }
            if let Some(m) = self.pending_err.take() {
                return Err(video_err(&self.info.path, m));
            }
            if self.ended {
                return Ok(None);
            }
            self.step();
        }
    }

    fn seek(&mut self, index: usize) -> Result<()> {
        let n = self.pts.len();
        check_seek(&self.info.path, index, n)?;
        self.pos = index;
        self.skip_until = index;
        if index == n {
            self.pending.clear();
            self.pending_err = None;
            self.ended = true;
            return Ok(());
        }
        let target = self.pts[index];
        let key = self
            .key_pts
            .iter()
            .rev()
            .find(|&&k| k <= target)
            .copied()
            .unwrap_or(self.pts[0]);
        let first = self.pts.partition_point(|&p| p < key);
        self.seek_to_pts(key, first)
    }
}
