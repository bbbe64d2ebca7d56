//! Video input: one [`FrameSource`] interface over every container we read.
//!
//! Built in (cargo only): MP4/H.264 ([`mp4`]: re_mp4 demux + OpenH264), animated GIF ([`gif`]),
//! a folder of PNG/JPEG frames or a single still ([`folder`]), and Y4M ([`y4m`], reader and
//! writer). With the `ffmpeg` feature, everything else the system FFmpeg knows (`io/video/ffmpeg.rs`).
//!
//! [`open`] sniffs the file's first bytes, not its extension. Sources stream: one decoded frame
//! is held at a time (plus the decoder's own reorder buffer, and after damage the few pictures a
//! decoder released ahead of one still to come), so memory stays flat over a clip.
//!
//! Damage policy, the same for every source: damage is skipped, not fatal. Frames that cannot be
//! decoded come back as one [`Error::Damaged`] per run of them, naming their display indices and
//! why, and the stream goes on with the next readable frame (H.264 decoders conceal what they
//! can, as players do, and lose at most the frames up to the next keyframe). Every index from 0
//! to the frame count is either returned as a frame or named in a damage report, in display
//! order; only damage that hides how many frames follow ends a stream early.
//! Declared sizes outside 1..=[`MAX_DIMENSION`] are rejected before any frame buffer is
//! allocated.

use std::fs::File;
use std::io::Read;
use std::ops::Range;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

pub mod camera;
pub mod folder;
pub mod gif;
pub mod live;
pub mod mp4;
pub mod mp4_writer;
pub mod y4m;

#[cfg(feature = "ffmpeg")]
pub mod ffmpeg;
mod h264;

pub use mp4_writer::Mp4Writer;
pub use y4m::{Y4mChroma, Y4mWriter};

/// Largest width or height accepted from any container (checked before allocating frames).
pub const MAX_DIMENSION: u32 = 8192;

/// One decoded picture, in display order.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Display index, 0-based.
    pub index: usize,
    /// Presentation time in seconds from the first frame.
    pub timestamp_s: f64,
    pub rgb: image::RgbImage,
}

impl Frame {
    /// Grey levels as the ASM consumes them.
    pub fn gray(&self) -> crate::gray::GrayImage {
        crate::gray::GrayImage::from_rgb(&self.rgb)
    }
}

/// Frames a source could not decode: what [`Error::Damaged`] carries.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Damage {
    /// Display indices of the lost frames (never empty).
    pub frames: Range<usize>,
    /// What was wrong, e.g. "sample 1636 is damaged: H.264 decoder error (bitstream error)".
    pub reason: String,
}

impl std::fmt::Display for Damage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let Range { start, end } = self.frames;
        match end - start {
            1 => write!(f, "frame {start} cannot be decoded: {}", self.reason),
            n => write!(
                f,
                "frames {start}..{} ({n}) cannot be decoded: {}",
                end - 1,
                self.reason
            ),
        }
    }
}

/// Which decoder serves a source.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    /// Pure cargo build: re_mp4 + OpenH264, the `gif` and `image` crates, our Y4M reader.
    Native,
    /// The system FFmpeg through ffmpeg-next (feature `ffmpeg`).
    Ffmpeg,
}

/// What a source knows before decoding.
#[derive(Clone, Debug, PartialEq)]
pub struct VideoInfo {
    pub path: PathBuf,
    /// Container, e.g. "MP4", "GIF", "Y4M", "image folder", or FFmpeg's demuxer name.
    pub container: String,
    /// Codec, e.g. "H.264 High (avc1.64001E)", "raw YUV 4:2:0", "PNG".
    pub codec: String,
    pub backend: Backend,
    pub width: u32,
    pub height: u32,
    /// Nominal frames per second (from the stream's timing; a default for image folders).
    pub fps: f64,
    /// Number of frames, when the container says so without decoding.
    pub frame_count: Option<usize>,
}

/// A video stream decoded one frame at a time, with random access by frame index.
///
/// [`next_frame`](Self::next_frame) hands out, in display order, each frame or a report of the
/// frames that could not be decoded ([`Error::Damaged`]); the stream goes on after a report. Any
/// other `Err` ends the stream (damage that hides how many frames follow, as a GIF's broken
/// block structure does): `Ok(None)` follows until a [`seek`](Self::seek).
pub trait FrameSource: Send {
    fn info(&self) -> &VideoInfo;

    /// Presentation time of frame `index` in seconds, if known without decoding.
    fn timestamp_s(&self, index: usize) -> Option<f64>;

    /// Display index of the frame the next [`next_frame`](Self::next_frame) returns (or reports
    /// damaged).
    fn position(&self) -> usize;

    /// Decodes the next frame in display order; `Ok(None)` at the end of the stream.
    /// `Err(Error::Damaged)` names the frames from [`position`](Self::position) on that cannot
    /// be decoded and moves past them: the next call goes on with the frame after.
    fn next_frame(&mut self) -> Result<Option<Frame>>;

    /// Positions the stream so that the next frame returned is frame `index`: decoding restarts
    /// at the nearest keyframe at or before it and the frames in between are decoded and dropped.
    fn seek(&mut self, index: usize) -> Result<()>;

    fn frame_count(&self) -> Option<usize> {
        self.info().frame_count
    }

    fn fps(&self) -> f64 {
        self.info().fps
    }

    fn size(&self) -> (u32, u32) {
        (self.info().width, self.info().height)
    }

    /// Seeks to `index` and decodes that frame.
    fn frame_at(&mut self, index: usize) -> Result<Frame> {
        self.seek(index)?;
        match self.next_frame()? {
            Some(f) => Ok(f),
            None => Err(video_err(
                &self.info().path,
                format!("frame {index} is past the end of the stream"),
            )),
        }
    }
}

/// What the first bytes of a path say it is.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Detected {
    Mp4,
    Gif,
    Y4m,
    ImageFolder,
    /// A single PNG or JPEG still.
    Image,
    /// Matroska; `webm` when its DocType says so.
    Matroska {
        webm: bool,
    },
    /// Recognised, but only FFmpeg decodes it (AVI, MPEG-TS, FLV, Ogg, raw H.264, ...).
    Other(&'static str),
    Empty,
    Unknown,
}

impl Detected {
    pub fn describe(&self) -> &'static str {
        match self {
            Detected::Mp4 => "MP4/QuickTime",
            Detected::Gif => "GIF",
            Detected::Y4m => "Y4M",
            Detected::ImageFolder => "image folder",
            Detected::Image => "still image",
            Detected::Matroska { webm: true } => "WebM/Matroska video",
            Detected::Matroska { webm: false } => "Matroska video",
            Detected::Other(name) => name,
            Detected::Empty => "an empty file",
            Detected::Unknown => "unrecognised content",
        }
    }
}

/// What the default build decodes, for error messages.
pub const NATIVE_FORMATS: &str = "MP4/H.264, GIF, Y4M and image folders";

/// Identifies a file by its magic bytes (a folder is an image folder).
pub fn sniff(path: &Path) -> Result<Detected> {
    let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if meta.is_dir() {
        return Ok(Detected::ImageFolder);
    }
    let mut head = Vec::with_capacity(4096);
    File::open(path)
        .and_then(|f| f.take(4096).read_to_end(&mut head))
        .map_err(|e| Error::io(path, e))?;
    Ok(sniff_bytes(&head))
}

/// [`sniff`] on the first bytes of a file (4 KiB is plenty).
pub fn sniff_bytes(h: &[u8]) -> Detected {
    if h.is_empty() {
        return Detected::Empty;
    }
    // HEIF/AVIF stills are ISO-BMFF too; their ftyp brand tells them apart.
    if h.len() >= 12
        && &h[4..8] == b"ftyp"
        && matches!(
            &h[8..12],
            b"heic" | b"heix" | b"mif1" | b"msf1" | b"avif" | b"avis"
        )
    {
        return Detected::Other("HEIF/AVIF image");
    }
    if h.len() >= 8
        && matches!(
            &h[4..8],
            b"ftyp" | b"moov" | b"mdat" | b"free" | b"skip" | b"wide" | b"pnot"
        )
    {
        return Detected::Mp4;
    }
    if h.starts_with(b"GIF87a") || h.starts_with(b"GIF89a") {
        return Detected::Gif;
    }
    if h.starts_with(b"YUV4MPEG2") {
        return Detected::Y4m;
    }
    if h.starts_with(b"\x89PNG\r\n\x1a\n") || h.starts_with(b"\xff\xd8\xff") {
        return Detected::Image;
    }
    if h.starts_with(b"\x1a\x45\xdf\xa3") {
        // The EBML header carries the DocType as a string within its first bytes.
        let webm = h.windows(4).take(64).any(|w| w == b"webm");
        return Detected::Matroska { webm };
    }
    if h.len() >= 12 && &h[0..4] == b"RIFF" && &h[8..12] == b"AVI " {
        return Detected::Other("AVI video");
    }
    if h.starts_with(b"FLV") {
        return Detected::Other("FLV video");
    }
    if h.starts_with(b"OggS") {
        return Detected::Other("Ogg media");
    }
    if h.len() >= 4 && &h[0..4] == b"\x00\x00\x01\xba" {
        return Detected::Other("MPEG program stream");
    }
    if h.len() > 376 && h[0] == 0x47 && h[188] == 0x47 && h[376] == 0x47 {
        return Detected::Other("MPEG transport stream");
    }
    if h.starts_with(b"\x00\x00\x00\x01") || h.starts_with(b"\x00\x00\x01") {
        return Detected::Other("raw H.264/H.265 elementary stream");
    }
    if h.starts_with(b"BM") || h.starts_with(b"RIFF") || h.starts_with(b"II*\0") {
        return Detected::Other("an image or RIFF file that is not a supported video");
    }
    Detected::Unknown
}

/// Opens any supported video: sniffs the content and picks the source. In an `ffmpeg` build an
/// H.264 MP4 is read natively until damage costs frames, then through FFmpeg, which conceals
/// more ([`open_native`] stays native).
pub fn open(path: impl AsRef<Path>) -> Result<Box<dyn FrameSource>> {
    open_with(path.as_ref(), cfg!(feature = "ffmpeg"))
}

/// [`open`], with H.264 MP4 decoded by OpenH264 alone, damaged or not (as the default build does).
pub fn open_native(path: impl AsRef<Path>) -> Result<Box<dyn FrameSource>> {
    open_with(path.as_ref(), false)
}

// Without FFmpeg there is nothing to go on with.
#[cfg_attr(not(feature = "ffmpeg"), allow(unused_variables))]
fn open_with(path: &Path, ffmpeg_after_damage: bool) -> Result<Box<dyn FrameSource>> {
    let detected = sniff(path)?;
    match detected {
        Detected::Mp4 => match mp4::Mp4Source::open_inner(path) {
            #[cfg(feature = "ffmpeg")]
            Ok(s) if ffmpeg_after_damage => Ok(Box::new(ffmpeg::Mp4Fallback::new(s))),
            Ok(s) => Ok(Box::new(s)),
            // An MP4 holding another codec (HEVC, AV1, ...) is FFmpeg's, where we have it.
            Err(mp4::OpenError::OtherCodec(codec)) => {
                open_other(path, &format!("MP4 with {codec} video"))
            }
            Err(mp4::OpenError::Fatal(e)) => Err(e),
        },
        Detected::Gif => Ok(Box::new(gif::GifSource::open(path)?)),
        Detected::Y4m => Ok(Box::new(y4m::Y4mSource::open(path)?)),
        Detected::ImageFolder => Ok(Box::new(folder::ImageFolderSource::open(
            path,
            folder::DEFAULT_FPS,
        )?)),
        Detected::Image => Ok(Box::new(folder::ImageFolderSource::open_single(
            path,
            folder::DEFAULT_FPS,
        )?)),
        Detected::Empty => Err(video_err(path, "empty file (0 bytes), not a video")),
        other => open_other(path, other.describe()),
    }
}

/// Forces the FFmpeg path, whatever the content (useful to compare decoders).
#[cfg(feature = "ffmpeg")]
pub fn open_ffmpeg(path: impl AsRef<Path>) -> Result<Box<dyn FrameSource>> {
    Ok(Box::new(ffmpeg::FfmpegSource::open(path.as_ref())?))
}

#[cfg(feature = "ffmpeg")]
fn open_other(path: &Path, found: &str) -> Result<Box<dyn FrameSource>> {
    match ffmpeg::FfmpegSource::open(path) {
        Ok(s) => Ok(Box::new(s)),
        Err(Error::Video { msg, .. }) => Err(video_err(
            path,
            format!("{found}; FFmpeg could not decode it either: {msg}"),
        )),
        Err(e) => Err(e),
    }
}

#[cfg(not(feature = "ffmpeg"))]
fn open_other(path: &Path, found: &str) -> Result<Box<dyn FrameSource>> {
    Err(video_err(
        path,
        format!(
            "{found}; this build decodes {NATIVE_FORMATS} — rebuild with `--features ffmpeg` \
             to decode it through the system FFmpeg"
        ),
    ))
}

/// Pictures a decoder may release ahead of an earlier one that is still to come. After damage
/// OpenH264 can release a concealed picture after up to 7 of its successors (damaged franck.mp4);
/// those that come later than this are reported lost.
const REORDER_WINDOW: usize = 8;

/// What a decoder that may drop pictures has given, in display order: each picture as a frame,
/// after one report of the frames missing before it. The MP4 and FFmpeg sources share it; they
/// know each picture's display index from its timestamp, so a drop shifts nothing.
#[derive(Default)]
pub(crate) struct Output {
    /// Display index of the next frame to hand out: every one before it was handed out,
    /// reported missing, or skipped by a seek.
    next: usize,
    /// Pictures released after `next` while it has not come, at most [`REORDER_WINDOW`] (only
    /// after damage: an undamaged stream's pictures come in display order).
    ahead: std::collections::BTreeMap<usize, Frame>,
    items: std::collections::VecDeque<std::result::Result<Frame, Damage>>,
    /// What went wrong with the input of frames not handed out yet, by display index.
    complaints: Vec<(usize, String)>,
}

impl Output {
    /// Forgets everything; the next frame wanted is `next` (after a seek).
    pub fn reset(&mut self, next: usize) {
        *self = Output {
            next,
            ..Output::default()
        };
    }

    /// The display index of the next frame to hand out.
    #[cfg(feature = "ffmpeg")]
    pub fn next(&self) -> usize {
        self.next
    }

    /// Whether frame `index` is still to come (earlier ones are dropped: before a seek's target,
    /// or released after their successors).
    pub fn wants(&self, index: usize) -> bool {
        index >= self.next
    }

    /// Records what was wrong with the input of frame `index`, for the report of the frames it
    /// costs.
    pub fn complain(&mut self, index: usize, msg: String) {
        self.complaints.push((index, msg));
    }

    /// Takes in a decoded frame. One ahead of the next frame waits for those before it, until
    /// [`REORDER_WINDOW`] wait.
    pub fn frame(&mut self, frame: Frame) {
        if self.wants(frame.index) {
            self.ahead.insert(frame.index, frame);
            while let Some(&first) = self.ahead.keys().next() {
                if first != self.next && self.ahead.len() <= REORDER_WINDOW {
                    break;
                }
                self.hand_out_first();
            }
        }
    }

    /// Hands out the first frame held, after the report of the frames missing before it.
    fn hand_out_first(&mut self) {
        let Some((_, frame)) = self.ahead.pop_first() else {
            return;
        };
        self.report_missing(frame.index);
        self.next = frame.index + 1;
        self.items.push_back(Ok(frame));
    }

    /// Reports the frames from the next one up to `end` as lost (the frames held ahead of them
    /// come out first, in order), with the complaint about one of them (or else the first one
    /// before: a reference they needed).
    pub fn missing_until(&mut self, end: usize) {
        while self.ahead.keys().next().is_some_and(|&d| d < end) {
            self.hand_out_first();
        }
        self.report_missing(end);
    }

    /// [`missing_until`](Self::missing_until) for frames none of which is held.
    fn report_missing(&mut self, end: usize) {
        let start = self.next;
        if start < end {
            let reason = self
                .complaints
                .iter()
                .find(|(d, _)| (start..end).contains(d))
                .or(self.complaints.first())
                .map(|(_, m)| m.clone())
                .unwrap_or_else(|| "the decoder gave no picture for them (damaged data)".into());
            self.items.push_back(Err(Damage {
                frames: start..end,
                reason,
            }));
            self.next = end;
        }
        // Frame `end` itself is being handed out, or is the end.
        self.complaints.retain(|(d, _)| *d > end);
    }

    /// The next frame or damage report, with the position after it.
    fn pop(&mut self) -> Option<(std::result::Result<Frame, Damage>, usize)> {
        let item = self.items.pop_front()?;
        let pos = match &item {
            Ok(f) => f.index + 1,
            Err(d) => d.frames.end,
        };
        Some((item, pos))
    }
}

/// A source whose decoder fills an [`Output`] a step at a time (the MP4 and FFmpeg sources).
pub(crate) trait Stepped: FrameSource {
    /// Feeds the decoder or drains it; at the end of the stream it sets the ended flag.
    fn decode_more(&mut self);

    /// The output, the position [`FrameSource::position`] reports, and whether the stream ended.
    fn parts(&mut self) -> (&mut Output, &mut usize, bool);
}

/// [`FrameSource::next_frame`] of a [`Stepped`] source: decodes until a frame or a damage
/// report is ready, or the stream ends.
pub(crate) fn next_stepped(s: &mut impl Stepped) -> Result<Option<Frame>> {
    loop {
        let (out, pos, ended) = s.parts();
        if let Some((item, after)) = out.pop() {
            *pos = after;
            return item.map(Some).map_err(|damage| Error::Damaged {
                path: s.info().path.clone(),
                damage,
            });
        }
        if ended {
            return Ok(None);
        }
        s.decode_more();
    }
}

/// Seeking may go to any frame up to `n` (the end): anything past it is an error.
pub(crate) fn check_seek(path: &Path, index: usize, n: usize) -> Result<()> {
    if index > n {
        return Err(video_err(
            path,
            format!("cannot seek to frame {index}: the video has {n} frames"),
        ));
    }
    Ok(())
}

/// The report of `frames` lost to damage.
pub(crate) fn damaged(path: &Path, frames: Range<usize>, reason: impl Into<String>) -> Error {
    Error::Damaged {
        path: path.to_path_buf(),
        damage: Damage {
            frames,
            reason: reason.into(),
        },
    }
}

pub(crate) fn video_err(path: &Path, msg: impl Into<String>) -> Error {
    Error::Video {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
}

/// Rejects sizes no real video has, before anything is allocated for them.
pub(crate) fn check_dimensions(path: &Path, width: u32, height: u32) -> Result<()> {
    if width == 0 || height == 0 || width > MAX_DIMENSION || height > MAX_DIMENSION {
        return Err(video_err(
            path,
            format!(
                "declared frame size {width}x{height} is outside 1..={MAX_DIMENSION} per side; \
                 the file is corrupt or not supported"
            ),
        ));
    }
    Ok(())
}

/// A nominal frame rate from per-frame timestamps (median step; falls back to `default`).
pub(crate) fn fps_from_timestamps(ts: &[f64], default: f64) -> f64 {
    let mut steps: Vec<f64> = ts
        .windows(2)
        .map(|w| w[1] - w[0])
        .filter(|d| *d > 0.0)
        .collect();
    if steps.is_empty() {
        return default;
    }
    steps.sort_by(f64::total_cmp);
    let median = steps[steps.len() / 2];
    1.0 / median
}

/// Natural order of file names: digit runs compare as numbers ("f2" < "f10").
pub fn natural_cmp(a: &str, b: &str) -> std::cmp::Ordering {
    use std::cmp::Ordering;
    let (a, b) = (a.as_bytes(), b.as_bytes());
    let (mut i, mut j) = (0, 0);
    while i < a.len() && j < b.len() {
        if a[i].is_ascii_digit() && b[j].is_ascii_digit() {
            let si = i;
            while i < a.len() && a[i].is_ascii_digit() {
                i += 1;
            }
            let sj = j;
            while j < b.len() && b[j].is_ascii_digit() {
                j += 1;
            }
            // Compare by value without parsing (runs may exceed u64): strip zeros, then length.
            let da = trim_zeros(&a[si..i]);
            let db = trim_zeros(&b[sj..j]);
            let ord = da.len().cmp(&db.len()).then_with(|| da.cmp(db));
            if ord != Ordering::Equal {
                return ord;
            }
            // Equal values: fewer leading zeros first, so the order is total.
            let ord = (i - si).cmp(&(j - sj));
            if ord != Ordering::Equal {
                return ord;
            }
        } else {
            let ord = a[i].cmp(&b[j]);
            if ord != Ordering::Equal {
                return ord;
            }
            i += 1;
            j += 1;
        }
    }
    (a.len() - i).cmp(&(b.len() - j))
}

fn trim_zeros(d: &[u8]) -> &[u8] {
    let k = d.iter().take_while(|&&c| c == b'0').count();
    &d[k..]
}

/// BT.601 YUV -> RGB, one pixel. `full` selects full-range (JPEG) levels instead of 16..235.
#[inline]
pub(crate) fn yuv_to_rgb(y: u8, u: u8, v: u8, full: bool) -> [u8; 3] {
    rgb_with(y, chroma_terms(u, v, full), full)
}

/// One row of pixels whose chroma pairs each cover two of them (4:2:0, 4:2:2) to RGB: `luma`
/// the row's width, `u` and `v` at least half of it (rounded up), into `rgb` (3 bytes a pixel).
/// The same arithmetic as [`yuv_to_rgb`], so the same bytes.
pub(crate) fn chroma_pairs_to_rgb(rgb: &mut [u8], luma: &[u8], u: &[u8], v: &[u8], full: bool) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        return unsafe { chroma_pairs_to_rgb_avx2(rgb, luma, u, v, full) };
    }
    chroma_pairs_one_by_one(rgb, luma, u, v, full);
}

/// [`chroma_pairs_to_rgb`] for AVX2: sixteen pixels at a time, which the compiler turns into
/// vector code there (twice as fast or more: 15 % of an `eval-track franck.mp4` run before,
/// 7 % after; without AVX2 the blocks are slower than the pairs one by one).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn chroma_pairs_to_rgb_avx2(rgb: &mut [u8], luma: &[u8], u: &[u8], v: &[u8], full: bool) {
    const N: usize = 16;
    let blocks = luma.len() / N;
    let pixels = rgb[..3 * N * blocks].chunks_exact_mut(3 * N);
    let lumas = luma.chunks_exact(N);
    let chroma = u.chunks_exact(N / 2).zip(v.chunks_exact(N / 2));
    for ((px, l), (cu, cv)) in pixels.zip(lumas).zip(chroma) {
        let lumas: [i32; N] = std::array::from_fn(|i| luma_term(l[i], full));
        let terms: [[i32; 3]; N / 2] = std::array::from_fn(|i| chroma_terms(cu[i], cv[i], full));
        let mut out = [0u8; 3 * N];
        for (i, o) in out.chunks_exact_mut(3).enumerate() {
            for (o, t) in o.iter_mut().zip(terms[i / 2]) {
                *o = channel(lumas[i], t);
            }
        }
        px.copy_from_slice(&out);
    }
    let done = N * blocks;
    chroma_pairs_one_by_one(
        &mut rgb[3 * done..],
        &luma[done..],
        &u[done / 2..],
        &v[done / 2..],
        full,
    );
}

#[inline(always)]
fn chroma_pairs_one_by_one(rgb: &mut [u8], luma: &[u8], u: &[u8], v: &[u8], full: bool) {
    let pairs = rgb.chunks_exact_mut(6).zip(luma.chunks_exact(2));
    for (((px, l), &cu), &cv) in pairs.zip(u).zip(v) {
        let terms = chroma_terms(cu, cv, full);
        px[..3].copy_from_slice(&rgb_with(l[0], terms, full));
        px[3..].copy_from_slice(&rgb_with(l[1], terms, full));
    }
    let w = luma.len();
    if w % 2 == 1 {
        let terms = chroma_terms(u[w / 2], v[w / 2], full);
        rgb[3 * w - 3..3 * w].copy_from_slice(&rgb_with(luma[w - 1], terms, full));
    }
}

/// What a chroma pair adds to R, G and B (16.16 fixed point, coefficients from the BT.601
/// matrix), computed once for the pixels that share it.
#[inline]
pub(crate) fn chroma_terms(u: u8, v: u8, full: bool) -> [i32; 3] {
    let (d, e) = (u as i32 - 128, v as i32 - 128);
    if full {
        [91881 * e, -22554 * d - 46802 * e, 116130 * d]
    } else {
        [104597 * e, -25675 * d - 53279 * e, 132201 * d]
    }
}

/// One pixel from its luma and the [`chroma_terms`] of its chroma.
#[inline]
pub(crate) fn rgb_with(y: u8, terms: [i32; 3], full: bool) -> [u8; 3] {
    let c = luma_term(y, full);
    terms.map(|t| channel(c, t))
}

/// What the luma gives each of R, G and B (16.16 fixed point).
#[inline(always)]
fn luma_term(y: u8, full: bool) -> i32 {
    if full {
        (y as i32) << 16
    } else {
        (y as i32 - 16) * 76309
    }
}

/// One 8-bit channel from the luma's and the chroma's terms, rounded.
#[inline(always)]
fn channel(luma: i32, chroma: i32) -> u8 {
    ((luma + chroma + 32768) >> 16).clamp(0, 255) as u8
}

/// BT.601 RGB -> limited-range YUV, one pixel, as f32 (so chroma can be averaged before rounding).
#[inline]
pub(crate) fn rgb_to_yuv_f32(p: [u8; 3]) -> [f32; 3] {
    let (r, g, b) = (p[0] as f32, p[1] as f32, p[2] as f32);
    [
        16.0 + (65.481 * r + 128.553 * g + 24.966 * b) / 255.0,
        128.0 + (-37.797 * r - 74.203 * g + 112.0 * b) / 255.0,
        128.0 + (112.0 * r - 93.786 * g - 18.214 * b) / 255.0,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_of_chroma_pairs_convert_as_pixels_one_by_one() {
        // Widths below, at and past the 16-pixel blocks, odd ones included.
        for w in [1usize, 2, 15, 16, 17, 33, 48, 721] {
            let luma: Vec<u8> = (0..w).map(|x| (x * 37 % 256) as u8).collect();
            let u: Vec<u8> = (0..w.div_ceil(2)).map(|x| (x * 59 % 256) as u8).collect();
            let v: Vec<u8> = (0..w.div_ceil(2))
                .map(|x| (255 - x * 23 % 256) as u8)
                .collect();
            for full in [false, true] {
                let mut rgb = vec![0u8; 3 * w];
                chroma_pairs_to_rgb(&mut rgb, &luma, &u, &v, full);
                for x in 0..w {
                    let want = yuv_to_rgb(luma[x], u[x / 2], v[x / 2], full);
                    assert_eq!(
                        rgb[3 * x..3 * x + 3],
                        want,
                        "width {w}, pixel {x}, full {full}"
                    );
                }
            }
        }
    }

    #[test]
    fn natural_order() {
        let mut v = vec!["f10.png", "f2.png", "f1.png", "f02.png", "g.png", "f.png"];
        v.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(
            v,
            ["f.png", "f1.png", "f2.png", "f02.png", "f10.png", "g.png"]
        );
    }

    #[test]
    fn yuv_round_trip_is_close() {
        for &p in &[[0u8, 0, 0], [255, 255, 255], [200, 30, 90], [12, 240, 128]] {
            let [y, u, v] = rgb_to_yuv_f32(p);
            let q = yuv_to_rgb(y.round() as u8, u.round() as u8, v.round() as u8, false);
            for k in 0..3 {
                assert!((p[k] as i32 - q[k] as i32).abs() <= 2, "{p:?} -> {q:?}");
            }
        }
    }

    /// What `out` hands out: frames by index, and the frames each damage report names.
    fn handed_out(out: &mut Output) -> (Vec<usize>, Vec<Range<usize>>) {
        let (mut frames, mut lost) = (Vec::new(), Vec::new());
        while let Some((item, _)) = out.pop() {
            match item {
                Ok(f) => frames.push(f.index),
                Err(damage) => lost.push(damage.frames),
            }
        }
        (frames, lost)
    }

    #[test]
    fn pictures_released_out_of_order_wait_for_those_before_them() {
        let frame = |index| Frame {
            index,
            timestamp_s: index as f64,
            rgb: image::RgbImage::new(1, 1),
        };
        let mut out = Output::default();
        for d in [0, 2, 3, 1, 4] {
            out.frame(frame(d));
        }
        assert_eq!(handed_out(&mut out), ((0..5).collect(), vec![]));
        // Frame 5 never comes: it is reported once REORDER_WINDOW frames wait on it, and a
        // picture of it released later than that is not handed out after its successors.
        out.complain(5, "sample 5 is damaged".into());
        for d in 6..7 + REORDER_WINDOW {
            out.frame(frame(d));
        }
        out.frame(frame(5));
        let (frames, lost) = handed_out(&mut out);
        assert_eq!(lost, vec![5..6]);
        assert_eq!(frames, (6..7 + REORDER_WINDOW).collect::<Vec<_>>());
        // Frames held at the end come out, after the report of those missing before them.
        out.frame(frame(20));
        out.missing_until(22);
        let (frames, lost) = handed_out(&mut out);
        assert_eq!((frames, lost), (vec![20], vec![15..20, 21..22]));
    }

    #[test]
    fn sniffing() {
        assert_eq!(sniff_bytes(b""), Detected::Empty);
        assert_eq!(sniff_bytes(b"\0\0\0\x20ftypisom"), Detected::Mp4);
        assert_eq!(sniff_bytes(b"GIF89a...."), Detected::Gif);
        assert_eq!(sniff_bytes(b"YUV4MPEG2 W2 H2"), Detected::Y4m);
        assert_eq!(
            sniff_bytes(b"\x1a\x45\xdf\xa3\x9f\x42\x86\x81\x01\x42\x82\x84webm"),
            Detected::Matroska { webm: true }
        );
        assert_eq!(sniff_bytes(b"hello world"), Detected::Unknown);
        assert_eq!(
            sniff_bytes(b"\0\0\0\x1cftypavif\0\0\0\0"),
            Detected::Other("HEIF/AVIF image")
        );
    }
}
