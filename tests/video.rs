//! Video input on clips the tests draw themselves: PNG folder, GIF, Y4M, H.264 MP4 (encoded
//! here with OpenH264, plus one committed High-profile file with B-frames, tests/data/README.md).

mod video_support;

use std::path::{Path, PathBuf};

use facetrace::io::video::{self, FrameSource, Y4mChroma, Y4mWriter};
use image::RgbImage;
use video_support::*;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("facetrace-video-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

const HIGH_MP4: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/high_bframes.mp4");
/// Frames and rate of the committed file (see tests/data/README.md).
const HIGH_FRAMES: usize = 30;

/// A source read to its end.
#[derive(Default)]
struct Drained {
    frames: Vec<video::Frame>,
    /// The damage reports, in order.
    damage: Vec<video::Damage>,
    /// The error that ended the stream early, if one did.
    end: Option<String>,
}

impl Drained {
    fn clean(&self) -> bool {
        self.damage.is_empty() && self.end.is_none()
    }

    /// The display indices reported lost.
    fn lost(&self) -> Vec<usize> {
        self.damage.iter().flat_map(|d| d.frames.clone()).collect()
    }
}

/// Reads a source to its end, checking the damage policy on the way: frames and damage reports
/// come in display order, each report moves the position past its frames, and together they
/// cover every index from the start to the frame count (unless an error ends the stream, after
/// which it is over).
fn drain(src: &mut dyn FrameSource) -> Drained {
    let mut d = Drained::default();
    let mut next = src.position();
    loop {
        match src.next_frame() {
            Ok(Some(f)) => {
                assert_eq!(
                    f.index, next,
                    "frames in display order, none skipped unreported"
                );
                next += 1;
                d.frames.push(f);
            }
            Ok(None) => {
                if let Some(n) = src.frame_count() {
                    assert_eq!(next, n, "every frame handed out or reported lost");
                }
                return d;
            }
            Err(facetrace::Error::Damaged { damage, .. }) => {
                // Shown with --nocapture, to read the messages users get.
                eprintln!("damaged: {damage}");
                assert_eq!(damage.frames.start, next, "{damage}");
                assert!(!damage.frames.is_empty(), "{damage}");
                next = damage.frames.end;
                d.damage.push(damage);
            }
            Err(e) => {
                eprintln!("after {} frames: {e}", d.frames.len());
                assert!(
                    matches!(src.next_frame(), Ok(None)),
                    "the stream is over after an error other than damage"
                );
                d.end = Some(e.to_string());
                return d;
            }
        }
        assert_eq!(src.position(), next);
        assert!(next <= 100_000, "the stream does not end");
    }
}

/// Every frame is the drawn one: index strip exact, picture within `tol` mean abs error.
fn check_frames(frames: &[video::Frame], first: usize, fps: f64, tol: f64) {
    for (k, f) in frames.iter().enumerate() {
        let i = first + k;
        assert_eq!(f.index, i);
        assert_eq!(
            read_index(&f.rgb),
            i % 256,
            "frame {i} shows another picture"
        );
        let d = mean_abs_diff(&f.rgb, &draw(i, f.rgb.width(), f.rgb.height()));
        assert!(d <= tol, "frame {i}: mean abs diff {d:.2} > {tol}");
        assert!(
            (f.timestamp_s - i as f64 / fps).abs() < 1e-6,
            "frame {i} at {}",
            f.timestamp_s
        );
    }
}

fn check_seeks(src: &mut dyn FrameSource, n: usize, fps: f64, tol: f64) {
    for &i in &[n / 2 + 1, 2, n - 1, 0, n / 3, n / 3 + 1] {
        let f = src.frame_at(i).unwrap();
        check_frames(std::slice::from_ref(&f), i, fps, tol);
        assert_eq!(src.position(), i + 1);
    }
    src.seek(n).unwrap();
    assert!(src.next_frame().unwrap().is_none());
    assert!(src.seek(n + 1).is_err());
}

// ---------- image folders ----------

#[test]
fn png_folder_in_natural_order() {
    let dir = tmp("png");
    for i in 0..12 {
        draw(i, W, H)
            .save(dir.join(format!("f{}.png", i + 1)))
            .unwrap();
    }
    std::fs::write(dir.join("notes.txt"), "not a frame").unwrap();
    let mut src = video::open(&dir).unwrap();
    assert_eq!(src.frame_count(), Some(12));
    assert_eq!(src.size(), (W, H));
    assert_eq!(src.fps(), 25.0);
    let d = drain(src.as_mut());
    assert!(d.clean());
    assert_eq!(d.frames.len(), 12);
    // PNG is lossless: exact pixels ("f10" sorts after "f9").
    check_frames(&d.frames, 0, 25.0, 0.0);
    for f in &d.frames {
        assert_eq!(f.rgb, draw(f.index, W, H));
    }
    check_seeks(src.as_mut(), 12, 25.0, 0.0);
}

#[test]
fn folder_with_mixed_sizes_names_the_odd_file() {
    let dir = tmp("mixed");
    draw(0, W, H).save(dir.join("a1.png")).unwrap();
    draw(1, W, H).save(dir.join("a2.jpg")).unwrap();
    draw(2, W + 2, H).save(dir.join("a3.png")).unwrap();
    let e = video::open(&dir)
        .err()
        .expect("mixed sizes must fail")
        .to_string();
    assert!(e.contains("a3.png") && e.contains("98x64"), "{e}");
}

#[test]
fn jpeg_folder_and_a_damaged_frame() {
    let dir = tmp("jpg");
    for i in 0..4 {
        draw(i, W, H).save(dir.join(format!("{i:03}.jpg"))).unwrap();
    }
    let mut src = video::open(&dir).unwrap();
    let d = drain(src.as_mut());
    assert!(d.clean());
    check_frames(&d.frames, 0, 25.0, 6.0);
    // Damage frame 2 after opening: frames 0, 1 and 3, and a report of frame 2 naming the file.
    let bytes = std::fs::read(dir.join("002.jpg")).unwrap();
    std::fs::write(dir.join("002.jpg"), &bytes[..bytes.len() / 3]).unwrap();
    src.seek(0).unwrap();
    let d = drain(src.as_mut());
    assert_eq!(d.lost(), [2]);
    assert!(d.damage[0].reason.contains("002.jpg"), "{}", d.damage[0]);
    check_frames(&d.frames[..2], 0, 25.0, 6.0);
    check_frames(&d.frames[2..], 3, 25.0, 6.0);
}

#[test]
fn folder_with_three_unreadable_jpegs_gives_every_other_frame() {
    let dir = tmp("jpgbad");
    for i in 0..10 {
        draw(i, W, H).save(dir.join(format!("{i:03}.jpg"))).unwrap();
    }
    // Before opening: one cut short, one all noise, one empty.
    let cut = std::fs::read(dir.join("002.jpg")).unwrap();
    std::fs::write(dir.join("002.jpg"), &cut[..cut.len() / 2]).unwrap();
    std::fs::write(dir.join("005.jpg"), XorShift(5).bytes(3000)).unwrap();
    std::fs::write(dir.join("006.jpg"), b"").unwrap();
    let mut src = video::open(&dir).unwrap();
    assert_eq!(src.frame_count(), Some(10));
    let d = drain(src.as_mut());
    assert_eq!(d.lost(), [2, 5, 6]);
    for (r, name) in d.damage.iter().zip(["002.jpg", "005.jpg", "006.jpg"]) {
        assert!(r.reason.contains(name), "{r}");
    }
    let good: Vec<usize> = d.frames.iter().map(|f| f.index).collect();
    assert_eq!(good, [0, 1, 3, 4, 7, 8, 9]);
    for f in &d.frames {
        check_frames(std::slice::from_ref(f), f.index, 25.0, 6.0);
    }
    // Seeking onto a damaged frame reports it, then goes on.
    src.seek(5).unwrap();
    let d = drain(src.as_mut());
    assert_eq!(d.lost(), [5, 6]);
    assert_eq!(d.frames[0].index, 7);
}

// ---------- GIF ----------

/// `n` drawn frames as a GIF; returns where each frame's blocks start.
fn write_gif(path: &Path, n: usize, delay_cs: u16) -> Vec<usize> {
    let frames: Vec<RgbImage> = (0..n).map(|i| draw(i, W, H)).collect();
    let (bytes, starts) = gif_of(&frames, delay_cs);
    std::fs::write(path, bytes).unwrap();
    starts
}

#[test]
fn gif_frames_timing_and_seeking() {
    let dir = tmp("gif");
    let p = dir.join("clip.gif");
    write_gif(&p, 10, 4);
    let mut src = video::open(&p).unwrap();
    assert_eq!(src.info().container, "GIF");
    assert_eq!(src.frame_count(), Some(10));
    assert_eq!(src.size(), (W, H));
    assert!((src.fps() - 25.0).abs() < 1e-9);
    assert_eq!(src.timestamp_s(3), Some(0.12));
    let d = drain(src.as_mut());
    assert!(d.clean());
    // Palette quantisation costs a little.
    check_frames(&d.frames, 0, 25.0, 6.0);
    check_seeks(src.as_mut(), 10, 25.0, 6.0);
}

#[test]
fn gif_with_one_broken_frame_gives_every_other_frame() {
    let dir = tmp("gifbroken");
    let p = dir.join("clip.gif");
    let starts = write_gif(&p, 8, 4);
    let mut bytes = std::fs::read(&p).unwrap();
    break_gif_frame(&mut bytes, starts[4]);
    std::fs::write(&p, &bytes).unwrap();
    let mut src = video::open(&p).unwrap();
    assert_eq!(src.frame_count(), Some(8));
    let d = drain(src.as_mut());
    assert_eq!(d.lost(), [4]);
    assert!(
        d.damage[0].reason.contains("GIF frame 4 is damaged"),
        "{}",
        d.damage[0]
    );
    // Every frame covers the whole canvas, so the ones after the broken one are whole.
    check_frames(&d.frames[..4], 0, 25.0, 6.0);
    check_frames(&d.frames[4..], 5, 25.0, 6.0);
    // A seek past it composites without it; one onto it reports it.
    check_frames(&[src.frame_at(6).unwrap()], 6, 25.0, 6.0);
    src.seek(4).unwrap();
    let d = drain(src.as_mut());
    assert_eq!((d.lost(), d.frames.len()), (vec![4], 3));
}

#[test]
fn gif_composites_partial_and_transparent_frames() {
    let dir = tmp("gifpart");
    let p = dir.join("part.gif");
    let palette = [0u8, 0, 0, 255, 0, 0, 0, 255, 0, 0, 0, 255];
    {
        let mut out = std::fs::File::create(&p).unwrap();
        let mut enc = gif::Encoder::new(&mut out, 8, 8, &palette).unwrap();
        // Frame 0: all red. Frame 1: a 2x2 green patch at (3,4), keep. Frame 2: a 4x1 row at
        // (0,0) that is blue except a transparent pixel; disposed to background afterwards.
        // Frame 3: nothing but a transparent pixel.
        let frames = [
            (0, 0, 8, 8, vec![1u8; 64], None, gif::DisposalMethod::Keep),
            (3, 4, 2, 2, vec![2; 4], None, gif::DisposalMethod::Keep),
            (
                0,
                0,
                4,
                1,
                vec![3, 0, 3, 3],
                Some(0),
                gif::DisposalMethod::Background,
            ),
            (7, 7, 1, 1, vec![0], Some(0), gif::DisposalMethod::Keep),
        ];
        for (l, t, w, h, buf, transparent, dispose) in frames {
            let f = gif::Frame {
                left: l,
                top: t,
                width: w,
                height: h,
                buffer: buf.into(),
                transparent,
                dispose,
                delay: 10,
                ..Default::default()
            };
            enc.write_frame(&f).unwrap();
        }
    }
    let mut src = video::open(&p).unwrap();
    let d = drain(src.as_mut());
    assert!(d.clean());
    let f = d.frames;
    assert_eq!(f.len(), 4);
    let px = |k: usize, x, y| f[k].rgb.get_pixel(x, y).0;
    assert_eq!(px(0, 0, 0), [255, 0, 0]);
    assert_eq!(px(1, 3, 4), [0, 255, 0]);
    assert_eq!(px(1, 4, 5), [0, 255, 0]);
    assert_eq!(px(1, 5, 5), [255, 0, 0]);
    assert_eq!(px(2, 0, 0), [0, 0, 255]);
    assert_eq!(
        px(2, 1, 0),
        [255, 0, 0],
        "transparent pixel keeps the canvas"
    );
    // Frame 2 was disposed to background (black) before frame 3.
    assert_eq!(px(3, 0, 0), [0, 0, 0]);
    assert_eq!(px(3, 1, 0), [0, 0, 0]);
    assert_eq!(px(3, 4, 0), [255, 0, 0]);
    assert_eq!(px(3, 3, 4), [0, 255, 0]);
    // Seeking back recomposites from the start.
    assert_eq!(src.frame_at(1).unwrap().rgb, f[1].rgb);
    assert_eq!(src.frame_at(3).unwrap().rgb, f[3].rgb);
}

#[test]
fn truncated_gif_gives_frames_then_error() {
    let dir = tmp("giftrunc");
    let p = dir.join("clip.gif");
    write_gif(&p, 6, 4);
    let bytes = std::fs::read(&p).unwrap();
    for cut in [bytes.len() * 2 / 3, bytes.len() - 2, 40, 13, 6] {
        let q = dir.join(format!("cut{cut}.gif"));
        std::fs::write(&q, &bytes[..cut]).unwrap();
        match video::open(&q) {
            Ok(mut s) => {
                let d = drain(s.as_mut());
                assert!(d.frames.len() < 6, "cut at {cut}");
                check_frames(&d.frames, 0, 25.0, 6.0);
                assert!(!d.clean(), "cut at {cut}: no error");
            }
            Err(e) => assert!(cut < 800, "cut at {cut}: {e}"),
        }
    }
}

// ---------- Y4M ----------

fn write_y4m(path: &Path, n: usize, fps: f64, chroma: Y4mChroma) {
    let mut w = Y4mWriter::create(path, W, H, fps, chroma).unwrap();
    for i in 0..n {
        w.write_frame(&draw(i, W, H)).unwrap();
    }
    assert_eq!(w.frames_written(), n);
    w.finish().unwrap();
}

#[test]
fn y4m_round_trip_444_and_420() {
    let dir = tmp("y4m");
    for (chroma, tol) in [(Y4mChroma::C444, 1.0), (Y4mChroma::C420, 3.0)] {
        let p = dir.join(format!("{chroma:?}.y4m"));
        write_y4m(&p, 9, 30000.0 / 1001.0, chroma);
        let head = std::fs::read(&p).unwrap();
        assert!(head.starts_with(b"YUV4MPEG2 W96 H64 F30000:1001 "));
        let mut src = video::open(&p).unwrap();
        assert_eq!(src.info().container, "Y4M");
        assert_eq!(src.frame_count(), Some(9));
        assert_eq!(src.size(), (W, H));
        let fps = src.fps();
        assert!((fps - 29.97).abs() < 0.001);
        let d = drain(src.as_mut());
        assert!(d.clean());
        check_frames(&d.frames, 0, fps, tol);
        check_seeks(src.as_mut(), 9, fps, tol);
    }
}

#[test]
fn y4m_odd_size_and_writer_checks() {
    let dir = tmp("y4modd");
    let p = dir.join("odd.y4m");
    let mut w = Y4mWriter::create(&p, 33, 17, 10.0, Y4mChroma::C420).unwrap();
    w.write_frame(&draw(5, 33, 17)).unwrap();
    assert!(
        w.write_frame(&draw(5, 32, 17)).is_err(),
        "wrong size accepted"
    );
    w.finish().unwrap();
    let mut src = video::open(&p).unwrap();
    let f = src.next_frame().unwrap().unwrap();
    assert!(mean_abs_diff(&f.rgb, &draw(5, 33, 17)) < 4.0);
    assert!(Y4mWriter::create(dir.join("z.y4m"), 0, 10, 25.0, Y4mChroma::C444).is_err());
    assert!(Y4mWriter::create(dir.join("z.y4m"), 10, 10, 0.0, Y4mChroma::C444).is_err());
}

#[test]
fn truncated_y4m_gives_frames_then_error() {
    let dir = tmp("y4mtrunc");
    let p = dir.join("clip.y4m");
    write_y4m(&p, 6, 25.0, Y4mChroma::C420);
    let bytes = std::fs::read(&p).unwrap();
    let frame = 6 + (W * H * 3 / 2) as usize;
    let header = bytes.len() - 6 * frame;
    for (cut, complete) in [
        (header + 4 * frame + 100, 4),
        (header + 2 * frame + 3, 2),
        (header, 0),
    ] {
        let q = dir.join(format!("cut{cut}.y4m"));
        std::fs::write(&q, &bytes[..cut]).unwrap();
        let mut s = video::open(&q).unwrap();
        // The frame begun at the cut is counted, and reported lost.
        let begun = (cut > header) as usize;
        assert_eq!(s.frame_count(), Some(complete + begun));
        let d = drain(s.as_mut());
        assert_eq!(d.frames.len(), complete);
        check_frames(&d.frames, 0, 25.0, 3.0);
        assert_eq!(d.lost().len(), begun);
        if let Some(r) = d.damage.first() {
            assert!(r.reason.contains("truncated"), "{r}");
        }
    }
    std::fs::write(dir.join("h.y4m"), &bytes[..20]).unwrap();
    assert!(video::open(dir.join("h.y4m")).is_err());
}

#[test]
fn y4m_frame_cut_short_in_the_middle_loses_only_that_frame() {
    let dir = tmp("y4mshort");
    let p = dir.join("clip.y4m");
    write_y4m(&p, 8, 25.0, Y4mChroma::C420);
    let bytes = std::fs::read(&p).unwrap();
    let pixels = (W * H * 3 / 2) as usize;
    let header = bytes.len() - 8 * (6 + pixels);
    // Frame 3 keeps its FRAME line and the first 1000 bytes of its pixels; frame 4 follows.
    let f3 = header + 3 * (6 + pixels) + 6;
    let short = [&bytes[..f3 + 1000], &bytes[f3 + pixels..]].concat();
    std::fs::write(&p, &short).unwrap();
    let mut src = video::open(&p).unwrap();
    assert_eq!(src.frame_count(), Some(8));
    let d = drain(src.as_mut());
    assert_eq!(d.lost(), [3]);
    assert!(d.damage[0].reason.contains("cut short"), "{}", d.damage[0]);
    check_frames(&d.frames[..3], 0, 25.0, 3.0);
    check_frames(&d.frames[3..], 4, 25.0, 3.0);
    // Its timestamp is still its own, and a seek onto it reports it.
    assert_eq!(src.timestamp_s(3), Some(0.12));
    src.seek(3).unwrap();
    assert!(matches!(
        src.next_frame(),
        Err(facetrace::Error::Damaged { damage, .. }) if damage.frames == (3..4)
    ));
    check_frames(&[src.next_frame().unwrap().unwrap()], 4, 25.0, 3.0);
}

#[test]
fn absurd_declared_sizes_are_refused_before_allocating() {
    let dir = tmp("sizes");
    for hdr in [
        "YUV4MPEG2 W100000 H100000 F25:1 C420jpeg\nFRAME\n",
        "YUV4MPEG2 W0 H0 F25:1\nFRAME\n",
        "YUV4MPEG2 W-5 H7\n",
        "YUV4MPEG2 W8 H8 C420p10\n",
    ] {
        let p = dir.join("a.y4m");
        std::fs::write(&p, hdr).unwrap();
        let e = video::open(&p).err().expect(hdr).to_string();
        assert!(e.contains("a.y4m"), "{e}");
    }
    // GIF logical screen 0x0 and 65535x65535.
    for (w, h) in [(0u16, 0u16), (65535, 65535)] {
        let mut b = b"GIF89a".to_vec();
        b.extend_from_slice(&w.to_le_bytes());
        b.extend_from_slice(&h.to_le_bytes());
        b.extend_from_slice(&[0, 0, 0, 0x3b]);
        let p = dir.join("a.gif");
        std::fs::write(&p, &b).unwrap();
        assert!(video::open(&p).is_err(), "{w}x{h} accepted");
    }
    // MP4 whose avc1 box declares 0 and 65535 wide.
    let mp4 = mux_mp4(&encode_h264(3, 10), 24, 1, true);
    // The sample entry, not the "avc1" brand in ftyp.
    let stsd = find(&mp4, b"stsd").unwrap();
    let at = stsd + find(&mp4[stsd..], b"avc1").unwrap() + 4 + 24;
    for w in [0u16, 65535] {
        let mut m = mp4.clone();
        m[at..at + 2].copy_from_slice(&w.to_be_bytes());
        let p = dir.join("a.mp4");
        std::fs::write(&p, &m).unwrap();
        let e = video::open(&p)
            .err()
            .expect("bad width accepted")
            .to_string();
        assert!(e.contains("outside"), "{e}");
    }
}

// ---------- MP4 / H.264 ----------

#[test]
fn mp4_baseline_encoded_here() {
    let dir = tmp("mp4");
    let track = encode_h264(30, 10);
    for moov_first in [true, false] {
        let p = dir.join(format!("clip{moov_first}.mp4"));
        std::fs::write(&p, mux_mp4(&track, 12288, 512, moov_first)).unwrap();
        let mut src = video::open(&p).unwrap();
        assert_eq!(src.info().container, "MP4");
        assert!(
            src.info().codec.starts_with("H.264"),
            "{}",
            src.info().codec
        );
        assert_eq!(src.frame_count(), Some(30));
        assert_eq!(src.size(), (W, H));
        assert!((src.fps() - 24.0).abs() < 1e-9);
        let d = drain(src.as_mut());
        assert!(d.clean(), "{:?}", d.damage);
        assert_eq!(d.frames.len(), 30);
        check_frames(&d.frames, 0, 24.0, 3.0);
        check_seeks(src.as_mut(), 30, 24.0, 3.0);
    }
}

#[test]
fn mp4_high_profile_with_b_frames() {
    let mut src = video::open(HIGH_MP4).unwrap();
    let codec = src.info().codec.clone();
    assert!(codec.contains("High"), "{codec}");
    assert_eq!(src.frame_count(), Some(HIGH_FRAMES));
    assert_eq!(src.size(), (W, H));
    assert!((src.fps() - 24.0).abs() < 1e-6);
    let d = drain(src.as_mut());
    assert!(d.clean(), "{:?}", d.damage);
    assert_eq!(d.frames.len(), HIGH_FRAMES);
    // Display order restored from decode order: every frame shows its own index.
    check_frames(&d.frames, 0, 24.0, 3.0);
    check_seeks(src.as_mut(), HIGH_FRAMES, 24.0, 3.0);
    // Sequential after a seek continues in display order.
    src.seek(13).unwrap();
    let rest = drain(src.as_mut());
    assert!(rest.clean());
    check_frames(&rest.frames, 13, 24.0, 3.0);
}

#[test]
fn mp4_high_fixture_really_has_b_frames() {
    // Guards the fixture: composition offsets (ctts) exist, so decode order != display order.
    let bytes = std::fs::read(HIGH_MP4).unwrap();
    assert!(find(&bytes, b"ctts").is_some());
    let at = find(&bytes, b"avcC").unwrap();
    assert_eq!(bytes[at + 5], 100, "profile_idc should be High");
}

#[test]
fn truncated_mp4_gives_frames_then_error() {
    let dir = tmp("mp4trunc");
    let track = encode_h264(30, 10);
    let full = mux_mp4(&track, 24, 1, true);
    let mdat = find(&full, b"mdat").unwrap() + 4;
    let payload = full.len() - mdat;
    for frac in [0.9, 0.5, 0.13, 0.0] {
        let cut = mdat + (payload as f64 * frac) as usize;
        let p = dir.join(format!("cut{cut}.mp4"));
        std::fs::write(&p, &full[..cut]).unwrap();
        let mut src = video::open(&p).unwrap();
        assert_eq!(src.frame_count(), Some(30), "the index is intact");
        let d = drain(src.as_mut());
        check_frames(&d.frames, 0, 24.0, 3.0);
        // The frames past the cut are reported, as one span to the end.
        assert_eq!(d.damage.len(), 1, "{:?}", d.damage);
        assert_eq!(d.damage[0].frames, d.frames.len()..30);
        assert!(d.damage[0].reason.contains("truncated"), "{}", d.damage[0]);
        // The frames up to the cut are all there.
        if frac >= 0.5 {
            assert!(
                d.frames.len() >= 10,
                "only {} frames before a cut at {frac}",
                d.frames.len()
            );
        }
    }
    // Cut inside the index, or an index-last file cut anywhere: no video, clear message.
    let moov = find(&full, b"moov").unwrap();
    std::fs::write(dir.join("moov.mp4"), &full[..moov + 100]).unwrap();
    let e = video::open(dir.join("moov.mp4")).err().unwrap().to_string();
    assert!(e.contains("truncated"), "{e}");
    let last = mux_mp4(&track, 24, 1, false);
    std::fs::write(dir.join("last.mp4"), &last[..last.len() * 3 / 4]).unwrap();
    let e = video::open(dir.join("last.mp4")).err().unwrap().to_string();
    assert!(e.contains("moov"), "{e}");
}

#[test]
fn mp4_with_garbage_samples_keeps_every_frame_accounted_for() {
    let dir = tmp("mp4garbage");
    let track = encode_h264(12, 6);
    let full = mux_mp4(&track, 24, 1, true);
    let at = sample_offsets(&full, &track);
    let mut rng = XorShift(0x9e3779b97f4a7c15);
    // Whole payload random; then only the bytes after each length prefix (valid framing,
    // garbage slices); then one damaged frame in the middle.
    let mut variants = Vec::new();
    let mut v = full.clone();
    let noise = rng.bytes(v.len() - at[0]);
    v[at[0]..].copy_from_slice(&noise);
    variants.push((v, 0));
    let mut v = full.clone();
    for (s, &o) in track.samples.iter().zip(&at) {
        let noise = rng.bytes(s.data.len() - 5);
        v[o + 5..o + s.data.len()].copy_from_slice(&noise);
    }
    variants.push((v, 0));
    let mut v = full.clone();
    let n = track.samples[8].data.len();
    let noise = rng.bytes(n - 4);
    v[at[8] + 4..at[8] + n].copy_from_slice(&noise);
    variants.push((v, 8));
    for (k, (bytes, good)) in variants.into_iter().enumerate() {
        let p = dir.join(format!("g{k}.mp4"));
        std::fs::write(&p, &bytes).unwrap();
        let mut src = video::open_native(&p).unwrap();
        // Every frame is handed out (whole or concealed) or reported lost (drain checks).
        let d = drain(src.as_mut());
        // Frames before the damage decode as they were.
        assert!(
            d.frames.len() >= good,
            "variant {k}: {} frames",
            d.frames.len()
        );
        check_frames(&d.frames[..good], 0, 24.0, 3.0);
    }
    // Random framing: the samples cannot even be split into NAL units, and every frame is lost.
    let p = dir.join("g0.mp4");
    let d = drain(video::open_native(&p).unwrap().as_mut());
    assert_eq!((d.frames.len(), d.lost().len()), (0, 12));
}

#[test]
fn damaged_h264_samples_cost_at_most_the_frames_up_to_the_next_keyframe() {
    let dir = tmp("mp4damage");
    let track = encode_h264(30, 10);
    let mut bytes = mux_mp4(&track, 24, 1, true);
    let at = sample_offsets(&bytes, &track);
    // Sample 5: its NAL length runs past the sample (the framing is broken: it is not fed).
    bytes[at[5]..at[5] + 4].copy_from_slice(&u32::MAX.to_be_bytes());
    // Sample 17: its slice data overwritten after the first bytes (the decoder conceals).
    let n = track.samples[17].data.len();
    let noise = XorShift(17).bytes(n - 8);
    bytes[at[17] + 8..at[17] + n].copy_from_slice(&noise);
    let p = dir.join("damaged.mp4");
    std::fs::write(&p, &bytes).unwrap();
    let mut src = video::open_native(&p).unwrap();
    let d = drain(src.as_mut());
    let lost = d.lost();
    assert!(lost.contains(&5), "{lost:?}");
    assert!(
        d.damage[0].reason.contains("sample 5 is damaged"),
        "{}",
        d.damage[0]
    );
    assert!(
        lost.iter()
            .all(|i| (5..10).contains(i) || (17..20).contains(i)),
        "{lost:?}"
    );
    // Before the damage and from the next keyframe on, every frame is there as it was.
    let whole: Vec<&video::Frame> = d
        .frames
        .iter()
        .filter(|f| f.index < 5 || (10..17).contains(&f.index) || f.index >= 20)
        .collect();
    assert_eq!(whole.len(), 5 + 7 + 10);
    for f in whole {
        check_frames(std::slice::from_ref(f), f.index, 24.0, 3.0);
    }
    // Seeking onto a lost frame reports it and goes on, as sequential reading does.
    src.seek(5).unwrap();
    assert!(matches!(
        src.next_frame(),
        Err(facetrace::Error::Damaged { damage, .. }) if damage.frames.start == 5
    ));
}

// ---------- bad input of every kind ----------

#[test]
fn empty_random_and_unknown_files_error_without_panic() {
    let dir = tmp("junk");
    let p = dir.join("empty.mp4");
    std::fs::write(&p, b"").unwrap();
    let e = video::open(&p).err().unwrap().to_string();
    assert!(e.contains("empty"), "{e}");
    assert!(video::open(dir.join("missing.mp4")).is_err());

    let mut rng = XorShift(12345);
    let prefixes: [&[u8]; 6] = [
        b"",
        b"\0\0\0\x18ftypisom\0\0\x02\0isomavc1",
        b"GIF89a",
        b"YUV4MPEG2 W16 H16 F25:1\n",
        b"\0\0\0\x08moov",
        b"\0\0\x01\0moov\0\0\0\x6ctrak",
    ];
    for (k, prefix) in prefixes.iter().enumerate() {
        for len in [1usize, 7, 64, 1000, 20000] {
            let mut b = prefix.to_vec();
            b.extend(rng.bytes(len));
            let p = dir.join(format!("r{k}_{len}.bin"));
            std::fs::write(&p, &b).unwrap();
            if let Ok(mut s) = video::open(&p) {
                // If something opened, decoding must end (error or not) without panicking,
                // every frame accounted for.
                drain(s.as_mut());
            }
        }
    }
}

#[test]
fn forged_mp4_sample_counts_are_refused() {
    // A tiny moov declaring four billion fixed-size samples must not make the demuxer build
    // a list of them.
    let dir = tmp("forged");
    let track = encode_h264(2, 10);
    let mut m = mux_mp4(&track, 24, 1, true);
    let at = find(&m, b"stsz").unwrap() + 4;
    // version/flags, sample_size = 1, sample_count = 0xffff_fff0 (entries follow but are unused).
    m[at + 4..at + 8].copy_from_slice(&1u32.to_be_bytes());
    m[at + 8..at + 12].copy_from_slice(&0xffff_fff0u32.to_be_bytes());
    let p = dir.join("forged.mp4");
    std::fs::write(&p, &m).unwrap();
    let e = video::open(&p).err().unwrap().to_string();
    assert!(e.contains("samples"), "{e}");
}

#[cfg(not(feature = "ffmpeg"))]
#[test]
fn other_formats_name_themselves_and_the_ffmpeg_build() {
    let dir = tmp("other");
    let cases: [(&str, &[u8], &str); 4] = [
        (
            "x.webm",
            b"\x1a\x45\xdf\xa3\x9f\x42\x86\x81\x01\x42\x82\x84webm\x42\x87\x81\x04",
            "WebM",
        ),
        ("x.avi", b"RIFF\x10\0\0\0AVI LIST", "AVI"),
        ("x.mp4", b"not a video at all, just text", "unrecognised"),
        ("x.ogv", b"OggS\0\x02\0\0\0\0\0\0\0\0", "Ogg"),
    ];
    for (name, bytes, found) in cases {
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        let e = video::open(&p).err().unwrap().to_string();
        assert!(e.contains(name) && e.contains(found), "{e}");
        assert!(e.contains("--features ffmpeg"), "{e}");
    }
}

#[test]
fn grey_conversion_for_the_asm() {
    let mut img = RgbImage::new(2, 1);
    img.put_pixel(0, 0, image::Rgb([255, 255, 255]));
    img.put_pixel(1, 0, image::Rgb([100, 0, 0]));
    let f = video::Frame {
        index: 0,
        timestamp_s: 0.0,
        rgb: img,
    };
    let g = f.gray();
    assert_eq!((g.width, g.height), (2, 1));
    assert!((g.data[0] - 255.0).abs() < 1e-3);
    assert!((g.data[1] - 29.9).abs() < 1e-3);
}

// ---------- FFmpeg path ----------

#[cfg(feature = "ffmpeg")]
mod with_ffmpeg {
    use super::*;

    #[test]
    fn ffmpeg_reads_a_generated_y4m_like_the_native_reader() {
        let dir = tmp("ffy4m");
        let p = dir.join("clip.y4m");
        write_y4m(&p, 12, 25.0, Y4mChroma::C444);
        let mut ff = video::open_ffmpeg(&p).unwrap();
        assert_eq!(ff.info().backend, video::Backend::Ffmpeg);
        assert_eq!(ff.frame_count(), Some(12));
        assert_eq!(ff.size(), (W, H));
        assert!((ff.fps() - 25.0).abs() < 1e-9);
        let d = drain(ff.as_mut());
        assert!(d.clean(), "{:?} {:?}", d.damage, d.end);
        check_frames(&d.frames, 0, 25.0, 2.0);
        check_seeks(ff.as_mut(), 12, 25.0, 2.0);
    }

    #[test]
    fn ffmpeg_and_openh264_agree_on_the_b_frame_mp4() {
        let mut native = video::open(HIGH_MP4).unwrap();
        let mut ff = video::open_ffmpeg(HIGH_MP4).unwrap();
        assert_eq!(ff.frame_count(), Some(HIGH_FRAMES));
        let (a, b) = (drain(native.as_mut()), drain(ff.as_mut()));
        assert!(a.clean() && b.clean(), "{:?} {:?}", a.damage, b.damage);
        assert_eq!(a.frames.len(), b.frames.len());
        for (x, y) in a.frames.iter().zip(&b.frames) {
            assert_eq!(x.index, y.index);
            assert!((x.timestamp_s - y.timestamp_s).abs() < 1e-6);
            // Same bitstream, two decoders: only the YUV->RGB conversions differ.
            assert!(mean_abs_diff(&x.rgb, &y.rgb) < 2.0, "frame {}", x.index);
        }
        check_seeks(ff.as_mut(), HIGH_FRAMES, 24.0, 3.0);
    }

    #[test]
    fn ffmpeg_handles_a_generated_gif_and_a_truncated_mp4() {
        let dir = tmp("ffgif");
        let p = dir.join("clip.gif");
        write_gif(&p, 8, 4);
        let mut ff = video::open_ffmpeg(&p).unwrap();
        let d = drain(ff.as_mut());
        assert!(d.clean(), "{:?} {:?}", d.damage, d.end);
        assert_eq!(d.frames.len(), 8);
        check_frames(&d.frames, 0, 25.0, 6.0);

        // A faststart MP4 cut in its media data: the index still declares 30 frames.
        let full = mux_mp4(&encode_h264(30, 10), 24, 1, true);
        let q = dir.join("cut.mp4");
        std::fs::write(&q, &full[..full.len() / 2]).unwrap();
        let mut ff = video::open_ffmpeg(&q).unwrap();
        assert_eq!(ff.frame_count(), Some(30));
        let d = drain(ff.as_mut());
        assert!(
            !d.frames.is_empty() && d.frames.len() < 30,
            "{} frames",
            d.frames.len()
        );
        // swscale's YUV->RGB differs a little from OpenH264's on these sharp edges.
        check_frames(&d.frames, 0, 24.0, 4.0);
        // The frames past the cut are reported lost, up to the 30 the index declares.
        assert_eq!(d.damage.last().unwrap().frames.end, 30);
        assert!(
            d.damage.iter().any(|r| r.reason.contains("truncated")),
            "{:?}",
            d.damage
        );
    }

    #[test]
    fn ffmpeg_goes_past_damaged_h264_samples() {
        let dir = tmp("ffdamage");
        let track = encode_h264(30, 10);
        let mut bytes = mux_mp4(&track, 24, 1, true);
        let at = sample_offsets(&bytes, &track);
        let n = track.samples[17].data.len();
        let noise = XorShift(17).bytes(n - 8);
        bytes[at[17] + 8..at[17] + n].copy_from_slice(&noise);
        bytes[at[5]..at[5] + 4].copy_from_slice(&u32::MAX.to_be_bytes());
        let p = dir.join("damaged.mp4");
        std::fs::write(&p, &bytes).unwrap();
        // Every frame accounted for (drain checks); the ones before the damage and from the
        // keyframe after the last of it are as they were.
        let d = drain(video::open_ffmpeg(&p).unwrap().as_mut());
        let lost = d.lost();
        assert!(
            lost.iter()
                .all(|i| (5..10).contains(i) || (17..20).contains(i)),
            "{lost:?}"
        );
        for f in d.frames.iter().filter(|f| f.index < 5 || f.index >= 20) {
            check_frames(std::slice::from_ref(f), f.index, 24.0, 4.0);
        }
        assert!(d.frames.len() >= 15, "{} frames", d.frames.len());
    }

    #[test]
    fn an_mp4_goes_on_through_ffmpeg_from_the_first_frame_openh264_loses() {
        // 24 bytes of noise in the middle of the B-frame file's frame data (in the second GOP,
        // frames 10-19): OpenH264 conceals the damaged picture but loses B-frames predicted
        // from it; FFmpeg conceals them too.
        let mut bytes = std::fs::read(HIGH_MP4).unwrap();
        let data = find(&bytes, b"mdat").unwrap() + 12;
        let at = data + (bytes.len().min(data + 7992) - data) / 2;
        bytes[at..at + 24].copy_from_slice(&XorShift(50).bytes(24));
        let p = tmp("fallback").join("damaged.mp4");
        std::fs::write(&p, &bytes).unwrap();
        let native = drain(video::open_native(&p).unwrap().as_mut());
        let lost = native.lost();
        assert!(
            lost.len() >= 3 && lost.iter().all(|i| (10..20).contains(i)),
            "{lost:?}"
        );
        let mut src = video::open(&p).unwrap();
        assert_eq!(src.info().backend, video::Backend::Native);
        let d = drain(src.as_mut());
        assert!(d.clean(), "{:?} {:?}", d.damage, d.end);
        assert_eq!(src.info().backend, video::Backend::Ffmpeg);
        // Up to the first frame lost the pictures are OpenH264's; from the next keyframe on
        // they are whole again.
        for (a, b) in d.frames.iter().zip(&native.frames).take(lost[0]) {
            assert_eq!((a.index, &a.rgb), (b.index, &b.rgb));
        }
        check_frames(&d.frames[20..], 20, 24.0, 3.0);
        // Seeking after the switch is FFmpeg's, onto a frame OpenH264 lost.
        src.seek(lost[0]).unwrap();
        assert_eq!(src.next_frame().unwrap().unwrap().index, lost[0]);
    }

    #[test]
    fn unknown_content_reports_both_paths() {
        let dir = tmp("ffjunk");
        let p = dir.join("x.webm");
        std::fs::write(&p, b"\x1a\x45\xdf\xa3\x9f\x42\x86\x81\x01\x42\x82\x84webm").unwrap();
        let e = video::open(&p).err().unwrap().to_string();
        assert!(e.contains("WebM") && e.contains("FFmpeg"), "{e}");
    }
}

// ---------- fixture and manual checks ----------

/// Writes the frames behind tests/data/high_bframes.mp4 (see the README there).
#[test]
#[ignore]
fn write_fixture_frames() {
    let dir =
        PathBuf::from(std::env::var("FACETRACE_FIXTURE_DIR").expect("set FACETRACE_FIXTURE_DIR"));
    std::fs::create_dir_all(&dir).unwrap();
    for i in 0..HIGH_FRAMES {
        draw(i, W, H).save(dir.join(format!("{i:03}.png"))).unwrap();
    }
}

/// Manual: FACETRACE_VIDEO=franck.mp4 cargo test --features ffmpeg -- --ignored compare
/// decodes a real file both ways, in order and after seeks.
#[cfg(feature = "ffmpeg")]
#[test]
#[ignore]
fn compare_native_and_ffmpeg_on_a_real_file() {
    let p = std::env::var("FACETRACE_VIDEO").expect("set FACETRACE_VIDEO");
    let mut a = video::open(&p).unwrap();
    let mut b = video::open_ffmpeg(&p).unwrap();
    assert_eq!(a.frame_count(), b.frame_count());
    let mut worst: f64 = 0.0;
    let mut n = 0;
    while let (Some(x), Some(y)) = (a.next_frame().unwrap(), b.next_frame().unwrap()) {
        assert_eq!(x.index, y.index);
        assert!(
            (x.timestamp_s - y.timestamp_s).abs() < 1e-3,
            "frame {}",
            x.index
        );
        worst = worst.max(mean_abs_diff(&x.rgb, &y.rgb));
        n += 1;
    }
    assert_eq!(Some(n), a.frame_count());
    println!("{n} frames, worst mean abs diff {worst:.2}");
    assert!(worst < 3.0);
    for i in [1000, 17, 2500, 2501, n - 2] {
        let x = a.frame_at(i).unwrap();
        let y = b.frame_at(i).unwrap();
        let d = mean_abs_diff(&x.rgb, &y.rgb);
        let d_next = mean_abs_diff(&x.rgb, &b.frame_at(i + 1).unwrap().rgb);
        println!("seek {i}: diff {d:.2}, vs next frame {d_next:.2}");
        assert!(d < 3.0 && d <= d_next);
    }
}

/// Manual: FACETRACE_VIDEO=franck.webm cargo test [--features ffmpeg] -- --ignored seek_matches
/// checks that a seek decodes exactly the picture sequential decoding gave.
#[test]
#[ignore]
fn seek_matches_sequential_on_a_real_file() {
    let p = std::env::var("FACETRACE_VIDEO").expect("set FACETRACE_VIDEO");
    let mut src = video::open(&p).unwrap();
    let n = src.frame_count().unwrap();
    let picks = [n / 2, 3, n - 1, n / 3, n / 3 + 1, 0, n / 7];
    let mut want = std::collections::HashMap::new();
    while let Some(f) = src.next_frame().unwrap() {
        assert_eq!(Some(f.timestamp_s), src.timestamp_s(f.index));
        if picks.contains(&f.index) {
            want.insert(f.index, f.rgb);
        }
    }
    assert_eq!(
        want.len(),
        picks.iter().collect::<std::collections::HashSet<_>>().len()
    );
    for i in picks {
        let t = std::time::Instant::now();
        let f = src.frame_at(i).unwrap();
        println!("seek {i}: {:.1} ms", t.elapsed().as_secs_f64() * 1e3);
        assert!(
            f.rgb == want[&i],
            "frame {i} after a seek differs from sequential decoding"
        );
    }
}

#[test]
fn mutated_mp4_headers_never_panic() {
    // Random byte flips in ftyp+moov (index, SPS/PPS): every outcome is a clean Ok or Err.
    let dir = tmp("mutate");
    let full = mux_mp4(&encode_h264(8, 4), 24, 1, true);
    let header_end = find(&full, b"mdat").unwrap();
    let mut rng = XorShift(0xdead_beef);
    let p = dir.join("m.mp4");
    let mut opened = 0;
    // FACETRACE_MUTANTS=5000 for a longer run by hand.
    let n: usize = std::env::var("FACETRACE_MUTANTS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(300);
    for _ in 0..n {
        let mut m = full.clone();
        for _ in 0..1 + rng.next() % 4 {
            let at = (rng.next() % header_end as u64) as usize;
            m[at] ^= 1 << (rng.next() % 8);
        }
        std::fs::write(&p, &m).unwrap();
        if let Ok(mut s) = video::open(&p) {
            opened += 1;
            let d = drain(s.as_mut());
            assert!(d.frames.len() <= 8 + 2);
        }
    }
    // Most single-bit flips land in fields that do not matter; the test must exercise decoding.
    assert!(opened > n / 6, "only {opened} of {n} mutants opened");
}
