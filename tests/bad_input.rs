//! The corpus of bad inputs (issue 9): broken files of every kind the loaders read, made here.
//! Each must give a typed error whose message names the file and what was wrong, without a panic
//! and without allocating more than [`ALLOC_LIMIT`] at once (counts read from a file are checked
//! before they size anything). tests/video.rs covers the rest of the video cases (mixed-size
//! folders, MP4s cut inside their media data, random samples, Y4M and GIF sizes).
//!
//! `cargo test --release --test bad_input -- --nocapture` prints every input with its message.

mod video_support;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::process::Command;

use facetrace::eval::metrics::{
    cumulative_curve, e3d, jitter, nme, procrustes_rotation, rotation_error_deg, summarise,
};
use facetrace::eval::synth::{Synth, SynthOptions};
use facetrace::face3d::{self, FaceModel3d};
use facetrace::gray::GrayImage;
use facetrace::io::track_csv::{read_track, FitColumns, TrackWriter};
use facetrace::io::video::{self, Y4mChroma, Y4mWriter};
use facetrace::landmarks::asm::shape_model::{
    align, normalised, procrustes, ShapeModel, Similarity,
};
use facetrace::landmarks::asm::{AsmModel, SearchOptions};
use facetrace::landmarks::track;
use facetrace::pictures::mesh::{self, MeshOptions};
use facetrace::pipeline::{self, Item, Pipeline};
use facetrace::shape::{format_pts, read_pts, Shape, N_POINTS};
use facetrace::Error;
use glam::Vec2;
use image::RgbImage;
use video_support::{
    break_gif_frame, encode_frames, find, gif_of, mux_mp4, sample_offsets, XorShift,
};

/// The largest single allocation a bad input may cause.
const ALLOC_LIMIT: usize = 64 << 20;

/// Records the largest allocation request made by each thread.
struct LargestAlloc;

thread_local! {
    // Const-initialised and without a destructor: safe to touch from inside the allocator.
    static LARGEST: Cell<usize> = const { Cell::new(0) };
}

fn note(size: usize) {
    let _ = LARGEST.try_with(|c| c.set(c.get().max(size)));
}

unsafe impl GlobalAlloc for LargestAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        System.alloc(layout)
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        System.alloc_zeroed(layout)
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(new_size);
        System.realloc(ptr, layout, new_size)
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout)
    }
}

#[global_allocator]
static ALLOC: LargestAlloc = LargestAlloc;

const HIGH_MP4: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/high_bframes.mp4");

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("facetrace-bad-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Runs `load` on `path`, which must fail: no panic, no allocation over the limit, and a
/// message naming the file and containing every one of `expect`. Prints and returns it.
fn expect_error<T>(
    path: &Path,
    expect: &[&str],
    load: impl FnOnce(&Path) -> facetrace::Result<T>,
) -> Error {
    LARGEST.with(|c| c.set(0));
    let out = catch_unwind(AssertUnwindSafe(|| load(path)));
    let largest = LARGEST.with(|c| c.get());
    let name = path.file_name().unwrap().to_string_lossy().into_owned();
    let e = match out {
        Err(_) => panic!("{name}: the loader panicked"),
        Ok(Ok(_)) => panic!("{name}: accepted"),
        Ok(Err(e)) => e,
    };
    let msg = e.to_string();
    println!("| `{name}` | {msg} |");
    assert!(
        msg.contains(&name),
        "{name}: the message does not name the file: {msg}"
    );
    for x in expect {
        assert!(msg.contains(x), "{name}: expected {x:?} in: {msg}");
    }
    assert!(
        largest <= ALLOC_LIMIT,
        "{name}: allocated {largest} bytes at once"
    );
    e
}

/// Opens a video and decodes it to its end: Ok(frames) or the first error.
fn decode_all(path: &Path) -> facetrace::Result<usize> {
    let mut src = video::open(path)?;
    let mut n = 0;
    while src.next_frame()?.is_some() {
        n += 1;
    }
    Ok(n)
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

// ---------- video ----------

#[test]
fn random_bytes_with_a_video_extension() {
    let dir = tmp("random");
    let mut rng = XorShift(0x5eed_0001);
    for ext in ["mp4", "mov", "m4v", "gif", "y4m", "webm", "avi", "mkv"] {
        let p = write(&dir, &format!("random.{ext}"), &rng.bytes(4096));
        // Content decides, not the extension.
        expect_error(&p, &["unrecognised content"], decode_all);
    }
    // The right magic, then noise.
    let cases: [(&str, &[u8], &str); 4] = [
        (
            "noise_ftyp.mp4",
            b"\0\0\0\x18ftypisom\0\0\x02\0isomavc1",
            "no moov box",
        ),
        ("noise.gif", b"GIF89a", "outside 1..=8192"),
        ("noise.y4m", b"YUV4MPEG2 ", "Y4M"),
        ("noise.png", b"\x89PNG\r\n\x1a\n", "not a readable image"),
    ];
    for (name, magic, expect) in cases {
        let mut b = magic.to_vec();
        b.extend(rng.bytes(4096));
        let p = write(&dir, name, &b);
        let e = expect_error(&p, &[expect], decode_all);
        assert!(matches!(e, Error::Video { .. }), "{e}");
    }
}

#[test]
fn mp4_cut_in_its_header() {
    // tests/video.rs cuts inside the index and the media data; these cut the boxes before.
    let full = std::fs::read(HIGH_MP4).unwrap();
    let moov = find(&full, b"moov").unwrap() - 4;
    let dir = tmp("cut");
    for cut in [1, 4, 7, 8, 12, moov - 1, moov, moov + 4, moov + 8, moov + 9] {
        let p = write(&dir, &format!("cut_at_{cut}.mp4"), &full[..cut]);
        let e = expect_error(&p, &[], decode_all).to_string();
        assert!(
            e.contains("truncated") || e.contains("no moov") || e.contains("unrecognised"),
            "{e}"
        );
    }
}

#[test]
fn mp4_with_a_valid_index_and_broken_samples() {
    // Every sample zeroed (NAL lengths of 0) or 0xff (NAL lengths past the sample's end).
    let full = std::fs::read(HIGH_MP4).unwrap();
    let mdat = find(&full, b"mdat").unwrap() + 4;
    let dir = tmp("samples");
    for (name, byte, expect) in [
        ("zero_samples.mp4", 0u8, "holds no NAL unit"),
        ("ff_samples.mp4", 0xff, "only"),
    ] {
        let mut b = full.clone();
        b[mdat..].fill(byte);
        let p = write(&dir, name, &b);
        expect_error(&p, &["sample 0 is damaged", expect], decode_all);
    }
}

/// The committed MP4 with its composition-offset table (ctts) one run short of the samples: the
/// demuxer panics on it (caught). Found by fuzzing (fuzz/ video).
fn short_ctts_mp4() -> Vec<u8> {
    let mut b = std::fs::read(HIGH_MP4).unwrap();
    // Type, version/flags, entry count, then (count, offset) pairs: run 1's count to 0.
    let at = find(&b, b"ctts").unwrap() + 4 + 4 + 4 + 8;
    b[at..at + 4].copy_from_slice(&0u32.to_be_bytes());
    b
}

#[test]
fn mp4_whose_tables_disagree() {
    let dir = tmp("tables");
    let p = write(&dir, "short_ctts.mp4", &short_ctts_mp4());
    expect_error(&p, &["MP4 index is inconsistent"], decode_all);
}

/// The committed MP4 with a zero size on the metadata item inside `ilst`: re_mp4 loops forever
/// on it, so the index walk must refuse it first. Found by fuzzing (fuzz/ video, a timeout).
#[test]
fn mp4_with_a_zero_size_metadata_item_is_refused_not_hung() {
    let dir = tmp("ilst");
    let mut b = std::fs::read(HIGH_MP4).unwrap();
    let item = find(&b, b"\xa9too").expect("the fixture has an encoder tag") - 4;
    b[item..item + 4].copy_from_slice(&0u32.to_be_bytes());
    let p = write(&dir, "zero_item.mp4", &b);
    // On a thread, so that a regression fails the test instead of hanging it.
    let (tx, rx) = std::sync::mpsc::channel();
    let p2 = p.clone();
    std::thread::spawn(move || {
        let _ = tx.send(video::open(&p2).err().map(|e| e.to_string()));
    });
    let msg = rx
        .recv_timeout(std::time::Duration::from_secs(30))
        .expect("opening the file hung")
        .expect("the file was accepted");
    assert!(
        msg.contains("zero_item.mp4") && msg.contains("size 0"),
        "{msg}"
    );
}

/// A PNG file of any declared size: signature, IHDR, one IDAT of an empty deflate stream, IEND
/// (all with their CRCs), so that a decoder gets as far as sizing its buffer.
fn png_header(w: u32, h: u32) -> Vec<u8> {
    fn crc32(bytes: &[u8]) -> u32 {
        let mut c = !0u32;
        for &b in bytes {
            c ^= b as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    0xEDB8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
        }
        !c
    }
    let mut ihdr = b"IHDR".to_vec();
    ihdr.extend(w.to_be_bytes());
    ihdr.extend(h.to_be_bytes());
    // 8-bit RGB, deflate, adaptive filter, no interlace.
    ihdr.extend([8, 2, 0, 0, 0]);
    // zlib header, one empty final stored block, Adler-32 of nothing.
    let idat = [
        &b"IDAT"[..],
        &[0x78, 0x01, 0x01, 0, 0, 0xff, 0xff, 0, 0, 0, 1],
    ]
    .concat();
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    for chunk in [ihdr, idat, b"IEND".to_vec()] {
        out.extend((chunk.len() as u32 - 4).to_be_bytes());
        out.extend(&chunk);
        out.extend(crc32(&chunk).to_be_bytes());
    }
    out
}

#[test]
fn absurd_sizes_in_stills_folders_and_mp4() {
    let dir = tmp("sizes");
    for (w, h, expect) in [(0, 0, ""), (100_000, 100_000, "100000x100000")] {
        let p = write(&dir, &format!("still_{w}x{h}.png"), &png_header(w, h));
        expect_error(&p, &[expect], decode_all);
        // The same file as the one frame of a folder: refused when the folder opens.
        let folder = dir.join(format!("folder_{w}x{h}"));
        std::fs::create_dir_all(&folder).unwrap();
        std::fs::write(folder.join("frame_0001.png"), png_header(w, h)).unwrap();
        let e = expect_error(&folder, &[expect], decode_all).to_string();
        assert!(e.contains("frame_0001.png"), "{e}");
    }
    // An MP4 whose sample entry declares a height of 0 or 65535 (tests/video.rs sets widths).
    let full = std::fs::read(HIGH_MP4).unwrap();
    let stsd = find(&full, b"stsd").unwrap();
    let at = stsd + find(&full[stsd..], b"avc1").unwrap() + 4 + 26;
    for h in [0u16, 65535] {
        let mut b = full.clone();
        b[at..at + 2].copy_from_slice(&h.to_be_bytes());
        let p = write(&dir, &format!("height_{h}.mp4"), &b);
        expect_error(&p, &["outside 1..=8192"], decode_all);
    }
}

#[test]
fn y4m_header_with_bytes_of_another_script() {
    // Found by fuzzing (fuzz/ video): a header token starting with a multi-byte character
    // panicked when its one-byte tag was split off.
    let dir = tmp("y4m");
    let mut b = b"YUV4MPEG2 W4 H2 \xc3\xa9t\xe9 F25:1\nFRAME\n".to_vec();
    b.extend([128u8; 4 * 2 + 2 * 2]);
    let p = write(&dir, "accented.y4m", &b);
    assert_eq!(decode_all(&p).unwrap(), 1);
    let p = write(
        &dir,
        "only_accents.y4m",
        "YUV4MPEG2 \u{e9}\u{e8}\n".as_bytes(),
    );
    expect_error(&p, &["lacks a valid W or H"], decode_all);
}

// ---------- .pts ----------

fn good_pts() -> String {
    let mut s = Shape::default();
    for (i, p) in s.0.iter_mut().enumerate() {
        *p = Vec2::new(100.0 + (i as f32 * 0.7).cos() * 40.0, 90.0 + i as f32);
    }
    format_pts(&s)
}

#[test]
fn broken_pts_files() {
    let dir = tmp("pts");
    let good = good_pts();
    let lines: Vec<&str> = good.lines().collect();
    let with = |k: usize, l: &str| {
        let mut v = lines.clone();
        v[k] = l;
        v.join("\n")
    };
    let mut short = lines.clone();
    short.remove(20);
    let mut long = lines.clone();
    long.insert(20, "5 5");
    let cases: Vec<(&str, String, &str)> = vec![
        ("empty.pts", String::new(), "missing '{'"),
        (
            "67_points.pts",
            short.join("\n"),
            "found 67 points, expected 68",
        ),
        ("69_points.pts", long.join("\n"), "more than 68 points"),
        ("nan.pts", with(9, "NaN 12"), "not a usable coordinate"),
        ("inf.pts", with(9, "12 inf"), "not a usable coordinate"),
        ("huge.pts", with(9, "1e30 12"), "not a usable coordinate"),
        (
            "three_values.pts",
            with(9, "1 2 3"),
            "unexpected third value",
        ),
        (
            "huge_count.pts",
            good.replace("n_points: 68", "n_points: 99999999999999999999999"),
            "n_points is not a number",
        ),
        ("no_close.pts", good.replace('}', ""), "missing closing '}'"),
        (
            "trailing.pts",
            format!("{good}junk\n"),
            "unexpected text after '}'",
        ),
    ];
    for (name, text, expect) in cases {
        let p = write(&dir, name, text.as_bytes());
        let e = expect_error(&p, &[expect], read_pts);
        assert!(matches!(e, Error::Pts { .. }), "{e}");
    }
    // Not text at all.
    let p = write(&dir, "binary.pts", &[0xff, 0xfe, 0x00, 0x9f, 0x80]);
    expect_error(&p, &["UTF-8"], read_pts);
}

// ---------- model files ----------

fn le(v: u32) -> [u8; 4] {
    v.to_le_bytes()
}

#[test]
fn broken_asm_model_files() {
    let dir = tmp("asm");
    let good = AsmModel::default_model().to_bytes();
    let ftb = FaceModel3d::from_bytes(&face3d_bytes())
        .unwrap()
        .to_bytes()
        .unwrap();
    // Field offsets: magic 8, version 4, provenance (u32 length + bytes), then levels,
    // profile half-length, frame radius, crop, shape modes, the mean shape.
    let prov = u32::from_le_bytes(good[12..16].try_into().unwrap()) as usize;
    let levels = 16 + prov;
    let modes = levels + 16;
    let mean = modes + 4;
    let patch = |at: usize, bytes: &[u8]| {
        let mut b = good.clone();
        b[at..at + bytes.len()].copy_from_slice(bytes);
        b
    };
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("empty.ftasm", vec![], "empty file"),
        ("cut_6.ftasm", good[..6].to_vec(), "truncated"),
        ("cut_14.ftasm", good[..14].to_vec(), "truncated"),
        ("cut_in_provenance.ftasm", good[..20].to_vec(), "truncated"),
        (
            "cut_half.ftasm",
            good[..good.len() / 2].to_vec(),
            "truncated",
        ),
        (
            "cut_last_byte.ftasm",
            good[..good.len() - 1].to_vec(),
            "truncated",
        ),
        (
            "version_1.ftasm",
            patch(8, &le(1)),
            "format version 1, this build reads versions 3 to 6",
        ),
        (
            "version_huge.ftasm",
            patch(8, &le(u32::MAX)),
            "format version 4294967295",
        ),
        ("a_3d_model.ftasm", ftb.clone(), "wrong magic"),
        (
            "provenance_4g.ftasm",
            patch(12, &le(u32::MAX)),
            "string length",
        ),
        (
            "levels_4g.ftasm",
            patch(levels, &le(u32::MAX)),
            "levels = 4294967295",
        ),
        ("levels_0.ftasm", patch(levels, &le(0)), "levels = 0"),
        ("modes_1g.ftasm", patch(modes, &le(1 << 30)), "shape modes"),
        (
            "zero_mean.ftasm",
            patch(mean, &[0; 4 * 2 * N_POINTS]),
            "mean shape is degenerate",
        ),
        (
            "nan_mean.ftasm",
            patch(mean, &f32::NAN.to_le_bytes()),
            "non-finite",
        ),
        (
            "extra_bytes.ftasm",
            [&good[..], b"more"].concat(),
            "unexpected bytes",
        ),
    ];
    for (name, bytes, expect) in cases {
        let p = write(&dir, name, &bytes);
        let e = expect_error(&p, &[expect], AsmModel::load);
        assert!(matches!(e, Error::Model { .. }), "{e}");
    }
}

/// A small valid 3D model file: the shipped one with its first two bases.
fn face3d_bytes() -> Vec<u8> {
    let mut m = face3d::default_model();
    m.bases.truncate(2);
    m.variances.truncate(2);
    m.to_bytes().unwrap()
}

/// The file's checksum (FNV-1a of everything before it), rewritten after an edit so that the
/// checks behind it are reached.
fn resign(b: &mut [u8]) {
    let n = b.len() - 4;
    let h = b[..n].iter().fold(0x811C_9DC5u32, |h, &x| {
        (h ^ x as u32).wrapping_mul(0x0100_0193)
    });
    b[n..].copy_from_slice(&h.to_le_bytes());
}

#[test]
fn broken_3d_model_files() {
    let dir = tmp("ftb");
    let good = face3d_bytes();
    let asm = AsmModel::default_model().to_bytes();
    // magic 8, version 4, points 4, bases 4, provenance (u32 length + bytes), mean.
    let prov = u32::from_le_bytes(good[20..24].try_into().unwrap()) as usize;
    let mean = 24 + prov;
    let patch = |at: usize, bytes: &[u8], sign: bool| {
        let mut b = good.clone();
        b[at..at + bytes.len()].copy_from_slice(bytes);
        if sign {
            resign(&mut b);
        }
        b
    };
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("empty.ftb", vec![], "truncated: 0 bytes"),
        ("cut_5.ftb", good[..5].to_vec(), "truncated"),
        ("cut_16.ftb", good[..16].to_vec(), "truncated"),
        ("cut_half.ftb", good[..good.len() / 2].to_vec(), "truncated"),
        (
            "cut_checksum.ftb",
            good[..good.len() - 2].to_vec(),
            "truncated",
        ),
        (
            "version_2.ftb",
            patch(8, &le(2), false),
            "format version 2, this build reads version 1",
        ),
        ("an_asm_model.ftb", asm, "wrong magic"),
        ("67_points.ftb", patch(12, &le(67), false), "point count"),
        (
            "bases_4g.ftb",
            patch(16, &le(u32::MAX), false),
            "basis count = 4294967295",
        ),
        (
            "provenance_4g.ftb",
            patch(20, &le(u32::MAX), false),
            "string length",
        ),
        (
            "flipped_bit.ftb",
            patch(mean + 10, &[0x55], false),
            "checksum mismatch",
        ),
        (
            "nan_mean.ftb",
            patch(mean, &f32::NAN.to_le_bytes(), true),
            "non-finite",
        ),
        (
            "zero_mean.ftb",
            patch(mean, &[0; 4 * 3 * N_POINTS], true),
            "mean shape is degenerate",
        ),
        (
            "negative_variance.ftb",
            {
                let at = good.len() - 4 - 8;
                patch(at, &(-1.0f32).to_le_bytes(), true)
            },
            "variance 0 is -1",
        ),
    ];
    for (name, bytes, expect) in cases {
        let p = write(&dir, name, &bytes);
        let e = expect_error(&p, &[expect], FaceModel3d::load);
        assert!(matches!(e, Error::Model { .. }), "{e}");
    }
}

// ---------- track CSV ----------

fn good_csv() -> String {
    let mut s = Shape::default();
    for (i, p) in s.0.iter_mut().enumerate() {
        *p = Vec2::new(i as f32, 2.0 * i as f32);
    }
    let mut w = TrackWriter::new(Vec::new(), None).unwrap();
    w.write(0, 0.0, Some(&s), 0.9, None).unwrap();
    w.write(1, 0.04, None, 0.0, None).unwrap();
    w.write(2, 0.08, Some(&s), 0.8, None).unwrap();
    String::from_utf8(w.finish().unwrap()).unwrap()
}

#[test]
fn broken_track_csvs() {
    let dir = tmp("csv");
    let good = good_csv();
    let (header, rows) = good.split_once('\n').unwrap();
    let drop_column = |name: &str| -> String {
        let cols: Vec<&str> = header.split(',').collect();
        let k = cols.iter().position(|c| *c == name).unwrap();
        let keep = |l: &str| {
            l.split(',')
                .enumerate()
                .filter(|(i, _)| *i != k)
                .map(|(_, f)| f)
                .collect::<Vec<_>>()
                .join(",")
        };
        good.lines().map(keep).collect::<Vec<_>>().join("\n")
    };
    let row0 = rows.lines().next().unwrap();
    let with_row0 = |r: String| format!("{header}\n{r}\n");
    let field = |k: usize, v: &str| {
        let mut f: Vec<&str> = row0.split(',').collect();
        f[k] = v;
        with_row0(f.join(","))
    };
    let cases: Vec<(&str, String, &str)> = vec![
        ("empty.csv", String::new(), "empty file: no header"),
        (
            "no_frame.csv",
            drop_column("frame"),
            "missing column `frame`",
        ),
        ("no_x_5.csv", drop_column("x_5"), "missing column `x_5`"),
        ("no_y_67.csv", drop_column("y_67"), "missing column `y_67`"),
        (
            "no_success.csv",
            drop_column("success"),
            "missing column `success`",
        ),
        (
            "not_a_track.csv",
            "a,b,c\n1,2,3\n".into(),
            "missing column `frame`",
        ),
        (
            "short_row.csv",
            with_row0(row0.rsplit_once(',').unwrap().0.into()),
            "139 fields, the header has 140",
        ),
        ("nan_x.csv", field(4, "NaN"), "not a usable coordinate"),
        (
            "huge_y.csv",
            field(4 + N_POINTS, "1e300"),
            "not a usable coordinate",
        ),
        (
            "word_x.csv",
            field(5, "left"),
            "column `x_1`: \"left\" is not a number",
        ),
        ("success_2.csv", field(2, "2"), "neither 0 nor 1"),
        ("negative_frame.csv", field(0, "-1"), "not a frame number"),
        (
            "nan_timestamp.csv",
            field(1, "nan"),
            "column `timestamp`: \"nan\" is not finite",
        ),
        ("inf_confidence.csv", field(3, "inf"), "column `confidence`"),
        // Finite as f64, infinite as the f32 it is kept in.
        (
            "huge_confidence.csv",
            field(3, "1e39"),
            "\"1e39\" is out of range",
        ),
    ];
    for (name, text, expect) in cases {
        let p = write(&dir, name, text.as_bytes());
        let e = expect_error(&p, &[expect], read_track);
        assert!(matches!(e, Error::Csv { .. }), "{e}");
    }
    let p = write(&dir, "binary.csv", &[0xc3, 0x28, 0x0a]);
    expect_error(&p, &["UTF-8"], read_track);
}

// ---------- the command line ----------

/// Runs the built binary; returns (exit code, stdout, stderr).
fn facetrace(args: &[&std::ffi::OsStr]) -> (Option<i32>, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_facetrace"))
        .args(args)
        .output()
        .unwrap();
    let text = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
    (out.status.code(), text(&out.stdout), text(&out.stderr))
}

#[test]
fn the_cli_reports_bad_files_without_panicking() {
    let dir = tmp("cli");
    let mut rng = XorShift(77);
    let random = write(&dir, "random.mp4", &rng.bytes(2000));
    let short_ctts = write(&dir, "short_ctts.mp4", &short_ctts_mp4());
    let full = std::fs::read(HIGH_MP4).unwrap();
    let cut = write(&dir, "cut.mp4", &full[..full.len() / 3]);
    let huge_png = write(&dir, "huge.png", &png_header(100_000, 100_000));
    let bad_model = write(&dir, "bad.ftasm", b"FTASM\0\0\0\x02\0\0\0");
    let bad_bases = write(&dir, "bad.ftb", &face3d_bytes()[..100]);
    let bad_csv = write(&dir, "bad.csv", b"frame,x0,y0\n1,2,3\n");
    let far_frame = write(
        &dir,
        "far_frame.csv",
        good_csv().replacen("\n2,", "\n999999999999,", 1).as_bytes(),
    );
    let header_only = write(
        &dir,
        "header_only.csv",
        good_csv().lines().next().unwrap().as_bytes(),
    );
    let s = |x: &str| std::ffi::OsString::from(x);
    let p = |x: &Path| x.as_os_str().to_owned();
    let out = p(&dir.join("out.csv"));
    let runs: Vec<(Vec<std::ffi::OsString>, &Path)> = vec![
        (vec![s("video-info"), p(&random)], &random),
        // The demuxer's panic is caught and must not be printed.
        (vec![s("video-info"), p(&short_ctts)], &short_ctts),
        (vec![s("video-info"), s("--decode"), p(&cut)], &cut),
        (
            vec![s("track"), p(&random), s("--out"), out.clone()],
            &random,
        ),
        (vec![s("landmarks"), p(&huge_png)], &huge_png),
        (
            vec![
                s("landmarks"),
                p(&huge_png),
                s("--asm-model"),
                p(&bad_model),
            ],
            &bad_model,
        ),
        (
            vec![
                s("bench-fit"),
                s("--bases"),
                p(&bad_bases),
                s("--frames"),
                s("2"),
            ],
            &bad_bases,
        ),
        (
            vec![
                s("build-bases"),
                s("--track"),
                p(&bad_csv),
                s("--out"),
                out.clone(),
            ],
            &bad_csv,
        ),
        (
            vec![
                s("build-bases"),
                s("--track"),
                p(&header_only),
                s("--out"),
                out.clone(),
            ],
            &header_only,
        ),
        (vec![s("rms-vs-k"), s("--track"), p(&bad_csv)], &bad_csv),
        (vec![s("rms-vs-k"), s("--track"), p(&far_frame)], &far_frame),
    ];
    for (args, named) in runs {
        let argv: Vec<&std::ffi::OsStr> = args.iter().map(|a| a.as_os_str()).collect();
        let (code, _, stderr) = facetrace(&argv);
        let shown = format!(
            "facetrace {}",
            args.join(std::ffi::OsStr::new(" ")).to_string_lossy()
        );
        println!("| `{shown}` | {} |", stderr.trim().replace('\n', " / "));
        assert!(!stderr.contains("panicked at"), "{shown}: {stderr}");
        assert!(code.is_some_and(|c| c != 0), "{shown}: exit {code:?}");
        let name = named.file_name().unwrap().to_string_lossy();
        assert!(stderr.contains(name.as_ref()), "{shown}: {stderr}");
    }
}

#[test]
fn a_missing_file_is_named_with_its_reason_once() {
    let dir = tmp("cli-missing");
    let (missing, out) = (dir.join("no such clip.mp4"), dir.join("out.csv"));
    let (code, _, stderr) = facetrace(&[
        "track".as_ref(),
        missing.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
    ]);
    assert!(code.is_some_and(|c| c != 0), "exit {code:?}");
    assert!(stderr.contains("no such clip.mp4"), "{stderr}");
    // The system's words for it ("No such file or directory (os error 2)"), not twice.
    assert_eq!(stderr.matches("os error").count(), 1, "{stderr}");
}

// ---------- damaged clips, tracked past the damage ----------

/// Frames of a synthetic talking head, and a copy of each clip damaged at fixed places: an
/// H.264 MP4 with one sample's framing broken, a Y4M with a frame cut short, a GIF with one
/// frame's pixels broken, and a JPEG folder with three unreadable files. Each with the frames
/// it must lose.
fn damaged_clips(dir: &Path) -> Vec<(PathBuf, Vec<usize>)> {
    let synth = Synth::new(SynthOptions {
        frames: CLIP,
        size: (320, 240),
        pose_amplitude_deg: [15.0, 8.0, 4.0],
        ..SynthOptions::default()
    })
    .unwrap();
    let frames: Vec<RgbImage> = (0..CLIP).map(|t| synth.frame(t).0.rgb).collect();
    let mut clips = Vec::new();

    // An IDR every 8 frames; sample 10's first NAL claims more bytes than the sample holds.
    let track = encode_frames(&frames, 8);
    let mut mp4 = mux_mp4(&track, 24, 1, true);
    let at = sample_offsets(&mp4, &track)[10];
    mp4[at..at + 4].copy_from_slice(&u32::MAX.to_be_bytes());
    clips.push((write(dir, "damaged.mp4", &mp4), vec![10]));

    let p = dir.join("damaged.y4m");
    let mut w = Y4mWriter::create(&p, 320, 240, 25.0, Y4mChroma::C420).unwrap();
    frames.iter().for_each(|f| w.write_frame(f).unwrap());
    w.finish().unwrap();
    let y4m = std::fs::read(&p).unwrap();
    let frame = 6 + 320 * 240 * 3 / 2;
    let f12 = y4m.len() - (CLIP - 12) * frame;
    let cut = [&y4m[..f12 + frame / 2], &y4m[f12 + frame..]].concat();
    clips.push((write(dir, "damaged.y4m", &cut), vec![12]));

    let (mut gif, starts) = gif_of(&frames, 4);
    break_gif_frame(&mut gif, starts[12]);
    clips.push((write(dir, "damaged.gif", &gif), vec![12]));

    let folder = dir.join("jpegs");
    std::fs::create_dir_all(&folder).unwrap();
    for (t, f) in frames.iter().enumerate() {
        f.save(folder.join(format!("{t:03}.jpg"))).unwrap();
    }
    let mut rng = XorShift(0x1bad);
    for t in [5, 12, 13] {
        std::fs::write(folder.join(format!("{t:03}.jpg")), rng.bytes(2000)).unwrap();
    }
    clips.push((folder, vec![5, 12, 13]));
    clips
}

const CLIP: usize = 24;

#[test]
fn damaged_clips_are_tracked_past_the_damage() {
    let dir = tmp("damaged_clips");
    for (clip, lost) in damaged_clips(&dir) {
        let name = clip.file_name().unwrap().to_string_lossy().into_owned();
        // The pipeline: every frame handed over in order; after each gap the next frame is
        // detected afresh and fitted cold (its fit does not start from the pose before).
        let mut source = video::open(&clip).unwrap();
        let mut pipeline = Pipeline::with_fit(face3d::default_model(), 10);
        let (mut order, mut after_gap, mut tally) = (Vec::new(), false, pipeline::Tally::default());
        let summary = pipeline::run(source.as_mut(), &mut pipeline, None, &mut |item| {
            tally.add(&item);
            match item {
                Item::Frame(f, r) => {
                    order.push(f.index);
                    if after_gap {
                        assert!(
                            r.track.detected,
                            "{name}: frame {} not re-detected",
                            f.index
                        );
                    }
                    after_gap = false;
                }
                Item::Damaged { index, reason, .. } => {
                    assert!(!reason.is_empty());
                    order.push(index);
                    after_gap = true;
                }
            }
            true
        })
        .unwrap();
        assert_eq!(order, (0..CLIP).collect::<Vec<_>>(), "{name}");
        let reported: Vec<usize> = summary
            .damage
            .iter()
            .flat_map(|d| d.frames.clone())
            .collect();
        assert_eq!(reported, lost, "{name}");
        assert_eq!(summary.frames_damaged(), lost.len());
        assert!(summary.error.is_none());
        // Every readable frame is tracked: the frames an H.264 decoder conceals after a lost
        // reference are readable too, if a little smeared.
        assert_eq!(tally.tracked, CLIP - lost.len(), "{name}");
        assert_eq!(tally.damaged, lost.len(), "{name}");

        // The command line: exit 0, a row per frame, the lost ones with success = 0 and why.
        let out = dir.join(format!("{name}.csv"));
        let args = [
            "track".as_ref(),
            clip.as_os_str(),
            "--out".as_ref(),
            out.as_os_str(),
            "--json".as_ref(),
        ];
        let (code, stdout, stderr) = facetrace(&args);
        assert_eq!(code, Some(0), "{name}: {stderr}");
        let j: serde_json::Value = serde_json::from_str(&stdout).unwrap();
        assert_eq!(j["frames"], CLIP, "{name}: {j}");
        assert_eq!(j["frames_damaged"], lost.len(), "{name}: {j}");
        assert_eq!(j["tracked"], CLIP - lost.len(), "{name}: {j}");
        let firsts: Vec<u64> = j["damage_spans"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["first"].as_u64().unwrap())
            .collect();
        assert_eq!(firsts, lost.iter().map(|&i| i as u64).collect::<Vec<_>>());
        let t = read_track(&out).unwrap();
        assert_eq!(t.rows.len(), CLIP);
        let text = std::fs::read_to_string(&out).unwrap();
        assert!(text.lines().next().unwrap().ends_with(",reason"));
        for (row, line) in t.rows.iter().zip(text.lines().skip(1)) {
            let reason = line.rsplit(',').next().unwrap();
            let damaged = lost.contains(&(row.frame as usize));
            assert_eq!(row.shape.is_none(), damaged, "{name}: {line:.40}");
            assert_eq!(!reason.is_empty(), damaged, "{name}: {reason}");
        }
    }
}

#[test]
fn strict_tracking_stops_at_the_first_damaged_frame() {
    let dir = tmp("strict");
    let clips = damaged_clips(&dir);
    let (clip, lost) = &clips[1];
    let out = dir.join("t.csv");
    let args = [
        "track".as_ref(),
        clip.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
        "--strict".as_ref(),
    ];
    let (code, _, stderr) = facetrace(&args);
    assert_eq!(code, Some(1), "{stderr}");
    assert!(
        stderr.contains(&format!("stopped after {} frames", lost[0])),
        "{stderr}"
    );
    assert!(
        stderr.contains("damaged.y4m") && stderr.contains("cut short"),
        "{stderr}"
    );
    assert_eq!(read_track(&out).unwrap().rows.len(), lost[0]);
    // eval-track counts the damage of the folder in its summary, rows aligned with frames.
    let (folder, lost) = &clips[3];
    let (code, stdout, stderr) =
        facetrace(&["eval-track".as_ref(), folder.as_os_str(), "--json".as_ref()]);
    assert_eq!(code, Some(0), "{stderr}");
    let j: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(
        (j["frames"].as_u64(), j["frames_damaged"].as_u64()),
        (Some(CLIP as u64), Some(lost.len() as u64)),
        "{j}"
    );
    assert_eq!(j["damage_spans"].as_array().unwrap().len(), 3, "{j}");
}

#[test]
fn a_closed_stdout_ends_the_cli_quietly() {
    // `facetrace video-info F | head -0`: the reader is gone before the first line is written.
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let out = Command::new(env!("CARGO_BIN_EXE_facetrace"))
        .args(["video-info", HIGH_MP4])
        .stdout(writer)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(!stderr.contains("Broken pipe"), "{stderr}");
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        // Ended by SIGPIPE, as other Unix tools are (or finished, had nothing been written).
        assert!(
            out.status.signal() == Some(libc::SIGPIPE) || out.status.success(),
            "{:?}",
            out.status
        );
    }
}

// ---------- degenerate numbers ----------

/// A face-like shape in pixels: the ASM's mean shape, 60 px in RMS radius, around (160, 120).
fn face() -> Shape {
    let m = AsmModel::default_model().shape.mean;
    m.transformed(60.0 / m.rms_radius(), 0.0, Vec2::new(160.0, 120.0))
}

/// Degenerate shapes: all points at one place, all on one line, one NaN, huge coordinates.
fn degenerate() -> [(&'static str, Shape); 4] {
    let point = Shape([Vec2::new(3.3, -7.1); N_POINTS]);
    let mut line = Shape::default();
    for (i, p) in line.0.iter_mut().enumerate() {
        *p = Vec2::new(i as f32, 2.0 * i as f32 + 1.0);
    }
    let mut nan = face();
    nan[30].x = f32::NAN;
    let huge = face().transformed(1e30, 0.0, Vec2::ZERO);
    [
        ("point", point),
        ("line", line),
        ("nan", nan),
        ("huge", huge),
    ]
}

fn sim_is_finite(s: &Similarity) -> bool {
    s.a.is_finite() && s.t.is_finite()
}

#[test]
fn alignment_of_degenerate_shapes_is_finite_or_an_error() {
    let good = face();
    let shapes: Vec<(&str, Shape)> = std::iter::once(("face", good))
        .chain(degenerate())
        .collect();
    for (na, a) in &shapes {
        for (nb, b) in &shapes {
            let s = align(a, b, None);
            assert!(sim_is_finite(&s), "align({na}, {nb}) = {s:?}");
        }
    }
    let [(_, point), (_, line), (_, nan), (_, huge)] = degenerate();
    // The documented answers.
    let t = align(&point, &good, None);
    assert_eq!(t.a, Vec2::X, "from a point: a translation");
    assert!((t.t - (good.centroid() - point.centroid())).length() < 1e-3);
    assert!(
        align(&good, &point, None).scale() < 1e-6,
        "onto a point: scale 0"
    );
    assert_eq!(align(&nan, &good, None), Similarity::IDENTITY);
    assert_eq!(align(&huge, &good, None), Similarity::IDENTITY);
    assert!(normalised(&point).0.iter().all(|p| p.length() < 1e-6));

    let msg = |r: facetrace::Result<(Vec<Shape>, Shape)>| match r {
        Err(e @ Error::Numeric { .. }) => e.to_string(),
        Err(e) => panic!("expected a numeric error, got {e}"),
        Ok(_) => panic!("accepted"),
    };
    assert!(msg(procrustes(&[])).contains("no shapes"));
    let m = msg(procrustes(&[good, point]));
    assert!(m.contains("shape 1 has all its points at one place"), "{m}");
    assert!(msg(procrustes(&[nan])).contains("shape 0 has a non-finite point"));
    assert!(msg(procrustes(&[good, huge])).contains("too large"));
    // A line is a valid (if flat) shape.
    let (aligned, mean) = procrustes(&[good, line]).unwrap();
    assert!(mean.is_finite() && aligned.iter().all(Shape::is_finite));
    assert!(ShapeModel::train(&[], &mean, 0.98).is_err());
    let e = ShapeModel::train(&[nan], &mean, 0.98).unwrap_err();
    assert!(matches!(e, Error::Numeric { .. }), "{e}");
    // Identical shapes: no variance, no modes, no NaN shares.
    let (pca, shares) = ShapeModel::train(&[mean, mean], &mean, 0.98).unwrap();
    assert!(pca.modes.is_empty() && shares.is_empty());
}

#[test]
fn projection_and_search_from_degenerate_shapes_stay_finite() {
    let model = AsmModel::default_model();
    let mut img = GrayImage::new(320, 240);
    for (k, v) in img.data.iter_mut().enumerate() {
        *v = ((k * 7919) % 251) as f32;
    }
    // Found by fuzzing (fuzz/ asm_model): a candidate point cast from a huge frame coordinate
    // overflowed `x + 1` in the Sobel filter (a panic where overflow checks are on).
    assert!(img.sobel_at(isize::MAX, isize::MIN).is_finite());
    for (name, s) in degenerate() {
        let proj = model.shape.project(&s, None, 3.0);
        assert!(
            proj.b.iter().all(|b| b.is_finite()),
            "{name}: b = {:?}",
            proj.b
        );
        if s.is_finite() {
            assert!(proj.shape.is_finite(), "{name}: NaN in the projection");
        } else {
            // The target comes back as it was, b = 0: nothing made up.
            assert_eq!(proj.shape.0[0], s.0[0]);
            assert!(proj.b.iter().all(|b| *b == 0.0));
        }
        for opts in [SearchOptions::default(), SearchOptions::paper()] {
            let r = facetrace::landmarks::asm::search(&model, &img, &s, &opts);
            let what = format!(
                "{name}, regression {} trees {}: {r:?}",
                opts.regression, opts.trees
            );
            if name == "nan" || name == "huge" {
                // Nothing to search from: a failed search, confidence 0.
                assert!(
                    r.profile_cost == f32::INFINITY && r.shape_cost == f32::INFINITY,
                    "{what}"
                );
                assert_eq!(track::confidence(r.profile_cost, r.shape_cost), 0.0);
            } else {
                assert!(
                    r.shape.is_finite() && r.profile_cost.is_finite() && r.shape_cost.is_finite(),
                    "{what}"
                );
            }
        }
    }
}

#[test]
fn metrics_of_degenerate_shapes_are_finite_or_documented() {
    let good = face();
    let [(_, point), (_, line), (_, nan), _] = degenerate();
    // Coinciding eye corners in the truth: a huge error, not NaN; a NaN estimate is counted apart.
    assert!(nme(&good, &point).is_finite() && nme(&good, &point) > 1.0);
    let s = summarise(&[0.02, nme(&nan, &good), f32::INFINITY, 0.04]);
    assert_eq!((s.count, s.non_finite), (2, 2));
    assert!((s.mean - 0.03).abs() < 1e-6);
    let none = summarise(&[f32::NAN]);
    assert_eq!((none.count, none.non_finite), (0, 1));
    assert!(cumulative_curve(&[f32::NAN], 0.1, 4)
        .iter()
        .all(|(_, f)| *f == 0.0));
    // Jitter: a NaN shape counts as a lost frame.
    let track = [
        Some(good),
        Some(nan),
        Some(good),
        Some(line),
        Some(good),
        Some(good),
    ];
    assert!(jitter(&track).is_some_and(f32::is_finite));
    assert_eq!(jitter(&[Some(nan), Some(nan), Some(nan)]), None);
    // 3D: degenerate clouds give the documented NaN e3D and identity rotations.
    let p3 = [glam::Vec3::ONE; N_POINTS];
    let m3 = face3d::default_model().mean;
    assert!(e3d(&m3, &p3).is_nan());
    assert_eq!(procrustes_rotation(&p3, &m3), glam::Mat3::IDENTITY);
    let nan_r = glam::Mat3::from_diagonal(glam::Vec3::new(f32::NAN, 1.0, 1.0));
    assert!(rotation_error_deg(&glam::Mat3::IDENTITY, &nan_r).is_nan());
}

#[test]
fn meshes_of_degenerate_landmarks() {
    let opts = MeshOptions::default();
    let m3 = face3d::default_model().mean;
    let good2 = face();
    let [(_, point2), (_, line2), (_, nan2), _] = degenerate();
    let point3 = [glam::Vec3::new(1.0, 2.0, 3.0); N_POINTS];
    let line3: [glam::Vec3; N_POINTS] = std::array::from_fn(|i| glam::Vec3::splat(i as f32));
    for (name, s3, s2) in [
        ("3D point", point3, good2),
        ("3D line", line3, good2),
        ("2D point", m3, point2),
        ("2D line", m3, line2),
    ] {
        let mesh = mesh::build(&s3, &s2, (320, 240), &opts).unwrap();
        assert!(mesh.positions.iter().all(|p| p.is_finite()), "{name}");
        assert!(mesh.uvs.iter().all(|p| p.is_finite()), "{name}");
        assert!(
            mesh.normals.iter().all(|n| (n.length() - 1.0).abs() < 1e-3),
            "{name}: normals not unit"
        );
    }
    let huge3 = m3.map(|p| p * 1e30);
    let e = mesh::build(&huge3, &good2, (320, 240), &opts).unwrap_err();
    assert!(matches!(e, Error::Numeric { .. }), "{e}");
    assert!(mesh::build(&m3, &nan2, (320, 240), &opts).is_err());
}

#[test]
fn track_rows_with_nan_are_refused_when_written() {
    let [_, _, (_, nan), _] = degenerate();
    let good = face();
    let mut w = TrackWriter::new(Vec::new(), Some(1)).unwrap();
    let e = w.write(7, 0.28, Some(&nan), 0.9, None).unwrap_err();
    assert_eq!(e.kind(), std::io::ErrorKind::InvalidInput);
    assert!(e.to_string().contains("frame 7"), "{e}");
    assert!(w.write(8, f64::NAN, Some(&good), 0.9, None).is_err());
    assert!(w.write(9, 0.36, Some(&good), f32::NAN, None).is_err());
    let fit = FitColumns {
        angles_deg: [0.0; 3],
        translation_cm: [0.0, 0.0, 50.0],
        landmarks: vec![glam::Vec3::ZERO; N_POINTS],
        coeffs: vec![0.5],
        rms_px: f32::NAN,
    };
    assert!(w.write(10, 0.4, Some(&good), 0.9, Some(&fit)).is_err());
    // A lost frame's confidence is not written, so it may be anything.
    w.write(11, 0.44, None, f32::NAN, None).unwrap();
    w.write(12, 0.48, Some(&good), 0.9, None).unwrap();
    let text = String::from_utf8(w.finish().unwrap()).unwrap();
    let t = facetrace::io::track_csv::parse_track(&text, Path::new("w.csv")).unwrap();
    assert_eq!(t.rows.len(), 2, "only the good rows were written");
}
