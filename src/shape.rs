//! The 68-point face shape (iBUG 300-W scheme), its topology, and the 300-W `.pts` format.
//!
//! On disk `.pts` coordinates are 1-based (300-W convention); in memory they are 0-based pixel
//! centres. Point order: jaw 0-16, right brow 17-21, left brow 22-26, nose bridge 27-30,
//! nostrils 31-35, right eye 36-41, left eye 42-47, outer lip 48-59, inner lip 60-67.

use crate::error::{Error, Result};
use glam::Vec2;
use std::path::Path;

pub const N_POINTS: usize = 68;

/// The outer eye corners that normalise the 300-W error (0-based).
pub const OUTER_EYE_CORNERS: (usize, usize) = (36, 45);

/// Points nearly fixed to the skull when the 68 points are fixed on the face (a 3D scan's
/// vertices, markers): the top of the face contour by the ears (0, 1, 15, 16), the nose from
/// bridge to tip (27–30) and the eye corners (36, 39, 42, 45). On ICT's expressions they move
/// 0.03–0.13 cm (s.d.), against 0.3–2 cm for the mouth, the chin and the brows, and the wide
/// contour points make a turn well determined about every axis. In 300-W's annotations (and so
/// in every tracker trained on them) the contour lies on the face's silhouette instead, and
/// slides over the face as the head turns.
pub const SKULL_POINTS: [usize; 12] = [0, 1, 15, 16, 27, 28, 29, 30, 36, 39, 42, 45];

/// A contour of the iBUG 68 scheme: a run of consecutive point indices, open or closed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Contour {
    pub name: &'static str,
    pub first: usize,
    pub last: usize,
    pub closed: bool,
}

impl Contour {
    pub fn indices(&self) -> std::ops::RangeInclusive<usize> {
        self.first..=self.last
    }
}

/// The contours of the iBUG 68 scheme, in point order; every point lies on exactly one.
pub const CONTOURS: [Contour; 9] = [
    Contour {
        name: "jaw",
        first: 0,
        last: 16,
        closed: false,
    },
    Contour {
        name: "right brow",
        first: 17,
        last: 21,
        closed: false,
    },
    Contour {
        name: "left brow",
        first: 22,
        last: 26,
        closed: false,
    },
    Contour {
        name: "nose bridge",
        first: 27,
        last: 30,
        closed: false,
    },
    Contour {
        name: "nostrils",
        first: 31,
        last: 35,
        closed: false,
    },
    Contour {
        name: "right eye",
        first: 36,
        last: 41,
        closed: true,
    },
    Contour {
        name: "left eye",
        first: 42,
        last: 47,
        closed: true,
    },
    Contour {
        name: "outer lip",
        first: 48,
        last: 59,
        closed: true,
    },
    Contour {
        name: "inner lip",
        first: 60,
        last: 67,
        closed: true,
    },
];

/// For each point, its partner in a left-right mirrored face.
pub const MIRROR: [usize; N_POINTS] = [
    16, 15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0, // jaw
    26, 25, 24, 23, 22, 21, 20, 19, 18, 17, // brows
    27, 28, 29, 30, // nose bridge
    35, 34, 33, 32, 31, // nostrils
    45, 44, 43, 42, 47, 46, // right eye -> left eye
    39, 38, 37, 36, 41, 40, // left eye -> right eye
    54, 53, 52, 51, 50, 49, 48, 59, 58, 57, 56, 55, // outer lip
    64, 63, 62, 61, 60, 67, 66, 65, // inner lip
];

/// The two neighbours of each point along its contour (an end point of an open contour has
/// itself as one neighbour), used for the profile normals.
pub fn contour_neighbours() -> [(usize, usize); N_POINTS] {
    let mut out = [(0, 0); N_POINTS];
    for c in CONTOURS {
        for i in c.indices() {
            let prev = if i > c.first {
                i - 1
            } else if c.closed {
                c.last
            } else {
                i
            };
            let next = if i < c.last {
                i + 1
            } else if c.closed {
                c.first
            } else {
                i
            };
            out[i] = (prev, next);
        }
    }
    out
}

/// A 68-point 2D face shape in pixel coordinates (0-based).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Shape(pub [Vec2; N_POINTS]);

impl Default for Shape {
    fn default() -> Self {
        Shape([Vec2::ZERO; N_POINTS])
    }
}

impl std::ops::Index<usize> for Shape {
    type Output = Vec2;
    fn index(&self, i: usize) -> &Vec2 {
        &self.0[i]
    }
}

impl std::ops::IndexMut<usize> for Shape {
    fn index_mut(&mut self, i: usize) -> &mut Vec2 {
        &mut self.0[i]
    }
}

impl Shape {
    pub fn points(&self) -> &[Vec2; N_POINTS] {
        &self.0
    }

    /// Interleaved `x0, y0, x1, y1, ...`.
    pub fn to_flat(&self) -> [f32; 2 * N_POINTS] {
        let mut out = [0.0; 2 * N_POINTS];
        for (i, p) in self.0.iter().enumerate() {
            out[2 * i] = p.x;
            out[2 * i + 1] = p.y;
        }
        out
    }

    /// From interleaved `x0, y0, x1, y1, ...`; `flat` must hold 136 numbers.
    pub fn from_flat(flat: &[f32]) -> Shape {
        assert_eq!(flat.len(), 2 * N_POINTS, "a flat shape has 136 numbers");
        let mut s = Shape::default();
        for i in 0..N_POINTS {
            s.0[i] = Vec2::new(flat[2 * i], flat[2 * i + 1]);
        }
        s
    }

    pub fn is_finite(&self) -> bool {
        self.0.iter().all(|p| p.is_finite())
    }

    pub fn centroid(&self) -> Vec2 {
        self.0.iter().copied().sum::<Vec2>() / N_POINTS as f32
    }

    /// Root mean square distance of the points from their centroid.
    pub fn rms_radius(&self) -> f32 {
        let c = self.centroid();
        (self
            .0
            .iter()
            .map(|p| (*p - c).length_squared())
            .sum::<f32>()
            / N_POINTS as f32)
            .sqrt()
    }

    /// (min, max) corners of the bounding box.
    pub fn bbox(&self) -> (Vec2, Vec2) {
        let min = self
            .0
            .iter()
            .copied()
            .fold(Vec2::splat(f32::INFINITY), Vec2::min);
        let max = self
            .0
            .iter()
            .copied()
            .fold(Vec2::splat(f32::NEG_INFINITY), Vec2::max);
        (min, max)
    }

    /// Distance between the outer eye corners (points 36 and 45): the 300-W normaliser.
    pub fn outer_eye_distance(&self) -> f32 {
        self.0[OUTER_EYE_CORNERS.0].distance(self.0[OUTER_EYE_CORNERS.1])
    }

    /// Applies `p -> scale * rot(angle) * p + t` to every point.
    pub fn transformed(&self, scale: f32, angle: f32, t: Vec2) -> Shape {
        let r = Vec2::from_angle(angle) * scale;
        let mut out = *self;
        for p in out.0.iter_mut() {
            *p = r.rotate(*p) + t;
        }
        out
    }

    /// The left-right mirror image about the vertical line `x = axis_x`, with the point order
    /// mirrored so that point i is still the same part of the face.
    pub fn mirrored(&self, axis_x: f32) -> Shape {
        let mut out = Shape::default();
        for (i, &j) in MIRROR.iter().enumerate() {
            let p = self.0[j];
            out.0[i] = Vec2::new(2.0 * axis_x - p.x, p.y);
        }
        out
    }

    /// Mean point-to-point distance to `other`.
    pub fn mean_distance(&self, other: &Shape) -> f32 {
        self.0
            .iter()
            .zip(other.0.iter())
            .map(|(a, b)| a.distance(*b))
            .sum::<f32>()
            / N_POINTS as f32
    }
}

/// Reads a 300-W `.pts` file (68 points, 1-based) into a 0-based shape.
pub fn read_pts(path: &Path) -> Result<Shape> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    parse_pts(&text, path)
}

/// The `.pts` files of one folder (not its subfolders), sorted; an error when there are none.
pub fn list_pts(dir: &Path) -> Result<Vec<std::path::PathBuf>> {
    let mut pts: Vec<_> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "pts"))
        .collect();
    if pts.is_empty() {
        return Err(Error::Invalid(format!("{}: no .pts files", dir.display())));
    }
    pts.sort();
    Ok(pts)
}

/// The shapes of every `.pts` file of these folders ([`list_pts`]), folder by folder.
pub fn read_pts_dirs(dirs: &[std::path::PathBuf]) -> Result<Vec<Shape>> {
    let mut shapes = Vec::new();
    for dir in dirs {
        for p in list_pts(dir)? {
            shapes.push(read_pts(&p)?);
        }
    }
    Ok(shapes)
}

/// Parses the text of a `.pts` file; `path` only names the input in errors.
pub fn parse_pts(text: &str, path: &Path) -> Result<Shape> {
    let err = |line: usize, msg: String| Error::Pts {
        path: path.to_path_buf(),
        line,
        msg,
    };
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty());
    let mut declared: Option<usize> = None;
    // Header: key: value lines until the opening brace.
    loop {
        let Some((n, l)) = lines.next() else {
            return Err(err(
                text.lines().count().max(1),
                "missing '{' before the points".into(),
            ));
        };
        if l == "{" {
            break;
        }
        let Some((key, value)) = l.split_once(':') else {
            return Err(err(
                n,
                format!("expected a 'key: value' header line or '{{', found {l:?}"),
            ));
        };
        match key.trim() {
            "version" => {}
            "n_points" => {
                let v: usize = value
                    .trim()
                    .parse()
                    .map_err(|_| err(n, format!("n_points is not a number: {:?}", value.trim())))?;
                if v != N_POINTS {
                    return Err(err(n, format!("n_points is {v}, expected {N_POINTS}")));
                }
                declared = Some(v);
            }
            other => return Err(err(n, format!("unknown header key {other:?}"))),
        }
    }
    if declared.is_none() {
        return Err(err(1, "missing 'n_points' header".into()));
    }
    let mut shape = Shape::default();
    let mut count = 0;
    let mut closed = false;
    let mut last_line = 0;
    for (n, l) in lines.by_ref() {
        last_line = n;
        if l == "}" {
            closed = true;
            break;
        }
        if count == N_POINTS {
            return Err(err(n, format!("more than {N_POINTS} points before '}}'")));
        }
        let mut it = l.split_whitespace();
        let mut coord = |what: &str| -> Result<f32> {
            let tok = it
                .next()
                .ok_or_else(|| err(n, format!("point {count}: missing {what} coordinate")))?;
            let v: f32 = tok
                .parse()
                .map_err(|_| err(n, format!("point {count}: {what} is not a number: {tok:?}")))?;
            if !v.is_finite() || v.abs() > 1.0e6 {
                return Err(err(
                    n,
                    format!("point {count}: {what} = {tok} is not a usable coordinate"),
                ));
            }
            Ok(v)
        };
        let x = coord("x")?;
        let y = coord("y")?;
        if let Some(extra) = it.next() {
            return Err(err(
                n,
                format!("point {count}: unexpected third value {extra:?}"),
            ));
        }
        shape.0[count] = Vec2::new(x - 1.0, y - 1.0);
        count += 1;
    }
    if !closed {
        return Err(err(last_line.max(1), "missing closing '}'".into()));
    }
    if count != N_POINTS {
        return Err(err(
            last_line,
            format!("found {count} points, expected {N_POINTS}"),
        ));
    }
    if let Some((n, l)) = lines.next() {
        return Err(err(n, format!("unexpected text after '}}': {l:?}")));
    }
    Ok(shape)
}

/// The `.pts` text of a shape (written 1-based).
pub fn format_pts(shape: &Shape) -> String {
    let mut s = format!("version: 1\nn_points: {N_POINTS}\n{{\n");
    for p in shape.0.iter() {
        s.push_str(&format!("{:.3} {:.3}\n", p.x + 1.0, p.y + 1.0));
    }
    s.push_str("}\n");
    s
}

pub fn write_pts(path: &Path, shape: &Shape) -> Result<()> {
    std::fs::write(path, format_pts(shape)).map_err(|e| Error::io(path, e))
}

/// The mean of several shapes, point by point.
pub fn mean_shape(shapes: &[Shape]) -> Shape {
    let mut m = Shape::default();
    for s in shapes {
        for i in 0..N_POINTS {
            m.0[i] += s.0[i];
        }
    }
    let n = shapes.len().max(1) as f32;
    for p in m.0.iter_mut() {
        *p /= n;
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mirror_is_an_involution_and_every_point_is_on_one_contour() {
        for i in 0..N_POINTS {
            assert_eq!(MIRROR[MIRROR[i]], i);
        }
        let mut seen = [0; N_POINTS];
        for c in CONTOURS {
            for i in c.indices() {
                seen[i] += 1;
            }
        }
        assert!(seen.iter().all(|&n| n == 1));
    }
}
