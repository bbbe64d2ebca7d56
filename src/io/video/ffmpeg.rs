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
//!
//! Damage: FFmpeg's decoders conceal what they can; a packet they refuse is passed over, and the
//! frames that never come out (known by their timestamps) are reported, each run as one
//! [`crate::Error::Damaged`].

use std::path::Path;
use std::sync::Once;

use ff::format::Pixel;
use ff::software::scaling::{self, Flags};
use ffmpeg_next as ff;
use image::RgbImage;

use super::{
    check_dimensions, check_seek, fps_from_timestamps, next_stepped, video_err, Backend, Frame,
    FrameSource, Output, Stepped, VideoInfo,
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
    /// The frame count: those demuxed, and those the header declares past them (lost).
    frames: usize,
    tail_damage: Option<String>,
    out: Output,
    pos: usize,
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
        // Frames the header declares past the last one demuxed: lost to a cut or to damage of
        // the container (a cut file ends cleanly at EOF for the demuxer). At least one where
        // the container is damaged.
        let scanned_s = (last_end - t0) as f64 * time_base;
        let declared_s = format_duration as f64 / ff::ffi::AV_TIME_BASE as f64;
        let tail = if declared_frames > 0 && (declared_frames as usize) > pts.len() {
            tail_damage.get_or_insert_with(|| {
                format!(
                    "the stream ends after {} of the {declared_frames} frames its header \
                     declares: the file is truncated",
                    pts.len()
                )
            });
            declared_frames as usize - pts.len()
        } else if format_duration > 0 && declared_s - scanned_s > 1.0 + 2.0 / fps {
            tail_damage.get_or_insert_with(|| {
                format!(
                    "the stream ends at {scanned_s:.2} s but its header declares \
                     {declared_s:.2} s: the file is truncated"
                )
            });
            ((declared_s - scanned_s) * fps).round() as usize
        } else {
            tail_damage.is_some() as usize
        };
        let n = pts.len() + tail;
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
            frames: n,
            tail_damage,
            out: Output::default(),
            pos: 0,
            eof_sent: false,
            ended: false,
            frame: ff::frame::Video::empty(),
            packet,
        };
        src.seek_to_pts(t0, 0)?;
        Ok(src)
    }

    /// Restarts demuxing at keyframe `key`; the next frame wanted is `index`.
    fn seek_to_pts(&mut self, key: i64, index: usize) -> Result<()> {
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
        self.out.reset(index);
        self.eof_sent = false;
        self.ended = false;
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

    /// The display index of a timestamp; `fallback` where it is not one of the stream's.
    fn index_of(&self, pts: Option<i64>, fallback: usize) -> usize {
        pts.and_then(|t| self.pts.binary_search(&t).ok())
            .unwrap_or(fallback)
    }

    /// One step of the decode loop: takes a frame out of the decoder or feeds it a packet.
    fn step(&mut self) {
        match self.decoder.receive_frame(&mut self.frame) {
            Ok(()) => {
                let index = self.index_of(self.frame.timestamp(), self.out.next());
                if !self.out.wants(index) {
                    return;
                }
                match self.convert() {
                    Ok(rgb) => {
                        let timestamp_s = self
                            .timestamp_s(index)
                            .unwrap_or(index as f64 / self.info.fps);
                        self.out.frame(Frame {
                            index,
                            timestamp_s,
                            rgb,
                        });
                    }
                    Err(m) => self.out.complain(index, format!("frame {index}: {m}")),
                }
                return;
            }
            Err(ff::Error::Eof) => {
                self.end();
                return;
            }
            Err(ff::Error::Other { errno }) if errno == ff::error::EAGAIN => {}
            // A frame the decoder gave up on: the frames never handed out are reported.
            Err(e) => {
                let at = self.out.next();
                self.out
                    .complain(at, format!("decoder error after frame {at}: {e}"));
            }
        }
        if self.eof_sent {
            // The decoder wants input after EOF: nothing more will come.
            self.end();
            return;
        }
        match self.packet.read(&mut self.input) {
            Ok(()) => {
                if self.packet.stream() != self.stream {
                    return;
                }
                if let Err(e) = self.decoder.send_packet(&self.packet) {
                    // Passed over: its frame is reported when the next one comes out.
                    let at = self.index_of(self.packet.pts(), self.out.next());
                    self.out
                        .complain(at, format!("the packet of frame {at} is damaged: {e}"));
                }
            }
            Err(e) => {
                if e != ff::Error::Eof && self.tail_damage.is_none() {
                    self.tail_damage =
                        Some(format!("read error after frame {}: {e}", self.out.next()));
                }
                self.eof_sent = true;
                let _ = self.decoder.send_eof();
            }
        }
    }

    /// Reports the frames that never came out, those of the packets read first, then those the
    /// header declares past them (explained by the damage found while opening), and ends the
    /// stream.
    fn end(&mut self) {
        self.out.missing_until(self.pts.len());
        if let Some(m) = self.tail_damage.clone() {
            self.out.complain(self.pts.len(), m);
        }
        self.out.missing_until(self.frames);
        self.ended = true;
    }
}

impl Stepped for FfmpegSource {
    fn decode_more(&mut self) {
        self.step();
    }

    fn parts(&mut self) -> (&mut Output, &mut usize, bool) {
        (&mut self.out, &mut self.pos, self.ended)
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
        next_stepped(self)
    }

    fn seek(&mut self, index: usize) -> Result<()> {
        check_seek(&self.info.path, index, self.frames)?;
        self.pos = index;
        if index >= self.pts.len() {
            // At the end, or in the frames lost after the last packet: nothing to decode.
            self.out.reset(index);
            self.end();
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
        self.seek_to_pts(key, index)
    }
}

/// An MP4 read natively until damage costs it frames, then through FFmpeg from the first frame
/// lost on. OpenH264 loses every B-frame predicted from a concealed picture up to the next IDR
/// frame (damaged franck.mp4: 1,852 of 4,800 frames); FFmpeg conceals them (20 lost). Frames
/// lost because the file is cut short are lost to either.
pub(crate) struct Mp4Fallback {
    native: super::mp4::Mp4Source,
    ffmpeg: Option<FfmpegSource>,
    /// FFmpeg could not take over once: it is not asked again.
    refused: bool,
}

impl Mp4Fallback {
    pub fn new(native: super::mp4::Mp4Source) -> Mp4Fallback {
        Mp4Fallback {
            native,
            ffmpeg: None,
            refused: false,
        }
    }

    /// FFmpeg positioned at frame `index`, if it reads the file with the same frames.
    fn take_over(&mut self, index: usize) -> Option<&mut FfmpegSource> {
        if self.ffmpeg.is_none() && !self.refused {
            let info = self.native.info();
            let ffmpeg = FfmpegSource::open(&info.path).ok().filter(|f| {
                (f.frames, f.info.width, f.info.height)
                    == (info.frame_count.unwrap_or(0), info.width, info.height)
            });
            self.ffmpeg = ffmpeg.and_then(|mut f| f.seek(index).is_ok().then_some(f));
            self.refused = self.ffmpeg.is_none();
        }
        self.ffmpeg.as_mut()
    }
}

impl FrameSource for Mp4Fallback {
    fn info(&self) -> &VideoInfo {
        match &self.ffmpeg {
            Some(f) => f.info(),
            None => self.native.info(),
        }
    }

    fn timestamp_s(&self, index: usize) -> Option<f64> {
        self.native.timestamp_s(index)
    }

    fn position(&self) -> usize {
        match &self.ffmpeg {
            Some(f) => f.position(),
            None => self.native.position(),
        }
    }

    fn next_frame(&mut self) -> Result<Option<Frame>> {
        if let Some(f) = &mut self.ffmpeg {
            return f.next_frame();
        }
        match self.native.next_frame() {
            Err(crate::Error::Damaged { path, damage })
                if damage.frames.start < self.native.first_frame_cut_off() =>
            {
                match self.take_over(damage.frames.start) {
                    // Lost to FFmpeg too: OpenH264's reason is often the more telling one.
                    Some(f) => match f.next_frame() {
                        Err(crate::Error::Damaged {
                            path,
                            damage: mut d,
                        }) if d.frames.start == damage.frames.start => {
                            d.reason = format!("{}; OpenH264: {}", d.reason, damage.reason);
                            Err(crate::Error::Damaged { path, damage: d })
                        }
                        other => other,
                    },
                    None => Err(crate::Error::Damaged { path, damage }),
                }
            }
            other => other,
        }
    }

    fn seek(&mut self, index: usize) -> Result<()> {
        match &mut self.ffmpeg {
            Some(f) => f.seek(index),
            None => self.native.seek(index),
        }
    }
}
