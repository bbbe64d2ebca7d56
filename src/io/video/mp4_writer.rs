//! MP4 output: RGB frames encoded to H.264 by OpenH264 (Constrained Baseline, the encoder the
//! default build already links for decoding) in a minimal ISO-BMFF file, one video track and
//! one chunk, that every player and our own reader open. For `facetrace synth` and for the tests
//! that need MP4 clips.

use crate::error::{Error, Result};
use image::RgbImage;
use openh264::encoder::{BitRate, Encoder, EncoderConfig, FrameRate, RateControlMode};
use openh264::formats::{RgbSliceU8, YUVBuffer};
use openh264::OpenH264API;
use std::path::{Path, PathBuf};

/// One coded picture, length-prefixed (AVCC) as MP4 stores it.
pub struct Sample {
    pub data: Vec<u8>,
    pub is_sync: bool,
    /// Composition offset in timescale units (B-frames); 0 for OpenH264 output.
    pub cts_offset: u32,
}

/// An H.264 stream ready to mux: its parameter sets and samples in decode order.
pub struct H264Track {
    pub sps: Vec<u8>,
    pub pps: Vec<u8>,
    pub samples: Vec<Sample>,
    pub width: u32,
    pub height: u32,
}

/// Encodes RGB frames of one size to H.264.
pub struct H264Encoder {
    encoder: Encoder,
    track: H264Track,
    label: PathBuf,
}

impl H264Encoder {
    /// An encoder for `width` x `height` frames (both even, within the video module's limits)
    /// at `fps`; `label` names the output in errors.
    pub fn new(width: u32, height: u32, fps: f64, label: impl Into<PathBuf>) -> Result<Self> {
        let label = label.into();
        let bad = |msg: String| Err(super::video_err(&label, msg));
        if !width.is_multiple_of(2) || !height.is_multiple_of(2) || width == 0 || height == 0 {
            return bad(format!(
                "H.264 needs even frame sizes, not {width} x {height}"
            ));
        }
        if width > super::MAX_DIMENSION || height > super::MAX_DIMENSION {
            return bad(format!(
                "{width} x {height} is larger than {}",
                super::MAX_DIMENSION
            ));
        }
        if !(fps.is_finite() && fps > 0.0) {
            return bad(format!("frame rate {fps} is not positive"));
        }
        let config = EncoderConfig::new()
            .bitrate(BitRate::from_bps(4_000_000))
            .max_frame_rate(FrameRate::from_hz(fps as f32))
            .rate_control_mode(RateControlMode::Quality)
            // Every frame coded (OpenH264 warns that rate control then cannot hold the bitrate).
            .skip_frames(false);
        let encoder = Encoder::with_api_config(OpenH264API::from_source(), config)
            .map_err(|e| super::video_err(&label, format!("H.264 encoder: {e}")))?;
        Ok(H264Encoder {
            encoder,
            track: H264Track {
                sps: Vec::new(),
                pps: Vec::new(),
                samples: Vec::new(),
                width,
                height,
            },
            label,
        })
    }

    /// Encodes the next frame; `keyframe` forces an IDR picture.
    pub fn encode(&mut self, img: &RgbImage, keyframe: bool) -> Result<()> {
        let (w, h) = (self.track.width, self.track.height);
        if img.dimensions() != (w, h) {
            return Err(super::video_err(
                &self.label,
                format!("frame is {:?}, the video {w} x {h}", img.dimensions()),
            ));
        }
        let yuv =
            YUVBuffer::from_rgb8_source(RgbSliceU8::new(img.as_raw(), (w as usize, h as usize)));
        if keyframe {
            self.encoder.force_intra_frame();
        }
        let bs = self
            .encoder
            .encode(&yuv)
            .map_err(|e| super::video_err(&self.label, format!("H.264 encoder: {e}")))?;
        let mut data = Vec::new();
        let mut is_sync = false;
        for l in 0..bs.num_layers() {
            let Some(layer) = bs.layer(l) else { continue };
            for k in 0..layer.nal_count() {
                let Some(nal) = layer.nal_unit(k).map(strip_start_code) else {
                    continue;
                };
                match nal.first().map(|b| b & 0x1f) {
                    Some(7) => self.track.sps = nal.to_vec(),
                    Some(8) => self.track.pps = nal.to_vec(),
                    Some(t) => {
                        is_sync |= t == 5;
                        data.extend_from_slice(&(nal.len() as u32).to_be_bytes());
                        data.extend_from_slice(nal);
                    }
                    None => {}
                }
            }
        }
        if data.is_empty() {
            return Err(super::video_err(
                &self.label,
                format!("the encoder skipped frame {}", self.track.samples.len()),
            ));
        }
        self.track.samples.push(Sample {
            data,
            is_sync,
            cts_offset: 0,
        });
        Ok(())
    }

    pub fn finish(self) -> H264Track {
        self.track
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

/// Writes frames to an MP4 file: H.264 with a keyframe every `gop` frames, the samples held in
/// memory until [`Mp4Writer::finish`] writes the file (a few MB per minute at 480 x 360).
pub struct Mp4Writer {
    path: PathBuf,
    fps: f64,
    gop: usize,
    encoder: H264Encoder,
    /// Each frame's presentation time, seconds from the first.
    times: Vec<f64>,
}

impl Mp4Writer {
    pub fn create(path: impl AsRef<Path>, width: u32, height: u32, fps: f64) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        Ok(Mp4Writer {
            encoder: H264Encoder::new(width, height, fps, &path)?,
            path,
            fps,
            gop: (fps.round() as usize).max(1) * 2,
            times: Vec::new(),
        })
    }

    /// The next frame, at the constant frame rate.
    pub fn write_frame(&mut self, img: &RgbImage) -> Result<()> {
        let t = self.times.len() as f64 / self.fps;
        self.write_frame_at(img, t)
    }

    /// The next frame, shown at `timestamp_s` (after the frame before: a live camera's own
    /// timing, kept so that a recording replays with it).
    pub fn write_frame_at(&mut self, img: &RgbImage, timestamp_s: f64) -> Result<()> {
        if let Some(&last) = self.times.last() {
            if timestamp_s.is_nan() || timestamp_s <= last {
                return Err(super::video_err(
                    &self.path,
                    format!("frame at {timestamp_s} s does not come after the one at {last} s"),
                ));
            }
        }
        let keyframe = self.encoder.track.samples.len().is_multiple_of(self.gop);
        self.encoder.encode(img, keyframe)?;
        self.times.push(timestamp_s);
        Ok(())
    }

    /// Frames written so far.
    pub fn frames(&self) -> usize {
        self.times.len()
    }

    /// Writes the file ("faststart": the index before the data).
    pub fn finish(self) -> Result<PathBuf> {
        // Timescale 90 kHz; the last frame lasts one nominal interval.
        let ticks = |s: f64| (s * 90_000.0).round() as u64;
        let nominal = ticks(1.0 / self.fps).max(1) as u32;
        let durations: Vec<u32> = self
            .times
            .windows(2)
            .map(|w| (ticks(w[1]) - ticks(w[0])).clamp(1, u32::MAX as u64) as u32)
            .chain((!self.times.is_empty()).then_some(nominal))
            .collect();
        let bytes = mux_mp4_timed(&self.encoder.finish(), 90_000, &durations, true);
        std::fs::write(&self.path, bytes).map_err(|e| Error::io(&self.path, e))?;
        Ok(self.path)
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

/// A minimal, valid MP4: one H.264 track, one chunk, constant frame duration `frame_dur` in
/// units of `timescale`. `moov_first` gives a "faststart" layout.
pub fn mux_mp4(t: &H264Track, timescale: u32, frame_dur: u32, moov_first: bool) -> Vec<u8> {
    mux_mp4_timed(t, timescale, &vec![frame_dur; t.samples.len()], moov_first)
}

/// [`mux_mp4`] with each sample's own duration (one per sample, in decode order).
fn mux_mp4_timed(t: &H264Track, timescale: u32, durations: &[u32], moov_first: bool) -> Vec<u8> {
    let ftyp = bx(
        b"ftyp",
        &cat(&[b"isom", &0x200u32.to_be_bytes(), b"isomavc1mp41"]),
    );
    let mdat_payload: Vec<u8> = t.samples.iter().flat_map(|s| s.data.clone()).collect();
    let mdat = bx(b"mdat", &mdat_payload);
    // The chunk offset depends on the moov size, which does not depend on the offset's value.
    let probe = moov(t, timescale, durations, 0);
    let data_start = if moov_first {
        ftyp.len() + probe.len() + 8
    } else {
        ftyp.len() + 8
    };
    let moov = moov(t, timescale, durations, data_start as u32);
    if moov_first {
        cat(&[&ftyp, &moov, &mdat])
    } else {
        cat(&[&ftyp, &mdat, &moov])
    }
}

fn moov(t: &H264Track, timescale: u32, durations: &[u32], chunk_offset: u32) -> Vec<u8> {
    let n = t.samples.len() as u32;
    let duration = durations
        .iter()
        .map(|&d| d as u64)
        .sum::<u64>()
        .min(u32::MAX as u64) as u32;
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
    // Runs of equal durations, as (count, duration) entries.
    let mut runs: Vec<(u32, u32)> = Vec::new();
    for &d in durations {
        match runs.last_mut() {
            Some((count, dur)) if *dur == d => *count += 1,
            _ => runs.push((1, d)),
        }
    }
    let mut stts_body = be(runs.len() as u32).to_vec();
    for (count, dur) in runs {
        stts_body.extend_from_slice(&be(count));
        stts_body.extend_from_slice(&be(dur));
    }
    let stts = full(b"stts", 0, &stts_body);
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
