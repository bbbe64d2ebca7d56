//! Per-frame landmark tracks as CSV, in two dialects:
//! - facetrace/OpenFace-like: a header naming `frame`, `timestamp`, `success`, `confidence`,
//!   `x_0..x_67`, `y_0..y_67` (other columns, such as pose or basis coefficients, are ignored;
//!   spaces after commas are allowed, as OpenFace writes them). `success = 0` marks a lost
//!   frame, whose landmarks are not read.
//! - the dlib reference track: `frame,x0,y0,...,x67,y67` (every row a found face).
//!
//! Coordinates are 0-based pixels. A malformed file is an error naming the file, the line and
//! the column.

use crate::error::{Error, Result};
use crate::shape::{Shape, N_POINTS};
use glam::Vec2;
use std::path::Path;

/// One row of a track.
#[derive(Clone, Debug, PartialEq)]
pub struct TrackRow {
    /// The frame number as written in the file.
    pub frame: u64,
    /// Seconds, where the file has a `timestamp` column.
    pub timestamp: Option<f64>,
    /// Tracker confidence, where the file has a `confidence` column.
    pub confidence: Option<f32>,
    /// The landmarks; `None` where the row says the face was lost (`success = 0`).
    pub shape: Option<Shape>,
}

/// A whole track file, in file order.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct TrackFile {
    pub rows: Vec<TrackRow>,
}

impl TrackFile {
    /// The shapes in file order, `None` for lost frames (the input of NRSfM).
    pub fn shapes(&self) -> Vec<Option<Shape>> {
        self.rows.iter().map(|r| r.shape).collect()
    }

    /// The track laid out by frame number: frames missing from the file, and rows with
    /// `success` 0, become `None`; the times come from `timestamp` where the file has it, else
    /// from the frame number and `fps`. `path` names the file in errors.
    pub fn by_frame(&self, path: &Path, fps: f64) -> Result<FrameTrack> {
        let frames = self
            .rows
            .iter()
            .map(|r| r.frame as usize + 1)
            .max()
            .unwrap_or(0);
        // The layout is sized by the largest frame number: one forged number must not make it
        // absurd. Lost frames may be missing (dlib's dialect), but not whole hours of them.
        let limit = 16 * self.rows.len() + 100_000;
        if frames > limit {
            return Err(Error::Invalid(format!(
                "{}: frame number {} in a track of {} rows: the frame numbers are not those of one video",
                path.display(),
                frames - 1,
                self.rows.len()
            )));
        }
        let mut track = FrameTrack {
            shapes: vec![None; frames],
            times: (0..frames).map(|f| f as f64 / fps).collect(),
        };
        for row in &self.rows {
            let f = row.frame as usize;
            track.shapes[f] = row.shape;
            if let Some(t) = row.timestamp {
                track.times[f] = t;
            }
        }
        Ok(track)
    }
}

/// A 2D track by frame number: per frame an optional shape and its time in seconds.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct FrameTrack {
    pub shapes: Vec<Option<Shape>>,
    pub times: Vec<f64>,
}

impl FrameTrack {
    /// Keeps the first `n` frames.
    pub fn truncate(&mut self, n: usize) {
        self.shapes.truncate(n);
        self.times.truncate(n);
    }

    /// Appends one frame (`None`: no face).
    pub fn push(&mut self, shape: Option<Shape>, time_s: f64) {
        self.shapes.push(shape);
        self.times.push(time_s);
    }
}

/// Reads a track CSV (either dialect, recognised by its header).
pub fn read_track(path: &Path) -> Result<TrackFile> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    parse_track(&text, path)
}

/// Reads a track CSV laid out by frame number ([`TrackFile::by_frame`]).
pub fn read_frame_track(path: &Path, fps: f64) -> Result<FrameTrack> {
    read_track(path)?.by_frame(path, fps)
}

/// Parses the text of a track CSV; `path` only names the input in errors.
pub fn parse_track(text: &str, path: &Path) -> Result<TrackFile> {
    let err = |line: usize, msg: String| Error::Csv {
        path: path.to_path_buf(),
        line,
        msg,
    };
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l));
    let (header_line, header) = loop {
        match lines.next() {
            None => return Err(err(1, "empty file: no header".into())),
            Some((_, l)) if l.trim().is_empty() || l.starts_with('#') => continue,
            Some((n, l)) => break (n, l),
        }
    };
    let names: Vec<String> = header.split(',').map(|c| c.trim().to_string()).collect();
    let find = |name: &str| names.iter().position(|c| c == name);
    let frame_col =
        find("frame").ok_or_else(|| err(header_line, "missing column `frame`".into()))?;
    // The OpenFace-like dialect names x_0; the dlib one x0.
    let underscore = find("x_0").is_some();
    let col = |axis: char, i: usize| -> Result<usize> {
        let name = if underscore {
            format!("{axis}_{i}")
        } else {
            format!("{axis}{i}")
        };
        find(&name).ok_or_else(|| err(header_line, format!("missing column `{name}`")))
    };
    let mut xy = Vec::with_capacity(N_POINTS);
    for i in 0..N_POINTS {
        xy.push((col('x', i)?, col('y', i)?));
    }
    let success_col = find("success");
    if underscore && success_col.is_none() {
        return Err(err(header_line, "missing column `success`".into()));
    }
    let timestamp_col = find("timestamp");
    let confidence_col = find("confidence");

    let mut rows = Vec::new();
    for (n, line) in lines {
        // Comment lines (the app's exports say which 3D model they used).
        if line.trim().is_empty() || line.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if fields.len() != names.len() {
            return Err(err(
                n,
                format!("{} fields, the header has {}", fields.len(), names.len()),
            ));
        }
        let num = |c: usize| -> Result<f64> {
            fields[c].parse::<f64>().map_err(|_| {
                err(
                    n,
                    format!("column `{}`: {:?} is not a number", names[c], fields[c]),
                )
            })
        };
        let frame_v = num(frame_col)?;
        if !(frame_v >= 0.0 && frame_v.fract() == 0.0 && frame_v < 1e15) {
            return Err(err(
                n,
                format!(
                    "column `frame`: {:?} is not a frame number",
                    fields[frame_col]
                ),
            ));
        }
        let success = match success_col {
            Some(c) => match fields[c] {
                "1" | "1.0" => true,
                "0" | "0.0" => false,
                other => {
                    return Err(err(
                        n,
                        format!("column `success`: {other:?} is neither 0 nor 1"),
                    ));
                }
            },
            None => true,
        };
        let finite = |c: usize| -> Result<f64> {
            let v = num(c)?;
            if !v.is_finite() {
                return Err(err(
                    n,
                    format!("column `{}`: {:?} is not finite", names[c], fields[c]),
                ));
            }
            Ok(v)
        };
        let timestamp = timestamp_col.map(finite).transpose()?;
        let confidence = confidence_col
            .map(|c| {
                // Kept as f32: a value beyond its range would become infinite.
                let v = finite(c)? as f32;
                if !v.is_finite() {
                    return Err(err(
                        n,
                        format!("column `confidence`: {:?} is out of range", fields[c]),
                    ));
                }
                Ok(v)
            })
            .transpose()?;
        let shape = if success {
            let mut s = Shape::default();
            for (i, &(cx, cy)) in xy.iter().enumerate() {
                let (x, y) = (num(cx)?, num(cy)?);
                if !(x.is_finite() && y.is_finite() && x.abs() < 1e7 && y.abs() < 1e7) {
                    return Err(err(
                        n,
                        format!("point {i}: ({x:?}, {y:?}) is not a usable coordinate"),
                    ));
                }
                s.0[i] = Vec2::new(x as f32, y as f32);
            }
            Some(s)
        } else {
            None
        };
        rows.push(TrackRow {
            frame: frame_v as u64,
            timestamp,
            confidence,
            shape,
        });
    }
    Ok(TrackFile { rows })
}

/// The 3D columns of a row, present when the track was fitted with a 3D model.
#[derive(Clone, Debug, PartialEq)]
pub struct FitColumns {
    /// Rotation angles (α, β, γ) in degrees, R = R_z(γ) R_x(α) R_y(β).
    pub angles_deg: [f32; 3],
    pub translation_cm: [f32; 3],
    /// The 68 fitted 3D landmarks in camera coordinates, cm.
    pub landmarks: Vec<glam::Vec3>,
    pub coeffs: Vec<f32>,
    pub rms_px: f32,
}

impl From<&crate::fit::FrameFit> for FitColumns {
    fn from(f: &crate::fit::FrameFit) -> Self {
        FitColumns {
            angles_deg: f.pose.angles_deg,
            translation_cm: f.pose.translation_cm.to_array(),
            landmarks: f.landmarks_camera().to_vec(),
            coeffs: f.coeffs.clone(),
            rms_px: f.rms_px,
        }
    }
}

/// Writes a track in the OpenFace-like dialect, one row at a time:
/// `frame, timestamp, success, confidence, x_0..x_67, y_0..y_67`, then, with `k` = Some, the 3D
/// columns `pose_Rx, pose_Ry, pose_Rz, pose_Tx, pose_Ty, pose_Tz, X_0..X_67, Y_0..Y_67,
/// Z_0..Z_67, p_1..p_k, rms`, then, made [`with_reason`](Self::with_reason), `reason`: why a
/// frame could not be decoded, empty for the others. Lost and undecodable frames get
/// `success = 0` and empty values. A row with a NaN or infinite number is refused
/// (`InvalidInput`), so that every file written reads back.
pub struct TrackWriter<W: std::io::Write> {
    out: W,
    k: Option<usize>,
    reason: bool,
}

impl<W: std::io::Write> TrackWriter<W> {
    pub fn new(out: W, k: Option<usize>) -> std::io::Result<Self> {
        Self::create(out, k, false)
    }

    /// A writer with the `reason` column, for tracks of videos that may be damaged.
    pub fn with_reason(out: W, k: Option<usize>) -> std::io::Result<Self> {
        Self::create(out, k, true)
    }

    fn create(mut out: W, k: Option<usize>, reason: bool) -> std::io::Result<Self> {
        let mut h = String::from("frame,timestamp,success,confidence");
        for axis in ['x', 'y'] {
            for i in 0..N_POINTS {
                h.push_str(&format!(",{axis}_{i}"));
            }
        }
        if let Some(k) = k {
            h.push_str(",pose_Rx,pose_Ry,pose_Rz,pose_Tx,pose_Ty,pose_Tz");
            for axis in ['X', 'Y', 'Z'] {
                for i in 0..N_POINTS {
                    h.push_str(&format!(",{axis}_{i}"));
                }
            }
            for j in 1..=k {
                h.push_str(&format!(",p_{j}"));
            }
            h.push_str(",rms");
        }
        if reason {
            h.push_str(",reason");
        }
        writeln!(out, "{h}")?;
        Ok(TrackWriter { out, k, reason })
    }

    pub fn write(
        &mut self,
        frame: usize,
        timestamp: f64,
        shape: Option<&Shape>,
        confidence: f32,
        fit: Option<&FitColumns>,
    ) -> std::io::Result<()> {
        use std::fmt::Write as _;
        // A lost frame's confidence is not written.
        let finite = timestamp.is_finite()
            && shape.is_none_or(|s| s.is_finite() && confidence.is_finite())
            && fit.is_none_or(|f| {
                f.angles_deg
                    .iter()
                    .chain(&f.translation_cm)
                    .chain(&f.coeffs)
                    .chain([&f.rms_px])
                    .all(|v| v.is_finite())
                    && f.landmarks.iter().all(|p| p.is_finite())
            });
        if !finite {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!("track row of frame {frame}: a number is NaN or infinite"),
            ));
        }
        let mut s = String::with_capacity(4096);
        match shape {
            Some(sh) => {
                let _ = write!(s, "{frame},{timestamp:.4},1,{confidence:.3}");
                for p in sh.0.iter() {
                    let _ = write!(s, ",{:.3}", p.x);
                }
                for p in sh.0.iter() {
                    let _ = write!(s, ",{:.3}", p.y);
                }
            }
            None => {
                let _ = write!(s, "{frame},{timestamp:.4},0,0");
                s.push_str(&",".repeat(2 * N_POINTS));
            }
        }
        if let Some(k) = self.k {
            match fit {
                Some(f) => {
                    for v in f.angles_deg.iter().chain(&f.translation_cm) {
                        let _ = write!(s, ",{v:.4}");
                    }
                    for axis in 0..3 {
                        for p in &f.landmarks {
                            let _ = write!(s, ",{:.4}", p[axis]);
                        }
                    }
                    for j in 0..k {
                        let _ = write!(s, ",{:.5}", f.coeffs.get(j).copied().unwrap_or(0.0));
                    }
                    let _ = write!(s, ",{:.4}", f.rms_px);
                }
                None => s.push_str(&",".repeat(6 + 3 * N_POINTS + k + 1)),
            }
        }
        if self.reason {
            s.push(',');
        }
        writeln!(self.out, "{s}")
    }

    /// Writes the row of a frame that could not be decoded: `success = 0` and, in the `reason`
    /// column where there is one, why (commas become semicolons and line breaks spaces, since
    /// the reader splits rows at every comma).
    pub fn write_damaged(
        &mut self,
        frame: usize,
        timestamp: f64,
        reason: &str,
    ) -> std::io::Result<()> {
        if !timestamp.is_finite() {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!("track row of frame {frame}: the timestamp is NaN or infinite"),
            ));
        }
        let mut s = format!("{frame},{timestamp:.4},0,0");
        let empty = 2 * N_POINTS + self.k.map_or(0, |k| 6 + 3 * N_POINTS + k + 1);
        s.push_str(&",".repeat(empty));
        if self.reason {
            s.push(',');
            s.extend(reason.chars().map(|c| match c {
                ',' => ';',
                '\n' | '\r' => ' ',
                c => c,
            }));
        }
        writeln!(self.out, "{s}")
    }

    pub fn finish(mut self) -> std::io::Result<W> {
        self.out.flush()?;
        Ok(self.out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_with_a_lost_frame() {
        let mut a = Shape::default();
        for (i, p) in a.0.iter_mut().enumerate() {
            *p = Vec2::new(i as f32, 2.0 * i as f32 + 0.5);
        }
        let mut w = TrackWriter::new(Vec::new(), None).unwrap();
        w.write(0, 0.0, Some(&a), 1.0, None).unwrap();
        w.write(1, 0.04, None, 0.0, None).unwrap();
        let text = String::from_utf8(w.finish().unwrap()).unwrap();
        let t = parse_track(&text, Path::new("t.csv")).unwrap();
        assert_eq!(t.rows.len(), 2);
        assert_eq!(t.rows[0].shape, Some(a));
        assert_eq!(t.rows[1].shape, None);
        assert_eq!(t.rows[1].timestamp, Some(0.04));
    }

    #[test]
    fn by_frame_puts_each_row_at_its_frame_and_refuses_forged_numbers() {
        let a = Shape::default();
        let row = |frame, timestamp| TrackRow {
            frame,
            timestamp,
            confidence: None,
            shape: Some(a),
        };
        let file = TrackFile {
            rows: vec![row(3, None), row(1, Some(0.5))],
        };
        let t = file.by_frame(Path::new("t.csv"), 10.0).unwrap();
        assert_eq!(t.shapes, vec![None, Some(a), None, Some(a)]);
        assert_eq!(t.times, vec![0.0, 0.5, 0.2, 0.3]);
        let forged = TrackFile {
            rows: vec![row(1 << 40, None)],
        };
        let e = forged.by_frame(Path::new("t.csv"), 10.0).unwrap_err();
        assert!(e.to_string().contains("t.csv: frame number"), "{e}");
    }

    #[test]
    fn damaged_rows_carry_a_reason_and_read_back_as_lost() {
        let mut a = Shape::default();
        for (i, p) in a.0.iter_mut().enumerate() {
            *p = Vec2::new(i as f32, 1.0);
        }
        for k in [None, Some(2)] {
            let mut w = TrackWriter::with_reason(Vec::new(), k).unwrap();
            w.write(0, 0.0, Some(&a), 1.0, None).unwrap();
            w.write_damaged(1, 0.04, "sample 1 is damaged: bad, very\nbad")
                .unwrap();
            let text = String::from_utf8(w.finish().unwrap()).unwrap();
            let lines: Vec<&str> = text.lines().collect();
            assert!(lines[0].ends_with(",reason"));
            assert!(lines[1].ends_with(','), "{}", lines[1]);
            assert!(lines[2].starts_with("1,0.0400,0,0,"), "{}", lines[2]);
            assert!(lines[2].ends_with(",sample 1 is damaged: bad; very bad"));
            let t = parse_track(&text, Path::new("t.csv")).unwrap();
            assert_eq!(t.rows.len(), 2);
            assert_eq!(t.rows[0].shape, Some(a));
            assert_eq!((t.rows[1].frame, t.rows[1].shape), (1, None));
        }
    }

    #[test]
    fn dlib_dialect_and_errors_name_line_and_column() {
        let mut header = String::from("frame");
        let mut row = String::from("7");
        for i in 0..N_POINTS {
            header.push_str(&format!(",x{i},y{i}"));
            row.push_str(&format!(",{i}.0,1.5"));
        }
        let t = parse_track(&format!("{header}\n{row}\n"), Path::new("d.csv")).unwrap();
        assert_eq!(t.rows[0].frame, 7);
        assert_eq!(t.rows[0].shape.unwrap().0[3], Vec2::new(3.0, 1.5));
        let bad = parse_track(
            &format!("{}\n{row}\n", header.replace(",y5", ",q5")),
            Path::new("d.csv"),
        );
        let msg = bad.unwrap_err().to_string();
        assert!(msg.contains("d.csv:1") && msg.contains("`y5`"), "{msg}");
        let bad = parse_track(
            &format!("{header}\n{}\n", row.replacen("1.5", "abc", 1)),
            Path::new("d.csv"),
        );
        let msg = bad.unwrap_err().to_string();
        assert!(msg.contains("d.csv:2") && msg.contains("`y0`"), "{msg}");
    }
}
