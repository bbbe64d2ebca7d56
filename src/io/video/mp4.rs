//! MP4/H.264: re_mp4 parses the index, OpenH264 decodes (Baseline, Main and High, B-frames
//! included).
//!
//! re_mp4 trusts the counts it reads, so before handing it a file we walk the box tree ourselves:
//! every box must fit inside its parent and the total sample count must be plausible for the
//! file's size. Otherwise a few forged bytes could make it build a list of billions of samples.
//! Its remaining panics and OpenH264's are caught (without the panic message reaching stderr),
//! and the decoder is dropped after one.

use std::cell::Cell;
use std::collections::VecDeque;
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};

use image::RgbImage;
use openh264::decoder::{DecodedYUV, Decoder, DecoderConfig, Flush};
use openh264::formats::YUVSource;
use openh264::OpenH264API;

use super::{
    check_dimensions, check_seek, fps_from_timestamps, video_err, Backend, Frame, FrameSource,
    VideoInfo,
};
use crate::error::{Error, Result};

/// At most this many samples over all tracks (about 46 hours at 24 fps).
const MAX_SAMPLES: u64 = 4_000_000;
/// A single compressed frame larger than this is treated as damage.
const MAX_SAMPLE_BYTES: u64 = 64 << 20;

pub(crate) enum OpenError {
    /// A valid MP4 whose video is not H.264 that OpenH264 decodes (the text names it).
    OtherCodec(String),
    Fatal(Error),
}

impl From<Error> for OpenError {
    fn from(e: Error) -> Self {
        OpenError::Fatal(e)
    }
}

#[derive(Clone, Copy)]
struct SampleRef {
    offset: u64,
    size: u64,
    is_sync: bool,
}

pub struct Mp4Source {
    info: VideoInfo,
    file: File,
    file_len: u64,
    /// Decode order.
    samples: Vec<SampleRef>,
    /// Display order, seconds.
    display_ts: Vec<f64>,
    /// For each decode-order sample, the smallest display index at or after it: what the decoder
    /// outputs first when started there (closed GOPs, as H.264 IDR frames guarantee).
    suffix_min_display: Vec<usize>,
    /// Decode-order indices of sync samples (IDR frames).
    sync: Vec<usize>,
    nal_len_size: usize,
    /// SPS and PPS from avcC as Annex B, fed before the first sample after each (re)start.
    param_sets: Vec<u8>,

    decoder: Option<Decoder>,
    need_params: bool,
    next_sample: usize,
    next_out: usize,
    skip_until: usize,
    pos: usize,
    pending: VecDeque<Frame>,
    pending_err: Option<Error>,
    ended: bool,
    sample_buf: Vec<u8>,
    packet: Vec<u8>,
}

impl Mp4Source {
    /// Opens an MP4 whose first video track is H.264 (8-bit 4:2:0).
    pub fn open(path: &Path) -> Result<Mp4Source> {
        match Self::open_inner(path) {
            Ok(s) => Ok(s),
            Err(OpenError::Fatal(e)) => Err(e),
            Err(OpenError::OtherCodec(c)) => Err(video_err(
                path,
                format!(
                    "MP4 with {c} video; this build decodes H.264 (8-bit 4:2:0) in MP4 natively \
                     and other codecs with `--features ffmpeg`"
                ),
            )),
        }
    }

    pub(crate) fn open_inner(path: &Path) -> std::result::Result<Mp4Source, OpenError> {
        let mut file = File::open(path).map_err(|e| Error::io(path, e))?;
        let file_len = file.metadata().map_err(|e| Error::io(path, e))?.len();
        let parse_len = scan_top_level(&mut file, file_len).map_err(|m| video_err(path, m))?;

        file.seek(SeekFrom::Start(0))
            .map_err(|e| Error::io(path, e))?;
        let reader = BufReader::new(file.try_clone().map_err(|e| Error::io(path, e))?);
        let parsed = quietly(|| re_mp4::Mp4::read(reader, parse_len));
        let mp4 = match parsed {
            Ok(Ok(m)) => m,
            Ok(Err(e)) => return Err(video_err(path, format!("MP4 index unreadable: {e}")).into()),
            Err(p) => {
                return Err(video_err(
                    path,
                    format!(
                        "MP4 index is inconsistent (parser panicked: {})",
                        panic_text(&*p)
                    ),
                )
                .into())
            }
        };

        let track = mp4
            .tracks()
            .values()
            .find(|t| t.kind == Some(re_mp4::TrackKind::Video))
            .ok_or_else(|| video_err(path, "MP4 has no video track"))?;
        let stsd = &track.trak(&mp4).mdia.minf.stbl.stsd.contents;
        let avc1 = match stsd {
            re_mp4::StsdBoxContent::Avc1(a) => a,
            re_mp4::StsdBoxContent::Hvc1(_) | re_mp4::StsdBoxContent::Hev1(_) => {
                return Err(OpenError::OtherCodec("H.265/HEVC".into()))
            }
            re_mp4::StsdBoxContent::Av01(_) => return Err(OpenError::OtherCodec("AV1".into())),
            re_mp4::StsdBoxContent::Vp08(_) => return Err(OpenError::OtherCodec("VP8".into())),
            re_mp4::StsdBoxContent::Vp09(_) => return Err(OpenError::OtherCodec("VP9".into())),
            _ => return Err(OpenError::OtherCodec("an unknown codec".into())),
        };
        let avcc = &avc1.avcc.contents;
        let profile = avcc.avc_profile_indication;
        let profile_name = match profile {
            66 if avcc.profile_compatibility & 0x40 != 0 => "Constrained Baseline",
            66 => "Baseline",
            77 => "Main",
            88 => "Extended",
            100 => "High",
            110 => "High 10",
            122 => "High 4:2:2",
            244 => "High 4:4:4",
            44 => "CAVLC 4:4:4",
            _ => "unknown profile",
        };
        if matches!(profile, 110 | 122 | 244 | 44) {
            // OpenH264 decodes 8-bit 4:2:0 only.
            return Err(OpenError::OtherCodec(format!("H.264 {profile_name}")));
        }
        let (width, height) = (avc1.width as u32, avc1.height as u32);
        check_dimensions(path, width, height)?;
        if avcc.sequence_parameter_sets.is_empty() || avcc.picture_parameter_sets.is_empty() {
            // avc3 streams carry them in-band; we still need at least the container's copy.
            return Err(video_err(path, "H.264 track has no SPS/PPS in its avcC box").into());
        }
        let mut param_sets = Vec::new();
        for nal in avcc
            .sequence_parameter_sets
            .iter()
            .chain(&avcc.picture_parameter_sets)
        {
            param_sets.extend_from_slice(&[0, 0, 0, 1]);
            param_sets.extend_from_slice(&nal.bytes);
        }

        if track.timescale == 0 {
            return Err(video_err(path, "video track has timescale 0").into());
        }
        let samples: Vec<SampleRef> = track
            .samples
            .iter()
            .map(|s| SampleRef {
                offset: s.offset,
                size: s.size,
                is_sync: s.is_sync,
            })
            .collect();
        let n = samples.len();
        // Display order is composition-time order; the decoder emits frames in that order.
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by_key(|&i| (track.samples[i].composition_timestamp, i));
        let mut display_of = vec![0usize; n];
        for (d, &i) in order.iter().enumerate() {
            display_of[i] = d;
        }
        let t0 = order
            .first()
            .map(|&i| track.samples[i].composition_timestamp)
            .unwrap_or(0);
        let display_ts: Vec<f64> = order
            .iter()
            .map(|&i| (track.samples[i].composition_timestamp - t0) as f64 / track.timescale as f64)
            .collect();
        let mut suffix_min_display = vec![0usize; n];
        let mut m = usize::MAX;
        for i in (0..n).rev() {
            m = m.min(display_of[i]);
            suffix_min_display[i] = m;
        }
        let sync: Vec<usize> = (0..n).filter(|&i| samples[i].is_sync).collect();
        let fps = fps_from_timestamps(&display_ts, 25.0);
        let codec = match track.codec_string(&mp4) {
            Some(c) => format!("H.264 {profile_name} ({c})"),
            None => format!("H.264 {profile_name}"),
        };

        Ok(Mp4Source {
            info: VideoInfo {
                path: path.to_path_buf(),
                container: "MP4".into(),
                codec,
                backend: Backend::Native,
                width,
                height,
                fps,
                frame_count: Some(n),
            },
            file,
            file_len,
            samples,
            display_ts,
            suffix_min_display,
            sync,
            nal_len_size: avcc.length_size_minus_one as usize + 1,
            param_sets,
            decoder: None,
            need_params: true,
            next_sample: 0,
            next_out: 0,
            skip_until: 0,
            pos: 0,
            pending: VecDeque::new(),
            pending_err: None,
            ended: n == 0,
            sample_buf: Vec::new(),
            packet: Vec::new(),
        })
    }

    fn path(&self) -> PathBuf {
        self.info.path.clone()
    }

    /// Feeds one sample to the decoder, or drains it at the end of the samples.
    fn step(&mut self) {
        let i = self.next_sample;
        if i >= self.samples.len() {
            self.finish(None);
            return;
        }
        let s = self.samples[i];
        let end = s.offset.saturating_add(s.size);
        if end > self.file_len {
            let msg = format!(
                "frame data of sample {i} (bytes {}..{end}) lies past the end of the file \
                 ({} bytes): the file is truncated",
                s.offset, self.file_len
            );
            self.finish(Some(video_err(&self.path(), msg)));
            return;
        }
        if s.size > MAX_SAMPLE_BYTES {
            let msg = format!("sample {i} claims {} bytes: damaged index", s.size);
            self.finish(Some(video_err(&self.path(), msg)));
            return;
        }
        self.sample_buf.resize(s.size as usize, 0);
        let read = self
            .file
            .seek(SeekFrom::Start(s.offset))
            .and_then(|_| self.file.read_exact(&mut self.sample_buf));
        if let Err(e) = read {
            self.finish(Some(Error::io(self.path(), e)));
            return;
        }
        self.packet.clear();
        if self.need_params {
            self.packet.extend_from_slice(&self.param_sets);
        }
        if let Err(m) = avcc_to_annexb(&self.sample_buf, self.nal_len_size, &mut self.packet) {
            let msg = format!("sample {i} is damaged: {m}");
            self.finish(Some(video_err(&self.path(), msg)));
            return;
        }
        if self.decoder.is_none() {
            let config = DecoderConfig::new().flush_after_decode(Flush::NoFlush);
            match Decoder::with_api_config(OpenH264API::from_source(), config) {
                Ok(d) => self.decoder = Some(d),
                Err(e) => {
                    let msg = format!("cannot start the H.264 decoder: {e}");
                    self.finish(Some(video_err(&self.path(), msg)));
                    return;
                }
            }
        }
        let (w, h) = (self.info.width, self.info.height);
        let convert = self.next_out >= self.skip_until;
        let dec = self.decoder.as_mut().expect("decoder was just created");
        let packet = &self.packet;
        let out = quietly(|| match dec.decode(packet) {
            Ok(Some(yuv)) => to_rgb(&yuv, w, h, convert).map(Some),
            Ok(None) => Ok(None),
            Err(e) => Err(format!("H.264 decoder error: {e}")),
        });
        self.next_sample += 1;
        match out {
            Ok(Ok(Some(img))) => {
                self.need_params = false;
                self.push(img);
            }
            Ok(Ok(None)) => self.need_params = false,
            Ok(Err(m)) => {
                let msg = format!("sample {i} is damaged: {m}");
                self.finish(Some(video_err(&self.path(), msg)));
            }
            Err(p) => {
                self.decoder = None;
                let msg = format!(
                    "sample {i} is damaged (decoder panicked: {})",
                    panic_text(&*p)
                );
                self.finish(Some(video_err(&self.path(), msg)));
            }
        }
    }

    fn push(&mut self, img: Option<RgbImage>) {
        let index = self.next_out;
        self.next_out += 1;
        if index < self.skip_until {
            return;
        }
        let timestamp_s = self.timestamp_s(index).unwrap_or_else(|| {
            // More pictures than samples (e.g. field pairs split oddly): extrapolate.
            let last = self.display_ts.last().copied().unwrap_or(0.0);
            last + (index + 1 - self.display_ts.len()) as f64 / self.info.fps
        });
        if let Some(rgb) = img {
            self.pending.push_back(Frame {
                index,
                timestamp_s,
                rgb,
            });
        }
    }

    /// Drains the decoder's reorder buffer, then records `err` (or a shortfall) to report after
    /// the drained frames.
    fn finish(&mut self, err: Option<Error>) {
        if let Some(mut dec) = self.decoder.take() {
            let (w, h) = (self.info.width, self.info.height);
            let skip_until = self.skip_until;
            let first = self.next_out;
            let out = quietly(|| -> std::result::Result<_, String> {
                let frames = dec
                    .flush_remaining()
                    .map_err(|e| format!("H.264 decoder error while draining: {e}"))?;
                frames
                    .iter()
                    .enumerate()
                    .map(|(k, yuv)| to_rgb(yuv, w, h, first + k >= skip_until))
                    .collect::<std::result::Result<Vec<_>, String>>()
            });
            match out {
                Ok(Ok(imgs)) => imgs.into_iter().for_each(|img| self.push(img)),
                Ok(Err(m)) if err.is_none() => {
                    self.pending_err = Some(video_err(&self.path(), m));
                }
                Ok(Err(_)) => {}
                Err(p) if err.is_none() => {
                    let msg = format!("decoder panicked while draining: {}", panic_text(&*p));
                    self.pending_err = Some(video_err(&self.path(), msg));
                }
                Err(_) => {}
            }
        }
        let n = self.samples.len();
        if err.is_some() {
            self.pending_err = err;
        } else if self.pending_err.is_none() && self.next_out < n {
            let msg = format!(
                "the stream ended after {} of {n} frames: {} samples gave no picture (damaged data)",
                self.next_out,
                n - self.next_out
            );
            self.pending_err = Some(video_err(&self.path(), msg));
        }
        self.ended = true;
    }
}

impl FrameSource for Mp4Source {
    fn info(&self) -> &VideoInfo {
        &self.info
    }

    fn timestamp_s(&self, index: usize) -> Option<f64> {
        self.display_ts.get(index).copied()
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
            if let Some(e) = self.pending_err.take() {
                return Err(e);
            }
            if self.ended {
                return Ok(None);
            }
            self.step();
        }
    }

    fn seek(&mut self, index: usize) -> Result<()> {
        let n = self.samples.len();
        check_seek(&self.info.path, index, n)?;
        self.decoder = None;
        self.pending.clear();
        self.pending_err = None;
        self.pos = index;
        self.skip_until = index;
        self.need_params = true;
        if index == n {
            self.ended = true;
            self.next_sample = n;
            self.next_out = n;
            return Ok(());
        }
        // The last keyframe whose decoding starts at or before the target.
        let start = self
            .sync
            .iter()
            .rev()
            .find(|&&k| self.suffix_min_display[k] <= index)
            .copied()
            .unwrap_or(0);
        self.next_sample = start;
        self.next_out = self.suffix_min_display[start];
        self.ended = false;
        Ok(())
    }
}

/// Length-prefixed NAL units (MP4) to start-code-prefixed ones (what OpenH264 reads).
fn avcc_to_annexb(
    sample: &[u8],
    len_size: usize,
    out: &mut Vec<u8>,
) -> std::result::Result<(), String> {
    let mut rest = sample;
    let mut nals = 0;
    while !rest.is_empty() {
        if rest.len() < len_size {
            return Err(format!(
                "{} stray bytes after the last NAL unit",
                rest.len()
            ));
        }
        let len = rest[..len_size]
            .iter()
            .fold(0usize, |acc, &b| (acc << 8) | b as usize);
        rest = &rest[len_size..];
        if len > rest.len() {
            return Err(format!(
                "NAL unit of {len} bytes but only {} bytes remain in the sample",
                rest.len()
            ));
        }
        if len > 0 {
            out.extend_from_slice(&[0, 0, 0, 1]);
            out.extend_from_slice(&rest[..len]);
            nals += 1;
        }
        rest = &rest[len..];
    }
    if nals == 0 {
        return Err("sample holds no NAL unit".into());
    }
    Ok(())
}

fn to_rgb(
    yuv: &DecodedYUV<'_>,
    w: u32,
    h: u32,
    convert: bool,
) -> std::result::Result<Option<RgbImage>, String> {
    let (dw, dh) = yuv.dimensions();
    if (dw, dh) != (w as usize, h as usize) {
        return Err(format!(
            "decoded picture is {dw}x{dh} but the container declares {w}x{h}"
        ));
    }
    if !convert {
        return Ok(None);
    }
    let mut buf = vec![0u8; dw * dh * 3];
    yuv.write_rgb8(&mut buf);
    Ok(RgbImage::from_raw(w, h, buf))
}

thread_local! {
    /// Set while [`quietly`] runs on this thread.
    static CATCHING: Cell<bool> = const { Cell::new(false) };
}

/// `catch_unwind` for the parser and decoder, whose panics on damaged files are expected and
/// become errors: the panic hook stays silent for them (the user sees the error, not a panic
/// message), while every other panic still reaches the previous hook.
fn quietly<R>(f: impl FnOnce() -> R) -> std::thread::Result<R> {
    static HOOK: std::sync::Once = std::sync::Once::new();
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !CATCHING.with(Cell::get) {
                previous(info);
            }
        }));
    });
    let was = CATCHING.with(|c| c.replace(true));
    let out = catch_unwind(AssertUnwindSafe(f));
    CATCHING.with(|c| c.set(was));
    out
}

pub(crate) fn panic_text(p: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = p.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = p.downcast_ref::<String>() {
        s.clone()
    } else {
        "unknown panic".into()
    }
}

fn be_u32(b: &[u8]) -> u32 {
    u32::from_be_bytes([b[0], b[1], b[2], b[3]])
}

fn be_u64(b: &[u8]) -> u64 {
    u64::from_be_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]])
}

/// Walks the top-level boxes. Returns the length to parse: the file length, or for a file cut
/// inside its media data the end that box claims (so re_mp4 accepts it and we report the
/// missing frames ourselves). Checks moov and moof boxes in depth.
fn scan_top_level(file: &mut File, file_len: u64) -> std::result::Result<u64, String> {
    let mut pos = 0u64;
    let mut samples = 0u64;
    let mut moov = false;
    let mut parse_len = file_len;
    while pos + 8 <= file_len {
        let mut hdr = [0u8; 16];
        let avail = (file_len - pos).min(16) as usize;
        file.seek(SeekFrom::Start(pos))
            .and_then(|_| file.read_exact(&mut hdr[..avail]))
            .map_err(|e| format!("read error at byte {pos}: {e}"))?;
        let typ = [hdr[4], hdr[5], hdr[6], hdr[7]];
        let (size, hlen) = match be_u32(&hdr) {
            0 => (file_len - pos, 8),
            1 if avail >= 16 => (be_u64(&hdr[8..]), 16),
            1 => {
                return Err(format!(
                    "box header at byte {pos} is cut short: file truncated"
                ))
            }
            s => (s as u64, 8),
        };
        if size < hlen {
            return Err(format!(
                "box '{}' at byte {pos} has impossible size {size}",
                fourcc(&typ)
            ));
        }
        let end = pos.saturating_add(size);
        if end > file_len {
            match &typ {
                b"moov" => {
                    return Err(format!(
                        "the index (moov box, {size} bytes at byte {pos}) is cut short at byte \
                         {file_len}: the file is truncated"
                    ))
                }
                // Keep the complete fragments before a cut one.
                b"moof" => parse_len = pos,
                _ => parse_len = end,
            }
            break;
        }
        if &typ == b"moov" || &typ == b"moof" {
            moov |= &typ == b"moov";
            let mut body = vec![0u8; (size - hlen) as usize];
            file.seek(SeekFrom::Start(pos + hlen))
                .and_then(|_| file.read_exact(&mut body))
                .map_err(|e| format!("read error at byte {pos}: {e}"))?;
            walk_boxes(&body, pos + hlen, 0, &mut samples)?;
            if samples > MAX_SAMPLES || samples > file_len / 4 + 16 {
                return Err(format!(
                    "the index declares {samples} samples, implausible for a {file_len}-byte file"
                ));
            }
        }
        pos = end;
    }
    if !moov {
        return Err(
            "no moov box (the MP4 index): the file is truncated or was never finished — MP4 \
             writers put the index last unless told to `faststart`"
                .into(),
        );
    }
    Ok(parse_len)
}

fn fourcc(t: &[u8; 4]) -> String {
    t.iter()
        .map(|&c| if c.is_ascii_graphic() { c as char } else { '?' })
        .collect()
}

/// Checks that every child box fits in its parent and adds up declared sample counts.
fn walk_boxes(
    data: &[u8],
    base: u64,
    depth: usize,
    samples: &mut u64,
) -> std::result::Result<(), String> {
    if depth > 16 {
        return Err(format!("boxes nested too deeply at byte {base}"));
    }
    let mut pos = 0usize;
    // Fewer than 8 bytes left is padding (some writers end lists with a zero word).
    while data.len() - pos >= 8 {
        let at = base + pos as u64;
        let b = &data[pos..];
        let typ = [b[4], b[5], b[6], b[7]];
        let (size, hlen) = match be_u32(b) {
            // "To the end of the file" is only meaningful at the top level; inside a container
            // re_mp4 would skip zero bytes and loop forever.
            0 => return Err(format!("box '{}' at byte {at} has size 0", fourcc(&typ))),
            1 if b.len() >= 16 => (be_u64(&b[8..]), 16usize),
            1 => return Err(format!("box header at byte {at} is cut short")),
            s => (s as u64, 8),
        };
        if size < hlen as u64 || size > b.len() as u64 {
            return Err(format!(
                "box '{}' at byte {at} claims {size} bytes but its parent has {} left",
                fourcc(&typ),
                b.len()
            ));
        }
        let body = &b[hlen..size as usize];
        let body_at = at + hlen as u64;
        match &typ {
            b"moov" | b"trak" | b"mdia" | b"minf" | b"stbl" | b"dinf" | b"edts" | b"mvex"
            | b"moof" | b"traf" | b"udta" | b"ilst" => {
                walk_boxes(body, body_at, depth + 1, samples)?
            }
            // ISO meta has version/flags before its children, QuickTime's does not.
            b"meta" if body.len() >= 8 => {
                let skip = if &body[4..8] == b"hdlr" { 0 } else { 4 };
                walk_boxes(&body[skip..], body_at + skip as u64, depth + 1, samples)?
            }
            // Sample descriptions: 8 bytes of header fields, then entries.
            b"stsd" if body.len() >= 8 => walk_boxes(&body[8..], body_at + 8, depth + 1, samples)?,
            // Visual sample entries: 78 bytes of fixed fields, then child boxes (avcC, ...).
            b"avc1" | b"avc3" | b"hvc1" | b"hev1" | b"av01" | b"vp08" | b"vp09" | b"encv"
                if body.len() >= 78 =>
            {
                walk_boxes(&body[78..], body_at + 78, depth + 1, samples)?
            }
            b"stsz" | b"trun" if body.len() >= 8 => {
                // stsz: version/flags, sample_size, sample_count; trun: version/flags, count.
                let count = if &typ == b"stsz" {
                    if body.len() < 12 {
                        return Err(format!("stsz box at byte {at} is cut short"));
                    }
                    be_u32(&body[8..])
                } else {
                    be_u32(&body[4..])
                };
                *samples = samples.saturating_add(count as u64);
            }
            _ => {}
        }
        pos += size as usize;
    }
    Ok(())
}
