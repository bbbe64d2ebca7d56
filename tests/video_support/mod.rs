//! Helpers for tests/video.rs: drawn test frames, an H.264 encoder run (OpenH264) and a minimal
//! MP4 muxer, so the MP4 tests need nothing but cargo.

#![allow(dead_code)]

use image::RgbImage;
use openh264::encoder::{BitRate, Encoder, EncoderConfig, FrameRate, RateControlMode};
use openh264::formats::{RgbSliceU8, YUVBuffer};
use openh264::OpenH264API;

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

/// One coded picture, length-prefixed (AVCC) as MP4 stores it.
pub struct Sample {
    pub data: Vec<u8>,
    pub is_sync: bool,
    /// Composition offset in timescale units (B-frames); 0 for OpenH264 output.
    pub cts_offset: u32,
}

pub struct H264Track {
    pub sps: Vec<u8>,
    pub pps: Vec<u8>,
    pub samples: Vec<Sample>,
    pub width: u32,
    pub height: u32,
}

/// Encodes `n` drawn frames with OpenH264 (Constrained Baseline), an IDR every `gop` frames.
pub fn encode_h264(n: usize, gop: usize) -> H264Track {
    let config = EncoderConfig::new()
        .bitrate(BitRate::from_bps(4_000_000))
        .max_frame_rate(FrameRate::from_hz(24.0))
        .rate_control_mode(RateControlMode::Quality)
        // Every frame coded (OpenH264 warns that rate control then cannot hold the bitrate).
        .skip_frames(false);
    let mut enc = Encoder::with_api_config(OpenH264API::from_source(), config).unwrap();
    let (mut sps, mut pps) = (Vec::new(), Vec::new());
    let mut samples = Vec::new();
    for i in 0..n {
        let img = draw(i, W, H);
        let yuv =
            YUVBuffer::from_rgb8_source(RgbSliceU8::new(img.as_raw(), (W as usize, H as usize)));
        if i % gop == 0 {
            enc.force_intra_frame();
        }
        let bs = enc.encode(&yuv).unwrap();
        let mut data = Vec::new();
        let mut is_sync = false;
        for l in 0..bs.num_layers() {
            let layer = bs.layer(l).unwrap();
            for k in 0..layer.nal_count() {
                let nal = strip_start_code(layer.nal_unit(k).unwrap());
                match nal[0] & 0x1f {
                    7 => sps = nal.to_vec(),
                    8 => pps = nal.to_vec(),
                    t => {
                        is_sync |= t == 5;
                        data.extend_from_slice(&(nal.len() as u32).to_be_bytes());
                        data.extend_from_slice(nal);
                    }
                }
            }
        }
        assert!(!data.is_empty(), "encoder skipped frame {i}");
        samples.push(Sample {
            data,
            is_sync,
            cts_offset: 0,
        });
    }
    H264Track {
        sps,
        pps,
        samples,
        width: W,
        height: H,
    }
}

fn strip_start_code(nal: &[u8]) -> &[u8] {
    if nal.starts_with(&[0, 0, 0, 1]) {
        &nal[4..]
    } else if nal.starts_with(&[0, 0, 1]) {
        &nal[3..]
    } else {
        nal
    }
}

fn bx(typ: &[u8; 4], body: &[u8]) -> Vec<u8> {
    let mut v = ((body.len() + 8) as u32).to_be_bytes().to_vec();
    v.extend_from_slice(typ);
    v.extend_from_slice(body);
    v
}

fn full(typ: &[u8; 4], version_flags: u32, body: &[u8]) -> Vec<u8> {
    let mut b = version_flags.to_be_bytes().to_vec();
    b.extend_from_slice(body);
    bx(typ, &b)
}

fn cat(parts: &[&[u8]]) -> Vec<u8> {
    parts.concat()
}

const MATRIX: [u32; 9] = [0x10000, 0, 0, 0, 0x10000, 0, 0, 0, 0x40000000];

fn matrix() -> Vec<u8> {
    MATRIX.iter().flat_map(|v| v.to_be_bytes()).collect()
}

/// A minimal, valid MP4: one H.264 track, one chunk. `moov_first` gives a "faststart" layout.
pub fn mux_mp4(t: &H264Track, timescale: u32, frame_dur: u32, moov_first: bool) -> Vec<u8> {
    let ftyp = bx(
        b"ftyp",
        &cat(&[b"isom", &0x200u32.to_be_bytes(), b"isomavc1mp41"]),
    );
    let mdat_payload: Vec<u8> = t.samples.iter().flat_map(|s| s.data.clone()).collect();
    let mdat = bx(b"mdat", &mdat_payload);
    // The chunk offset depends on the moov size, which does not depend on the offset's value.
    let probe = moov(t, timescale, frame_dur, 0);
    let data_start = if moov_first {
        ftyp.len() + probe.len() + 8
    } else {
        ftyp.len() + 8
    };
    let moov = moov(t, timescale, frame_dur, data_start as u32);
    if moov_first {
        cat(&[&ftyp, &moov, &mdat])
    } else {
        cat(&[&ftyp, &mdat, &moov])
    }
}

fn moov(t: &H264Track, timescale: u32, frame_dur: u32, chunk_offset: u32) -> Vec<u8> {
    let n = t.samples.len() as u32;
    let duration = n * frame_dur;
    let be = |v: u32| v.to_be_bytes();
    let mvhd = full(
        b"mvhd",
        0,
        &cat(&[
            &be(0),
            &be(0),
            &be(timescale),
            &be(duration),
            &be(0x10000),
            &0x100u16.to_be_bytes(),
            &[0; 10],
            &matrix(),
            &[0; 24],
            &be(2),
        ]),
    );
    let tkhd = full(
        b"tkhd",
        3,
        &cat(&[
            &be(0),
            &be(0),
            &be(1),
            &be(0),
            &be(duration),
            &[0; 8],
            &[0; 8],
            &matrix(),
            &be(t.width << 16),
            &be(t.height << 16),
        ]),
    );
    let mdhd = full(
        b"mdhd",
        0,
        &cat(&[
            &be(0),
            &be(0),
            &be(timescale),
            &be(duration),
            &[0x55, 0xc4, 0, 0],
        ]),
    );
    let hdlr = full(
        b"hdlr",
        0,
        &cat(&[&be(0), b"vide", &[0; 12], b"VideoHandler\0"]),
    );
    let vmhd = full(b"vmhd", 1, &[0; 8]);
    let dref = full(b"dref", 0, &cat(&[&be(1), &full(b"url ", 1, &[])]));
    let dinf = bx(b"dinf", &dref);

    let avcc = bx(
        b"avcC",
        &cat(&[
            &[1, t.sps[1], t.sps[2], t.sps[3], 0xff, 0xe1],
            &(t.sps.len() as u16).to_be_bytes(),
            &t.sps,
            &[1],
            &(t.pps.len() as u16).to_be_bytes(),
            &t.pps,
        ]),
    );
    let avc1 = bx(
        b"avc1",
        &cat(&[
            &[0; 6],
            &1u16.to_be_bytes(),
            &[0; 16],
            &(t.width as u16).to_be_bytes(),
            &(t.height as u16).to_be_bytes(),
            &be(0x480000),
            &be(0x480000),
            &be(0),
            &1u16.to_be_bytes(),
            &[0; 32],
            &0x18u16.to_be_bytes(),
            &0xffffu16.to_be_bytes(),
            &avcc,
        ]),
    );
    let stsd = full(b"stsd", 0, &cat(&[&be(1), &avc1]));
    let stts = full(b"stts", 0, &cat(&[&be(1), &be(n), &be(frame_dur)]));
    let mut ctts_body = be(n).to_vec();
    for s in &t.samples {
        ctts_body.extend_from_slice(&be(1));
        ctts_body.extend_from_slice(&be(s.cts_offset));
    }
    let has_ctts = t.samples.iter().any(|s| s.cts_offset != 0);
    let ctts = if has_ctts {
        full(b"ctts", 0, &ctts_body)
    } else {
        Vec::new()
    };
    let syncs: Vec<u32> = (0..n)
        .filter(|&i| t.samples[i as usize].is_sync)
        .map(|i| i + 1)
        .collect();
    let mut stss_body = be(syncs.len() as u32).to_vec();
    syncs
        .iter()
        .for_each(|s| stss_body.extend_from_slice(&be(*s)));
    let stss = full(b"stss", 0, &stss_body);
    let stsc = full(b"stsc", 0, &cat(&[&be(1), &be(1), &be(n), &be(1)]));
    let mut stsz_body = cat(&[&be(0), &be(n)]);
    t.samples
        .iter()
        .for_each(|s| stsz_body.extend_from_slice(&be(s.data.len() as u32)));
    let stsz = full(b"stsz", 0, &stsz_body);
    let stco = full(b"stco", 0, &cat(&[&be(1), &be(chunk_offset)]));
    let stbl = bx(
        b"stbl",
        &cat(&[&stsd, &stts, &ctts, &stss, &stsc, &stsz, &stco]),
    );
    let minf = bx(b"minf", &cat(&[&vmhd, &dinf, &stbl]));
    let mdia = bx(b"mdia", &cat(&[&mdhd, &hdlr, &minf]));
    let trak = bx(b"trak", &cat(&[&tkhd, &mdia]));
    bx(b"moov", &cat(&[&mvhd, &trak]))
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
