//! Helpers for tests/video.rs: drawn test frames, encoded to H.264 and muxed to MP4 by the
//! library's writer (src/video/mp4_writer.rs), so the MP4 tests need nothing but cargo.

#![allow(dead_code)]

// Not every test file that includes this module uses all of them.
#[allow(unused_imports)]
pub use facetrace::io::video::mp4_writer::{mux_mp4, H264Encoder, H264Track};
use image::RgbImage;

pub const W: u32 = 96;
pub const H: u32 = 64;
/// Rows 0..CELL_H carry the frame index as 8 black/white cells, CELL_W wide.
const CELL_W: u32 = 12;
const CELL_H: u32 = 16;

/// Test frame `i`: its index in binary across the top, a moving square over a smooth gradient.
pub fn draw(i: usize, w: u32, h: u32) -> RgbImage {
    let sq = 14u32;
    let sx = (i as u32 * 5) % (w - sq);
    let sy = CELL_H + 4 + (i as u32 * 3) % h.saturating_sub(CELL_H + 4 + sq).max(1);
    RgbImage::from_fn(w, h, |x, y| {
        if y < CELL_H && x < 8 * CELL_W {
            let bit = (i >> (x / CELL_W)) & 1;
            let v = if bit == 1 { 230 } else { 25 };
            return image::Rgb([v, v, v]);
        }
        if x >= sx && x < sx + sq && y >= sy && y < sy + sq {
            return image::Rgb([200, 60, 40]);
        }
        let r = (40 + x * 150 / w + i as u32 * 2) as u8;
        let g = (60 + y * 120 / h) as u8;
        let b = (90 + (x + y) * 60 / (w + h)) as u8;
        image::Rgb([r, g, b])
    })
}

/// Reads back the index `draw` wrote (robust to codec noise: samples each cell's centre).
pub fn read_index(img: &RgbImage) -> usize {
    (0..8)
        .map(|k| {
            let p = img.get_pixel(k * CELL_W + CELL_W / 2, CELL_H / 2);
            let luma = (p[0] as u32 + p[1] as u32 + p[2] as u32) / 3;
            ((luma > 128) as usize) << k
        })
        .sum()
}

/// Mean absolute difference over all channels, outside the index strip.
pub fn mean_abs_diff(a: &RgbImage, b: &RgbImage) -> f64 {
    assert_eq!(a.dimensions(), b.dimensions());
    let w = a.width() as usize;
    let skip = CELL_H as usize * w * 3;
    let (a, b) = (&a.as_raw()[skip..], &b.as_raw()[skip..]);
    let s: u64 = a
        .iter()
        .zip(b)
        .map(|(&x, &y)| (x as i32 - y as i32).unsigned_abs() as u64)
        .sum();
    s as f64 / a.len() as f64
}

/// Encodes `n` drawn frames with OpenH264 (Constrained Baseline), an IDR every `gop` frames.
pub fn encode_h264(n: usize, gop: usize) -> H264Track {
    let frames: Vec<RgbImage> = (0..n).map(|i| draw(i, W, H)).collect();
    encode_frames(&frames, gop)
}

/// Encodes `frames` with OpenH264 (Constrained Baseline) at 24 fps, an IDR every `gop` frames.
pub fn encode_frames(frames: &[RgbImage], gop: usize) -> H264Track {
    let (w, h) = frames[0].dimensions();
    let mut enc = H264Encoder::new(w, h, 24.0, "test clip").unwrap();
    for (i, f) in frames.iter().enumerate() {
        enc.encode(f, i % gop == 0).unwrap();
    }
    enc.finish()
}

/// Where each sample of `track` lies in `mp4`, muxed from it with the index first (the media
/// data is the samples back to back).
pub fn sample_offsets(mp4: &[u8], track: &H264Track) -> Vec<usize> {
    let mut at = find(mp4, b"mdat").unwrap() + 4;
    track
        .samples
        .iter()
        .map(|s| {
            let o = at;
            at += s.data.len();
            o
        })
        .collect()
}

/// `frames` as an animated GIF (each frame its own palette, `delay_cs` apart), with the byte
/// offset where each frame's blocks start.
pub fn gif_of(frames: &[RgbImage], delay_cs: u16) -> (Vec<u8>, Vec<usize>) {
    let (w, h) = frames[0].dimensions();
    let mut enc = gif::Encoder::new(Vec::new(), w as u16, h as u16, &[]).unwrap();
    let mut starts = Vec::new();
    for img in frames {
        starts.push(enc.get_ref().len());
        let mut f = gif::Frame::from_rgb_speed(w as u16, h as u16, img.as_raw(), 10);
        f.delay = delay_cs;
        enc.write_frame(&f).unwrap();
    }
    (enc.into_inner().unwrap(), starts)
}

/// Breaks the pixels of the GIF frame whose blocks start at `at`: its first LZW sub-block is
/// overwritten with all-ones codes, which no decoder accepts, the block lengths kept (so the
/// file's structure and every other frame stay intact).
pub fn break_gif_frame(gif: &mut [u8], mut at: usize) {
    if gif[at..].starts_with(&[0x21, 0xf9]) {
        at += 8; // graphic control extension
    }
    assert_eq!(gif[at], 0x2c, "an image descriptor");
    let flags = gif[at + 9];
    at += 10;
    if flags & 0x80 != 0 {
        at += 3 << ((flags & 7) + 1); // local colour table
    }
    at += 1; // LZW minimum code size
    let len = gif[at] as usize;
    gif[at + 1..at + 1 + len].fill(0xff);
}

/// Deterministic noise for corruption tests.
pub struct XorShift(pub u64);

impl XorShift {
    pub fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }

    pub fn bytes(&mut self, n: usize) -> Vec<u8> {
        (0..n).map(|_| self.next() as u8).collect()
    }
}

/// Finds the first occurrence of a box type's four bytes.
pub fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}
