//! YUV4MPEG2 (.y4m): raw frames behind a one-line text header. Reader and writer.
//!
//! Colour: BT.601, limited range (16..235) unless the header carries `XCOLORRANGE=FULL`, which is
//! what FFmpeg assumes and writes. The reader indexes every frame header when it opens, so the
//! frame count is exact, seeking is free and damage is known up front: a frame cut short or
//! overwritten is lost, and reading resumes at the next `FRAME` header that starts a whole frame.

use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use image::RgbImage;

use super::{
    check_dimensions, check_seek, chroma_pairs_to_rgb, damaged, rgb_to_yuv_f32, video_err,
    yuv_to_rgb, Backend, Damage, Frame, FrameSource, VideoInfo,
};
use crate::error::{Error, Result};

const MAX_HEADER: usize = 4096;

/// Chroma layouts the reader understands.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Layout {
    C420,
    C422,
    C444,
    Mono,
}

impl Layout {
    fn chroma_size(self, w: usize, h: usize) -> (usize, usize) {
        match self {
            Layout::C420 => (w.div_ceil(2), h.div_ceil(2)),
            Layout::C422 => (w.div_ceil(2), h),
            Layout::C444 => (w, h),
            Layout::Mono => (0, 0),
        }
    }
}

/// Chroma subsampling the writer produces.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Y4mChroma {
    /// 4:2:0, `C420jpeg` (the common default; what most tools expect).
    C420,
    /// 4:4:4, no chroma loss.
    C444,
}

pub struct Y4mSource {
    info: VideoInfo,
    reader: BufReader<File>,
    /// Byte offset of each frame's pixel data; None for a frame lost to damage.
    offsets: Vec<Option<u64>>,
    /// The runs of lost frames, in order.
    lost: Vec<Damage>,
    frame_bytes: usize,
    layout: Layout,
    full_range: bool,
    pos: usize,
    /// Where the reader is, so sequential reads need no seek (which drops the buffer).
    at: u64,
    buf: Vec<u8>,
}

impl Y4mSource {
    pub fn open(path: &Path) -> Result<Y4mSource> {
        let file = File::open(path).map_err(|e| Error::io(path, e))?;
        let file_len = file.metadata().map_err(|e| Error::io(path, e))?.len();
        let mut reader = BufReader::new(file);
        let header = read_line(&mut reader, MAX_HEADER)
            .map_err(|e| Error::io(path, e))?
            .ok_or_else(|| {
                video_err(path, "Y4M header line is missing its end (file truncated?)")
            })?;
        let header = String::from_utf8_lossy(&header).into_owned();
        let mut tokens = header.split_ascii_whitespace();
        if tokens.next() != Some("YUV4MPEG2") {
            return Err(video_err(path, "not a Y4M file (no YUV4MPEG2 signature)"));
        }
        let (mut w, mut h) = (None, None);
        let mut fps = None;
        let mut layout = Layout::C420;
        let mut colour = "420jpeg".to_string();
        let mut full_range = false;
        for t in tokens {
            // The tag is the first character, not byte: a damaged header may hold any text.
            let mut chars = t.chars();
            let Some(tag) = chars.next() else { continue };
            let val = chars.as_str();
            match tag {
                'W' => w = val.parse::<u32>().ok(),
                'H' => h = val.parse::<u32>().ok(),
                'F' => {
                    if let Some((n, d)) = val.split_once(':') {
                        if let (Ok(n), Ok(d)) = (n.parse::<u32>(), d.parse::<u32>()) {
                            if n > 0 && d > 0 {
                                fps = Some(n as f64 / d as f64);
                            }
                        }
                    }
                }
                'C' => {
                    colour = val.to_string();
                    layout = match val {
                        "420jpeg" | "420paldv" | "420mpeg2" | "420" => Layout::C420,
                        "422" => Layout::C422,
                        "444" => Layout::C444,
                        "mono" => Layout::Mono,
                        other => {
                            return Err(video_err(
                                path,
                                format!(
                                    "Y4M colourspace C{other} is not supported (8-bit 4:2:0, \
                                     4:2:2, 4:4:4 and mono are)"
                                ),
                            ))
                        }
                    }
                }
                'X' if val.eq_ignore_ascii_case("COLORRANGE=FULL") => full_range = true,
                _ => {}
            }
        }
        let (w, h) = match (w, h) {
            (Some(w), Some(h)) => (w, h),
            _ => return Err(video_err(path, "Y4M header lacks a valid W or H")),
        };
        check_dimensions(path, w, h)?;
        let (cw, ch) = layout.chroma_size(w as usize, h as usize);
        let frame_bytes = w as usize * h as usize + 2 * cw * ch;

        // Index the frame headers. Damage costs the frames it covers (at least one): a frame
        // cut short lies between two headers closer than a frame apart.
        let mut offsets = Vec::new();
        let mut lost = Vec::new();
        let mut at = reader.stream_position().map_err(|e| Error::io(path, e))?;
        let io = |e| Error::io(path, e);
        while at < file_len {
            let why = match whole_frame(&mut reader, at, frame_bytes, file_len).map_err(io)? {
                Ok(data) => {
                    offsets.push(Some(data));
                    at = data + frame_bytes as u64;
                    continue;
                }
                Err(why) => why,
            };
            let next = next_whole_frame(&mut reader, at + 1, frame_bytes, file_len).map_err(io)?;
            let end = next.unwrap_or(file_len);
            let n = ((end - at) as usize).div_ceil(frame_bytes + 6).max(1);
            let first = offsets.len();
            offsets.resize(first + n, None);
            lost.push(Damage {
                frames: first..first + n,
                reason: format!("frame {first} at byte {at}: {why}"),
            });
            match next {
                Some(p) => at = p,
                None => break,
            }
        }
        let fps = fps.unwrap_or(25.0);
        let at = reader.stream_position().map_err(|e| Error::io(path, e))?;
        Ok(Y4mSource {
            info: VideoInfo {
                path: path.to_path_buf(),
                container: "Y4M".into(),
                codec: format!("raw YUV C{colour}"),
                backend: Backend::Native,
                width: w,
                height: h,
                fps,
                frame_count: Some(offsets.len()),
            },
            reader,
            offsets,
            lost,
            frame_bytes,
            layout,
            full_range,
            pos: 0,
            at,
            buf: Vec::new(),
        })
    }

    fn to_rgb(&self) -> RgbImage {
        let (w, h) = (self.info.width as usize, self.info.height as usize);
        let (cw, ch) = self.layout.chroma_size(w, h);
        let (yp, rest) = self.buf.split_at(w * h);
        let (up, vp) = rest.split_at(cw * ch);
        let mut out = vec![0u8; w * h * 3];
        for y in 0..h {
            let cy = match self.layout {
                Layout::C420 => y / 2,
                _ => y,
            };
            let row = &mut out[y * w * 3..(y + 1) * w * 3];
            let luma = &yp[y * w..(y + 1) * w];
            match self.layout {
                Layout::C420 | Layout::C422 => {
                    let (u, v) = (&up[cy * cw..][..cw], &vp[cy * cw..][..cw]);
                    chroma_pairs_to_rgb(row, luma, u, v, self.full_range);
                }
                Layout::C444 => {
                    for (x, (px, &l)) in row.chunks_exact_mut(3).zip(luma).enumerate() {
                        let (u, v) = (up[cy * cw + x], vp[cy * cw + x]);
                        px.copy_from_slice(&yuv_to_rgb(l, u, v, self.full_range));
                    }
                }
                Layout::Mono => {
                    for (px, &l) in row.chunks_exact_mut(3).zip(luma) {
                        px.copy_from_slice(&yuv_to_rgb(l, 128, 128, self.full_range));
                    }
                }
            }
        }
        RgbImage::from_raw(w as u32, h as u32, out).expect("buffer matches size")
    }
}

impl FrameSource for Y4mSource {
    fn info(&self) -> &VideoInfo {
        &self.info
    }

    fn timestamp_s(&self, index: usize) -> Option<f64> {
        (index < self.offsets.len()).then(|| index as f64 / self.info.fps)
    }

    fn position(&self) -> usize {
        self.pos
    }

    fn next_frame(&mut self) -> Result<Option<Frame>> {
        let index = self.pos;
        let Some(&slot) = self.offsets.get(index) else {
            return Ok(None);
        };
        let path = &self.info.path;
        let Some(off) = slot else {
            let k = self.lost.partition_point(|d| d.frames.end <= index);
            let d = &self.lost[k];
            self.pos = d.frames.end;
            return Err(damaged(path, index..d.frames.end, d.reason.clone()));
        };
        self.pos += 1;
        self.buf.resize(self.frame_bytes, 0);
        let read = if self.at == off {
            Ok(())
        } else {
            self.reader.seek(SeekFrom::Start(off)).map(drop)
        }
        .and_then(|_| self.reader.read_exact(&mut self.buf));
        if let Err(e) = read {
            // Unknown position after a failed read: seek before the next one.
            self.at = u64::MAX;
            return Err(damaged(path, index..index + 1, e.to_string()));
        }
        self.at = off + self.frame_bytes as u64;
        Ok(Some(Frame {
            index,
            timestamp_s: index as f64 / self.info.fps,
            rgb: self.to_rgb(),
        }))
    }

    fn seek(&mut self, index: usize) -> Result<()> {
        let n = self.offsets.len();
        check_seek(&self.info.path, index, n)?;
        self.pos = index;
        Ok(())
    }
}

/// The offset of the pixel data of the frame whose header is at `at`, if a whole frame is there:
/// a `FRAME` line, `frame_bytes` of data, then the end of the file or the next `FRAME`. Otherwise
/// what is wrong.
fn whole_frame(
    r: &mut BufReader<File>,
    at: u64,
    frame_bytes: usize,
    file_len: u64,
) -> std::io::Result<std::result::Result<u64, String>> {
    r.seek(SeekFrom::Start(at))?;
    let Some(line) = read_line(r, 1024)? else {
        return Ok(Err(format!(
            "the frame header is cut short at byte {file_len}: the file is truncated"
        )));
    };
    if !line.starts_with(b"FRAME") {
        return Ok(Err("no FRAME header: damaged data".into()));
    }
    let data = at + line.len() as u64 + 1;
    let end = data + frame_bytes as u64;
    if end > file_len {
        return Ok(Err(format!(
            "{frame_bytes} bytes of pixels from byte {data}, but the file ends at {file_len}: \
             the file is truncated"
        )));
    }
    if end < file_len {
        let mut next = [0u8; 5];
        r.seek(SeekFrom::Start(end))?;
        let n = r.read(&mut next)?;
        if n < 5.min((file_len - end) as usize) || next[..n] != b"FRAME"[..n] {
            return Ok(Err(format!(
                "{frame_bytes} bytes of pixels from byte {data}, but no FRAME header follows \
                 them: the frame is cut short or overwritten"
            )));
        }
    }
    Ok(Ok(data))
}

/// The header of the first whole frame at or after `from`, scanning for `FRAME`.
fn next_whole_frame(
    r: &mut BufReader<File>,
    mut from: u64,
    frame_bytes: usize,
    file_len: u64,
) -> std::io::Result<Option<u64>> {
    let mut chunk = vec![0u8; 1 << 16];
    while from + 5 <= file_len {
        r.seek(SeekFrom::Start(from))?;
        let n = (chunk.len() as u64).min(file_len - from) as usize;
        r.read_exact(&mut chunk[..n])?;
        let hits: Vec<u64> = chunk[..n]
            .windows(5)
            .enumerate()
            .filter(|(_, w)| *w == b"FRAME")
            .map(|(i, _)| from + i as u64)
            .collect();
        for p in hits {
            if whole_frame(r, p, frame_bytes, file_len)?.is_ok() {
                return Ok(Some(p));
            }
        }
        // The next chunk overlaps this one by a marker's length less one.
        from += n.saturating_sub(4).max(1) as u64;
    }
    Ok(None)
}

/// Reads up to `max` bytes through a newline; `None` if the input ends or runs past `max` first.
fn read_line(r: &mut impl Read, max: usize) -> std::io::Result<Option<Vec<u8>>> {
    let mut line = Vec::new();
    let mut byte = [0u8; 1];
    while line.len() <= max {
        if r.read(&mut byte)? == 0 {
            return Ok(None);
        }
        if byte[0] == b'\n' {
            return Ok(Some(line));
        }
        line.push(byte[0]);
    }
    Ok(None)
}

/// Writes RGB frames as Y4M (BT.601 limited range, as the reader and FFmpeg expect).
pub struct Y4mWriter<W: Write> {
    out: W,
    label: PathBuf,
    width: u32,
    height: u32,
    chroma: Y4mChroma,
    frames: usize,
    buf: Vec<u8>,
}

impl Y4mWriter<BufWriter<File>> {
    /// Creates (truncates) `path` and writes the header.
    pub fn create(
        path: impl AsRef<Path>,
        width: u32,
        height: u32,
        fps: f64,
        chroma: Y4mChroma,
    ) -> Result<Self> {
        let path = path.as_ref();
        let file = File::create(path).map_err(|e| Error::io(path, e))?;
        Y4mWriter::new(BufWriter::new(file), path, width, height, fps, chroma)
    }
}

impl<W: Write> Y4mWriter<W> {
    /// Writes the header to `out`; `label` names the output in errors.
    pub fn new(
        mut out: W,
        label: impl Into<PathBuf>,
        width: u32,
        height: u32,
        fps: f64,
        chroma: Y4mChroma,
    ) -> Result<Self> {
        let label = label.into();
        check_dimensions(&label, width, height)?;
        if !(fps.is_finite() && fps > 0.0) {
            return Err(video_err(
                &label,
                format!("frame rate {fps} is not positive"),
            ));
        }
        let (n, d) = fps_ratio(fps);
        let c = match chroma {
            Y4mChroma::C420 => "420jpeg",
            Y4mChroma::C444 => "444",
        };
        writeln!(out, "YUV4MPEG2 W{width} H{height} F{n}:{d} Ip A1:1 C{c}")
            .map_err(|e| Error::io(&label, e))?;
        Ok(Y4mWriter {
            out,
            label,
            width,
            height,
            chroma,
            frames: 0,
            buf: Vec::new(),
        })
    }

    pub fn write_frame(&mut self, img: &RgbImage) -> Result<()> {
        if img.dimensions() != (self.width, self.height) {
            return Err(video_err(
                &self.label,
                format!(
                    "frame {} is {}x{} but the stream is {}x{}",
                    self.frames,
                    img.width(),
                    img.height(),
                    self.width,
                    self.height
                ),
            ));
        }
        let (w, h) = (self.width as usize, self.height as usize);
        // Convert once; 4:2:0 chroma then averages the converted values.
        let yuv: Vec<[f32; 3]> = img
            .as_raw()
            .chunks_exact(3)
            .map(|p| rgb_to_yuv_f32([p[0], p[1], p[2]]))
            .collect();
        let px = |x: usize, y: usize| yuv[y * w + x];
        let q = |v: f32| v.round().clamp(0.0, 255.0) as u8;
        self.buf.clear();
        self.buf.extend_from_slice(b"FRAME\n");
        for y in 0..h {
            for x in 0..w {
                self.buf.push(q(px(x, y)[0]));
            }
        }
        match self.chroma {
            Y4mChroma::C444 => {
                for plane in 1..3 {
                    for y in 0..h {
                        for x in 0..w {
                            self.buf.push(q(px(x, y)[plane]));
                        }
                    }
                }
            }
            Y4mChroma::C420 => {
                // Each chroma sample averages the (up to four) pixels it covers.
                for plane in 1..3 {
                    for cy in 0..h.div_ceil(2) {
                        for cx in 0..w.div_ceil(2) {
                            let mut sum = 0.0;
                            let mut k = 0.0;
                            for y in 2 * cy..(2 * cy + 2).min(h) {
                                for x in 2 * cx..(2 * cx + 2).min(w) {
                                    sum += px(x, y)[plane];
                                    k += 1.0;
                                }
                            }
                            self.buf.push(q(sum / k));
                        }
                    }
                }
            }
        }
        self.out
            .write_all(&self.buf)
            .map_err(|e| Error::io(&self.label, e))?;
        self.frames += 1;
        Ok(())
    }

    pub fn frames_written(&self) -> usize {
        self.frames
    }

    /// Flushes and returns the underlying writer.
    pub fn finish(mut self) -> Result<W> {
        self.out.flush().map_err(|e| Error::io(&self.label, e))?;
        Ok(self.out)
    }
}

/// A frame rate as the n:d ratio Y4M stores (NTSC rates exactly).
fn fps_ratio(fps: f64) -> (u64, u64) {
    if (fps - fps.round()).abs() < 1e-9 {
        return (fps.round() as u64, 1);
    }
    let ntsc = fps * 1.001;
    if (ntsc - ntsc.round()).abs() < 1e-6 {
        return (ntsc.round() as u64 * 1000, 1001);
    }
    ((fps * 1000.0).round() as u64, 1000)
}

#[cfg(test)]
mod tests {
    use super::fps_ratio;

    #[test]
    fn ratios() {
        assert_eq!(fps_ratio(24.0), (24, 1));
        assert_eq!(fps_ratio(30000.0 / 1001.0), (30000, 1001));
        assert_eq!(fps_ratio(12.5), (12500, 1000));
    }
}
