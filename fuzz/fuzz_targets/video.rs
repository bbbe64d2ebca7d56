//! The video container path: `video::open` on any bytes (raw, or an edited MP4, Y4M or GIF, or
//! the MP4 with damage inside its samples only, the container intact), then decoding and
//! seeking. Never panics; every frame has the declared size; frames and damage reports come in
//! display order, and a report never stops the stream.
#![no_main]

use facetrace::io::video::{self, Y4mChroma, Y4mWriter};
use libfuzzer_sys::fuzz_target;
use std::path::PathBuf;
use std::sync::OnceLock;

static MP4: &[u8] = include_bytes!("../../tests/data/high_bframes.mp4");

fn y4m() -> &'static [u8] {
    static B: OnceLock<Vec<u8>> = OnceLock::new();
    B.get_or_init(|| {
        let mut out = Vec::new();
        let mut w = Y4mWriter::new(&mut out, "base.y4m", 16, 8, 25.0, Y4mChroma::C420).unwrap();
        for k in 0..3u8 {
            let img = image::RgbImage::from_fn(16, 8, |x, y| {
                image::Rgb([x as u8 * 16, y as u8 * 32, k * 80])
            });
            w.write_frame(&img).unwrap();
        }
        w.finish().unwrap();
        out
    })
}

fn gif() -> &'static [u8] {
    static B: OnceLock<Vec<u8>> = OnceLock::new();
    B.get_or_init(|| {
        let mut out = Vec::new();
        {
            let palette = [0, 0, 0, 255, 255, 255, 255, 0, 0, 0, 0, 255];
            let mut e = gif::Encoder::new(&mut out, 8, 6, &palette).unwrap();
            for k in 0..3u8 {
                let mut f = gif::Frame::default();
                f.width = 8 - k as u16;
                f.height = 6;
                f.left = k as u16;
                f.delay = 4;
                f.dispose = [
                    gif::DisposalMethod::Keep,
                    gif::DisposalMethod::Background,
                    gif::DisposalMethod::Previous,
                ][k as usize];
                f.transparent = Some(3);
                f.buffer = (0..f.width as usize * 6)
                    .map(|i| ((i + k as usize) % 4) as u8)
                    .collect::<Vec<u8>>()
                    .into();
                e.write_frame(&f).unwrap();
            }
        }
        out
    })
}

fn path() -> &'static PathBuf {
    static P: OnceLock<PathBuf> = OnceLock::new();
    P.get_or_init(|| {
        let dir = std::path::Path::new("/dev/shm");
        let dir = if dir.is_dir() {
            dir.to_path_buf()
        } else {
            std::env::temp_dir()
        };
        dir.join(format!("facetrace-fuzz-{}.bin", std::process::id()))
    })
}

/// The committed MP4's media data: where its samples lie.
fn samples() -> std::ops::Range<usize> {
    let at = MP4
        .windows(4)
        .position(|w| w == b"mdat")
        .expect("an mdat box")
        - 4;
    let size = u32::from_be_bytes([MP4[at], MP4[at + 1], MP4[at + 2], MP4[at + 3]]) as usize;
    at + 8..at + size
}

fuzz_target!(|data: &[u8]| {
    let kind = data.first().map_or(0, |m| (m >> 1) % 4);
    let file = match (kind, data) {
        (3, [mode, edits @ ..]) if mode % 2 == 1 => {
            facetrace_fuzz::edit_within(MP4, edits, samples())
        }
        _ => {
            let base = match kind {
                1 => y4m(),
                2 => gif(),
                _ => MP4,
            };
            facetrace_fuzz::file_from(data, base).0
        }
    };
    std::fs::write(path(), &file).unwrap();
    let Ok(mut src) = video::open(path()) else {
        return;
    };
    let (w, h) = src.size();
    assert!(w >= 1 && h >= 1 && w <= video::MAX_DIMENSION && h <= video::MAX_DIMENSION);
    let check = |f: &video::Frame| {
        assert_eq!(f.rgb.dimensions(), (w, h));
        assert!(f.timestamp_s.is_finite());
    };
    let mut next = 0;
    for _ in 0..40 {
        match src.next_frame() {
            Ok(Some(f)) => {
                check(&f);
                assert_eq!(f.index, next, "frames in display order");
                next += 1;
            }
            Ok(None) => break,
            Err(facetrace::Error::Damaged { damage, .. }) => {
                assert_eq!(damage.frames.start, next, "{damage}");
                assert!(!damage.frames.is_empty(), "{damage}");
                next = damage.frames.end;
            }
            Err(_) => {
                assert!(
                    matches!(src.next_frame(), Ok(None)),
                    "the stream is over after an error other than damage"
                );
                break;
            }
        }
        assert_eq!(src.position(), next);
    }
    if let Some(n) = src.frame_count() {
        for i in [n / 2, 0, n] {
            if src.seek(i).is_ok() {
                if let Ok(Some(f)) = src.next_frame() {
                    check(&f);
                }
            }
        }
        assert!(src.seek(n + 1).is_err());
    }
});
