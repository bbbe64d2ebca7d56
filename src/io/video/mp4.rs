//! MP4/H.264: re_mp4 parses the index, OpenH264 decodes (Baseline, Main and High, B-frames
//! included).
//!
//! re_mp4 trusts the counts it reads, so before handing it a file we walk the box tree ourselves:
//! every box must fit inside its parent and the total sample count must be plausible for the
//! file's size. Otherwise a few forged bytes could make it build a list of billions of samples.
//! Its remaining panics and OpenH264's are caught (without the panic message reaching stderr);
//! after one the decoder starts again at the next keyframe.
//!
//! Damage: a sample that cannot be read or framed is not fed; the decoder conceals what it can
//! of a damaged one (`h264.rs`). Each access unit is tagged with its display index, so the
//! frames that never come out are known exactly and reported, each run as one
//! [`Error::Damaged`] with the complaint about the sample that cost them.

use std::cell::Cell;
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;

use super::h264::{H264Decoder, Picture};
use super::{
    check_dimensions, check_seek, fps_from_timestamps, next_stepped, video_err, Backend, Frame,
    FrameSource, Output, Stepped, VideoInfo,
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
    /// Display index of each decode-order sample (the tag its access unit carries).
    display_of: Vec<usize>,
    /// For each decode-order sample, the smallest display index at or after it: what the decoder
    /// outputs first when started there (closed GOPs, as H.264 IDR frames guarantee).
    suffix_min_display: Vec<usize>,
    /// Decode-order indices of sync samples (IDR frames).
    sync: Vec<usize>,
    nal_len_size: usize,
    /// SPS and PPS from avcC as Annex B, for each new decoder.
    param_sets: Vec<u8>,

    decoder: Option<H264Decoder>,
    next_sample: usize,
    out: Output,
    pos: usize,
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
            display_of,
            suffix_min_display,
            sync,
            nal_len_size: avcc.length_size_minus_one as usize + 1,
            param_sets,
            decoder: None,
            next_sample: 0,
            out: Output::default(),
            pos: 0,
            ended: n == 0,
            sample_buf: Vec::new(),
            packet: Vec::new(),
        })
    }

    /// The first frame (display order) whose data, or that of a picture it needs decoded
    /// before it, lies past the end of the file; the frame count when none does.
    #[cfg(feature = "ffmpeg")]
    pub(crate) fn first_frame_cut_off(&self) -> usize {
        let cut = self
            .samples
            .iter()
            .position(|s| s.offset.saturating_add(s.size) > self.file_len);
        cut.map_or(self.samples.len(), |i| self.suffix_min_display[i])
    }

    /// Feeds one sample to the decoder, or drains it at the end of the samples.
    fn step(&mut self) {
        let i = self.next_sample;
        if i >= self.samples.len() {
            self.finish();
            return;
        }
        self.next_sample += 1;
        let d = self.display_of[i];
        // A sample that cannot be fed costs its own frame; the decoder goes on with the next.
        if let Err(m) = self.read_packet(i) {
            self.out.complain(d, m);
            return;
        }
        if self.decoder.is_none() {
            match H264Decoder::new(self.param_sets.clone()) {
                Ok(dec) => self.decoder = Some(dec),
                Err(m) => {
                    self.out.complain(d, m);
                    self.next_sample = self.samples.len();
                    self.finish();
                    return;
                }
            }
        }
        let dec = self.decoder.as_mut().expect("decoder was just created");
        let (packet, out, info, ts) = (&self.packet, &mut self.out, &self.info, &self.display_ts);
        let complaint = quietly(|| {
            dec.decode(packet, d as u64 + 1, &mut |p| {
                take_picture(p, info, ts, out)
            })
        });
        match complaint {
            Ok(None) => {}
            Ok(Some(m)) => self.out.complain(d, format!("sample {i} is damaged: {m}")),
            Err(p) => {
                // The decoder's state is unknown after a panic: start again at the next keyframe.
                self.decoder = None;
                let msg = format!(
                    "sample {i} is damaged (decoder panicked: {})",
                    panic_text(&*p)
                );
                self.out.complain(d, msg);
                let k = self.sync.partition_point(|&k| k <= i);
                self.next_sample = self.sync.get(k).copied().unwrap_or(self.samples.len());
            }
        }
    }

    /// Reads sample `i` into `packet` as Annex B.
    fn read_packet(&mut self, i: usize) -> std::result::Result<(), String> {
        let s = self.samples[i];
        let end = s.offset.saturating_add(s.size);
        if end > self.file_len {
            return Err(format!(
                "frame data of sample {i} (bytes {}..{end}) lies past the end of the file \
                 ({} bytes): the file is truncated",
                s.offset, self.file_len
            ));
        }
        if s.size > MAX_SAMPLE_BYTES {
            return Err(format!("sample {i} claims {} bytes: damaged index", s.size));
        }
        self.sample_buf.resize(s.size as usize, 0);
        self.file
            .seek(SeekFrom::Start(s.offset))
            .and_then(|_| self.file.read_exact(&mut self.sample_buf))
            .map_err(|e| format!("sample {i} cannot be read: {e}"))?;
        self.packet.clear();
        avcc_to_annexb(&self.sample_buf, self.nal_len_size, &mut self.packet)
            .map_err(|m| format!("sample {i} is damaged: {m}"))
    }

    /// Drains the decoder's reorder buffer, then reports whatever never came out.
    fn finish(&mut self) {
        if let Some(mut dec) = self.decoder.take() {
            let (out, info, ts) = (&mut self.out, &self.info, &self.display_ts);
            let drained = quietly(|| {
                while let Some(p) = dec.flush() {
                    take_picture(&p, info, ts, out);
                }
            });
            if let Err(p) = drained {
                let msg = format!("decoder panicked while draining: {}", panic_text(&*p));
                self.out.complain(self.samples.len(), msg);
            }
        }
        self.out.missing_until(self.samples.len());
        self.ended = true;
    }
}

/// Hands a decoded picture to `out` as the frame its tag (display index + 1) names.
fn take_picture(p: &Picture<'_>, info: &VideoInfo, display_ts: &[f64], out: &mut Output) {
    let Some(d) = (p.tag as usize)
        .checked_sub(1)
        .filter(|&d| d < display_ts.len())
    else {
        return; // Not a picture of ours (a tag the decoder made up).
    };
    if !out.wants(d) {
        return;
    }
    if (p.width, p.height) != (info.width as usize, info.height as usize) {
        let msg = format!(
            "decoded picture {d} is {}x{} but the container declares {}x{}",
            p.width, p.height, info.width, info.height
        );
        out.complain(d, msg);
        return;
    }
    out.frame(Frame {
        index: d,
        timestamp_s: display_ts[d],
        rgb: p.to_rgb(),
    });
}

impl Stepped for Mp4Source {
    fn decode_more(&mut self) {
        self.step();
    }

    fn parts(&mut self) -> (&mut Output, &mut usize, bool) {
        (&mut self.out, &mut self.pos, self.ended)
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
        next_stepped(self)
    }

    fn seek(&mut self, index: usize) -> Result<()> {
        let n = self.samples.len();
        check_seek(&self.info.path, index, n)?;
        self.decoder = None;
        self.out.reset(index);
        self.pos = index;
        if index == n {
            self.ended = true;
            self.next_sample = n;
            return Ok(());
        }
        // The last keyframe whose decoding starts at or before the target.
        self.next_sample = self
            .sync
            .iter()
            .rev()
            .find(|&&k| self.suffix_min_display[k] <= index)
            .copied()
            .unwrap_or(0);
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
