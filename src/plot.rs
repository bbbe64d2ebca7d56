//! Small line plots written as PNG, with a built-in 5x7 bitmap font.
//!
//! The CLI draws three kinds of figure with it: cumulative error curves (NME in % on x,
//! fraction of faces on y, see [`Series::cumulative`]), singular-value spectra (`log_y`), and
//! per-frame RMS error curves for several k (the paper's figure 7: one [`Series`] per k, with a
//! legend). It depends on nothing but the `image` crate.
//!
//! ```no_run
//! use facetrace::plot::{LinePlot, Series};
//! let mut plot = LinePlot::new("Cumulative error", "NME (%)", "fraction of faces");
//! plot.series.push(Series::cumulative("ASM", &[2.5, 4.0, 6.1, 9.3]));
//! plot.x_range = Some((0.0, 15.0));
//! plot.y_range = Some((0.0, 1.0));
//! plot.vlines.push((8.0, "8 %".into()));
//! plot.save_png(std::path::Path::new("ced.png"))?;
//! # Ok::<(), facetrace::Error>(())
//! ```
//!
//! Robustness: points with a non-finite coordinate (or `y <= 0` on a log axis) are skipped and
//! leave a gap in their line; a plot with no usable data, or an unusable explicit range, is
//! still a valid image of the requested size, with a short note in the plot area. Nothing here
//! panics on bad numbers.
//!
//! The text helpers ([`draw_text`], [`text_width`], [`text_size`]) are public so that other
//! modules can caption images (a landmark overlay, for instance).

use std::path::Path;

use image::{GenericImage, Rgb, RgbImage};

use crate::error::{Error, Result};

// ---------------------------------------------------------------------------------------------
// Bitmap font
// ---------------------------------------------------------------------------------------------

/// Width of one glyph in font pixels (before scaling).
pub const GLYPH_W: u32 = 5;
/// Height of one glyph in font pixels (before scaling).
pub const GLYPH_H: u32 = 7;
/// Horizontal distance from one character to the next, in font pixels.
const ADVANCE: u32 = GLYPH_W + 1;
/// Vertical distance from one text line to the next, in font pixels.
const LINE_ADVANCE: u32 = GLYPH_H + 3;
/// Rows below the baseline used by the descending letters g, p, q and y.
pub const DESCENT: u32 = 2;
const DESCENDERS: &str = "gpqy";
/// Largest scale factor the text helpers honour.
const MAX_SCALE: u32 = 64;

/// Printable ASCII (0x20..=0x7E), one glyph per entry: 7 bytes, top row first (most significant
/// byte), each row 5 bits with the leftmost pixel in bit 4. Lower-case letters are 5 rows high;
/// g, p, q and y are drawn [`DESCENT`] rows lower than the rest, so that their tails hang below
/// the baseline.
#[rustfmt::skip]
static GLYPHS: [u64; 95] = [
    0x00_00_00_00_00_00_00, // ' '
    0x04_04_04_04_04_00_04, // !
    0x0A_0A_0A_00_00_00_00, // "
    0x0A_0A_1F_0A_1F_0A_0A, // #
    0x04_0F_14_0E_05_1E_04, // $
    0x18_19_02_04_08_13_03, // %
    0x0C_12_14_08_15_12_0D, // &
    0x04_04_08_00_00_00_00, // "'"
    0x02_04_08_08_08_04_02, // (
    0x08_04_02_02_02_04_08, // )
    0x00_04_15_0E_15_04_00, // *
    0x00_04_04_1F_04_04_00, // +
    0x00_00_00_00_0C_04_08, // ,
    0x00_00_00_1F_00_00_00, // -
    0x00_00_00_00_00_0C_0C, // .
    0x00_01_02_04_08_10_00, // /
    0x0E_11_13_15_19_11_0E, // 0
    0x04_0C_04_04_04_04_0E, // 1
    0x0E_11_01_02_04_08_1F, // 2
    0x1F_02_04_02_01_11_0E, // 3
    0x02_06_0A_12_1F_02_02, // 4
    0x1F_10_1E_01_01_11_0E, // 5
    0x06_08_10_1E_11_11_0E, // 6
    0x1F_01_02_04_08_08_08, // 7
    0x0E_11_11_0E_11_11_0E, // 8
    0x0E_11_11_0F_01_02_0C, // 9
    0x00_0C_0C_00_0C_0C_00, // :
    0x00_0C_0C_00_0C_04_08, // ;
    0x02_04_08_10_08_04_02, // <
    0x00_00_1F_00_1F_00_00, // =
    0x08_04_02_01_02_04_08, // >
    0x0E_11_01_02_04_00_04, // ?
    0x0E_11_01_0D_15_15_0E, // @
    0x0E_11_11_1F_11_11_11, // A
    0x1E_11_11_1E_11_11_1E, // B
    0x0E_11_10_10_10_11_0E, // C
    0x1C_12_11_11_11_12_1C, // D
    0x1F_10_10_1E_10_10_1F, // E
    0x1F_10_10_1E_10_10_10, // F
    0x0E_11_10_17_11_11_0F, // G
    0x11_11_11_1F_11_11_11, // H
    0x0E_04_04_04_04_04_0E, // I
    0x07_02_02_02_02_12_0C, // J
    0x11_12_14_18_14_12_11, // K
    0x10_10_10_10_10_10_1F, // L
    0x11_1B_15_15_11_11_11, // M
    0x11_11_19_15_13_11_11, // N
    0x0E_11_11_11_11_11_0E, // O
    0x1E_11_11_1E_10_10_10, // P
    0x0E_11_11_11_15_12_0D, // Q
    0x1E_11_11_1E_14_12_11, // R
    0x0F_10_10_0E_01_01_1E, // S
    0x1F_04_04_04_04_04_04, // T
    0x11_11_11_11_11_11_0E, // U
    0x11_11_11_11_11_0A_04, // V
    0x11_11_11_15_15_15_0A, // W
    0x11_11_0A_04_0A_11_11, // X
    0x11_11_11_0A_04_04_04, // Y
    0x1F_01_02_04_08_10_1F, // Z
    0x0E_08_08_08_08_08_0E, // [
    0x00_10_08_04_02_01_00, // '\\'
    0x0E_02_02_02_02_02_0E, // ]
    0x04_0A_11_00_00_00_00, // ^
    0x00_00_00_00_00_00_1F, // _
    0x08_04_02_00_00_00_00, // `
    0x00_00_0E_01_0F_11_0F, // a
    0x10_10_16_19_11_11_1E, // b
    0x00_00_0E_10_10_11_0E, // c
    0x01_01_0D_13_11_11_0F, // d
    0x00_00_0E_11_1F_10_0E, // e
    0x06_09_08_1C_08_08_08, // f
    0x0F_11_11_11_0F_01_0E, // g
    0x10_10_16_19_11_11_11, // h
    0x04_00_0C_04_04_04_0E, // i
    0x02_00_06_02_02_12_0C, // j
    0x10_10_12_14_18_14_12, // k
    0x0C_04_04_04_04_04_0E, // l
    0x00_00_1A_15_15_11_11, // m
    0x00_00_16_19_11_11_11, // n
    0x00_00_0E_11_11_11_0E, // o
    0x1E_11_11_11_1E_10_10, // p
    0x0F_11_11_11_0F_01_01, // q
    0x00_00_16_19_10_10_10, // r
    0x00_00_0E_10_0E_01_1E, // s
    0x08_08_1C_08_08_09_06, // t
    0x00_00_11_11_11_13_0D, // u
    0x00_00_11_11_11_0A_04, // v
    0x00_00_11_11_15_15_0A, // w
    0x00_00_11_0A_04_0A_11, // x
    0x11_11_11_11_0F_01_0E, // y
    0x00_00_1F_02_04_08_1F, // z
    0x02_04_04_08_04_04_02, // {
    0x04_04_04_04_04_04_04, // |
    0x08_04_04_02_04_04_08, // }
    0x00_00_08_15_02_00_00, // ~
];

/// Drawn for characters without a glyph: a hollow box.
const MISSING_GLYPH: [u8; 7] = [0x1F, 0x11, 0x11, 0x11, 0x11, 0x11, 0x1F];

/// The 7 rows of the glyph for `c` (top first, leftmost pixel in bit 4), or `None` when the
/// font has no glyph for it (anything outside printable ASCII). Such characters are drawn as a
/// hollow box; other whitespace than `'\n'` is drawn as a space. The glyphs of g, p, q and y are
/// drawn [`DESCENT`] rows lower than the others.
pub fn glyph(c: char) -> Option<[u8; 7]> {
    let code = c as u32;
    if !(0x20..=0x7E).contains(&code) {
        return None;
    }
    let packed = GLYPHS[(code - 0x20) as usize];
    let mut rows = [0u8; 7];
    for (r, row) in rows.iter_mut().enumerate() {
        *row = ((packed >> (8 * (6 - r))) & 0x1F) as u8;
    }
    Some(rows)
}

fn glyph_or_box(c: char) -> [u8; 7] {
    if c.is_whitespace() {
        return [0; 7];
    }
    glyph(c).unwrap_or(MISSING_GLYPH)
}

/// Width and height in pixels of `text` drawn at integer `scale` (0 counts as 1). Lines are
/// split at `'\n'`; the width is that of the longest line. The height includes the descent
/// of the last line (one line is `(GLYPH_H + DESCENT) * scale` high; capitals and digits fill
/// its top `GLYPH_H * scale` rows). Empty text is 0 wide and one line high.
pub fn text_size(text: &str, scale: u32) -> (u32, u32) {
    let s = u64::from(scale.clamp(1, MAX_SCALE));
    let mut lines = 0u64;
    let mut widest = 0u64;
    for line in text.split('\n') {
        lines += 1;
        widest = widest.max(line.chars().count() as u64);
    }
    let w = if widest == 0 {
        0
    } else {
        (widest * u64::from(ADVANCE) - 1) * s
    };
    let h = (lines * u64::from(LINE_ADVANCE) - u64::from(LINE_ADVANCE - GLYPH_H - DESCENT)) * s;
    (
        w.min(u64::from(u32::MAX)) as u32,
        h.min(u64::from(u32::MAX)) as u32,
    )
}

/// Width in pixels of `text` drawn at integer `scale` (see [`text_size`]).
pub fn text_width(text: &str, scale: u32) -> u32 {
    text_size(text, scale).0
}

/// Calls `f(dx, dy)` for every inked pixel of `text` at `scale`, relative to the top-left
/// corner of its box.
fn for_each_ink(text: &str, scale: u32, mut f: impl FnMut(i64, i64)) {
    let s = i64::from(scale.clamp(1, MAX_SCALE));
    for (line_no, line) in text.split('\n').enumerate() {
        let top = line_no as i64 * i64::from(LINE_ADVANCE) * s;
        for (i, c) in line.chars().enumerate() {
            let left = i as i64 * i64::from(ADVANCE) * s;
            let drop = if DESCENDERS.contains(c) {
                i64::from(DESCENT) * s
            } else {
                0
            };
            for (r, bits) in glyph_or_box(c).iter().enumerate() {
                for col in 0..GLYPH_W {
                    if (bits >> (GLYPH_W - 1 - col)) & 1 == 0 {
                        continue;
                    }
                    let x = left + i64::from(col) * s;
                    let y = top + drop + r as i64 * s;
                    for dy in 0..s {
                        for dx in 0..s {
                            f(x + dx, y + dy);
                        }
                    }
                }
            }
        }
    }
}

/// Draws `text` with the top-left corner of its box at (`x`, `y`), each font pixel a
/// `scale`x`scale` square of `color`. Pixels falling outside the image are dropped, so the
/// text may start off-image. Multi-line text is split at `'\n'`.
pub fn draw_text<I: GenericImage>(
    img: &mut I,
    x: i32,
    y: i32,
    text: &str,
    scale: u32,
    color: I::Pixel,
) {
    let (w, h) = img.dimensions();
    for_each_ink(text, scale, |dx, dy| {
        let px = i64::from(x) + dx;
        let py = i64::from(y) + dy;
        if px >= 0 && py >= 0 && px < i64::from(w) && py < i64::from(h) {
            img.put_pixel(px as u32, py as u32, color);
        }
    });
}

/// Draws `text` rotated a quarter turn anticlockwise (reading bottom to top), with the top-left
/// corner of its rotated box at (`x`, `y`). The box is `text_size(..).1` wide.
fn draw_text_up(img: &mut RgbImage, x: i64, y: i64, text: &str, scale: u32, color: Rgb<u8>) {
    let (tw, _) = text_size(text, scale);
    let (w, h) = img.dimensions();
    for_each_ink(text, scale, |dx, dy| {
        let px = x + dy;
        let py = y + i64::from(tw) - 1 - dx;
        if px >= 0 && py >= 0 && px < i64::from(w) && py < i64::from(h) {
            img.put_pixel(px as u32, py as u32, color);
        }
    });
}

// ---------------------------------------------------------------------------------------------
// Ticks
// ---------------------------------------------------------------------------------------------

/// The smallest step of the form {1, 2, 5}·10^k that is at least `raw`; `raw` must be finite and
/// positive (anything else gives 1).
pub fn nice_step(raw: f64) -> f64 {
    let (m, e) = nice_step_parts(raw);
    m * 10f64.powi(e)
}

/// [`nice_step`] as mantissa (1, 2 or 5) and decimal exponent.
fn nice_step_parts(raw: f64) -> (f64, i32) {
    if !(raw.is_finite() && raw > 0.0) {
        return (1.0, 0);
    }
    let e = raw.log10().floor() as i32;
    let base = 10f64.powi(e);
    for m in [1.0, 2.0, 5.0] {
        // A hair of slack so that, e.g., raw = 0.2 does not round up to 0.5.
        if m * base >= raw * (1.0 - 1e-9) {
            return (m, e);
        }
    }
    (1.0, e + 1)
}

/// Tick values for a linear axis over [`lo`, `hi`]: multiples of a 1-2-5 step, at most
/// `max_ticks` of them (at least 2 are asked for). Returns the step and the values, ascending.
/// An empty or non-finite range gives no ticks.
pub fn linear_ticks(lo: f64, hi: f64, max_ticks: usize) -> (f64, Vec<f64>) {
    let span = hi - lo;
    if !(lo.is_finite() && hi.is_finite() && span.is_finite() && span > 0.0) {
        return (1.0, Vec::new());
    }
    let intervals = max_ticks.max(2) - 1;
    let (m, e) = nice_step_parts(span / intervals as f64);
    let step = m * 10f64.powi(e);
    // k·m/10^-e rather than k·step, so that 3 x 0.2 comes out as 0.6.
    let value = |k: f64| {
        if e < 0 {
            k * m / 10f64.powi(-e)
        } else {
            k * m * 10f64.powi(e)
        }
    };
    let eps = 1e-9;
    let first = (lo / step - eps).ceil();
    let mut ticks = Vec::new();
    for i in 0..=max_ticks.max(2) + 1 {
        let v = value(first + i as f64);
        if v > hi + step * eps {
            break;
        }
        // Snap rounding noise around zero (and -0.0).
        let v = if v.abs() < step * 1e-6 { 0.0 } else { v };
        ticks.push(v);
    }
    (step, ticks)
}

/// A tick label for `v` on an axis whose ticks are `step` apart: as many decimals as the step
/// needs, scientific notation for very large or small magnitudes.
fn format_tick(v: f64, step: f64) -> String {
    if !v.is_finite() {
        return String::new();
    }
    if v.abs() < step.abs() * 1e-6 || v == 0.0 {
        return "0".to_string();
    }
    let step_exp = (step.abs().log10() + 1e-9).floor() as i32;
    let mag = (v.abs().log10() + 1e-9).floor() as i32;
    if !(-3..6).contains(&mag) {
        let digits = (mag - step_exp).clamp(0, 4) as usize;
        let mantissa = v / 10f64.powi(mag);
        return format!("{mantissa:.digits$}e{mag}");
    }
    let decimals = (-step_exp).max(0) as usize;
    format!("{v:.decimals$}")
}

/// Major (labelled) and minor tick positions along one axis, in data units.
#[derive(Debug, Clone, Default)]
struct Ticks {
    major: Vec<(f64, String)>,
    minor: Vec<f64>,
}

fn linear_tick_set(lo: f64, hi: f64, max_ticks: usize) -> Ticks {
    let (step, values) = linear_ticks(lo, hi, max_ticks);
    Ticks {
        major: values
            .into_iter()
            .map(|v| (v, format_tick(v, step)))
            .collect(),
        minor: Vec::new(),
    }
}

/// Ticks for a log axis over [`lo`, `hi`] (both > 0): decades, thinned to at most `max_ticks`;
/// over spans of 2.5 decades or less also 2·10^k and 5·10^k. Unlabelled minor ticks at the other
/// integer multiples when every decade is labelled.
fn log_tick_set(lo: f64, hi: f64, max_ticks: usize) -> Ticks {
    let (a, b) = (lo.log10(), hi.log10());
    if !(a.is_finite() && b.is_finite() && b > a) {
        return Ticks::default();
    }
    let in_range = |v: f64| v >= lo * (1.0 - 1e-9) && v <= hi * (1.0 + 1e-9);
    let k_lo = a.floor() as i32;
    let k_hi = b.ceil() as i32;
    let mut ticks = Ticks::default();
    if b - a <= 2.5 {
        for k in k_lo..=k_hi {
            let decade = 10f64.powi(k);
            for m in 1..=9 {
                let v = f64::from(m) * decade;
                if !in_range(v) {
                    continue;
                }
                if matches!(m, 1 | 2 | 5) {
                    ticks.major.push((v, format_tick(v, decade)));
                } else {
                    ticks.minor.push(v);
                }
            }
        }
        if ticks.major.len() < 2 {
            // Less than a decade with at most one 1-2-5 value in it: label it linearly.
            let mut linear = linear_tick_set(lo, hi, max_ticks);
            linear.minor = ticks.minor;
            linear
                .minor
                .retain(|&m| linear.major.iter().all(|t| t.0 != m));
            return linear;
        }
        return ticks;
    }
    let first = (a - 1e-9).ceil() as i32;
    let last = (b + 1e-9).floor() as i32;
    let count = (last - first + 1).max(1) as usize;
    let stride = count.div_ceil(max_ticks.max(2)).max(1) as i32;
    for k in first..=last {
        if (k - first) % stride == 0 {
            let v = 10f64.powi(k);
            ticks.major.push((v, format_tick(v, v)));
        }
    }
    if stride == 1 {
        for k in k_lo..=k_hi {
            for m in 2..=9 {
                let v = f64::from(m) * 10f64.powi(k);
                if in_range(v) {
                    ticks.minor.push(v);
                }
            }
        }
    }
    ticks
}

// ---------------------------------------------------------------------------------------------
// Plot description
// ---------------------------------------------------------------------------------------------

/// Series colours, used in order (series `i` gets `PALETTE[i % PALETTE.len()]`).
pub const PALETTE: [Rgb<u8>; 10] = [
    Rgb([31, 119, 180]),
    Rgb([230, 110, 20]),
    Rgb([40, 150, 60]),
    Rgb([200, 40, 40]),
    Rgb([140, 90, 180]),
    Rgb([120, 80, 60]),
    Rgb([220, 100, 180]),
    Rgb([100, 100, 100]),
    Rgb([170, 170, 30]),
    Rgb([20, 170, 190]),
];

/// The colour of series number `i`.
pub fn series_color(i: usize) -> Rgb<u8> {
    PALETTE[i % PALETTE.len()]
}

const BACKGROUND: Rgb<u8> = Rgb([255, 255, 255]);
const AXIS: Rgb<u8> = Rgb([60, 60, 60]);
const GRID: Rgb<u8> = Rgb([225, 225, 225]);
const GRID_MINOR: Rgb<u8> = Rgb([242, 242, 242]);
const TEXT: Rgb<u8> = Rgb([20, 20, 20]);
const MARKER: Rgb<u8> = Rgb([110, 110, 110]);
const NOTE: Rgb<u8> = Rgb([170, 40, 40]);
const LEGEND_BORDER: Rgb<u8> = Rgb([170, 170, 170]);
/// Legend row height and colour swatch length, in font pixels.
const LEGEND_ROW: u32 = GLYPH_H + DESCENT + 1;
const LEGEND_SWATCH: u32 = 5 * ADVANCE;

/// Largest width or height [`LinePlot::render`] produces.
pub const MAX_DIM: u32 = 8192;

/// One named polyline. Consecutive usable points are joined; an unusable point (non-finite,
/// or `y <= 0` on a log axis) breaks the line, and a point with no usable neighbour is drawn
/// as a dot.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Series {
    /// Legend text; series with an empty name are left out of the legend.
    pub name: String,
    /// (x, y) in data units, in drawing order.
    pub points: Vec<(f64, f64)>,
}

impl Series {
    pub fn new(name: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Series {
            name: name.into(),
            points,
        }
    }

    /// `ys[i]` plotted at x = i (a per-frame curve, frame index on x).
    pub fn from_ys(name: impl Into<String>, ys: &[f64]) -> Self {
        Series::new(
            name,
            ys.iter().enumerate().map(|(i, &y)| (i as f64, y)).collect(),
        )
    }

    /// The cumulative error distribution of `errors`: a staircase whose height at x is the
    /// fraction of all errors that are <= x. Non-finite errors count as failures: they are part
    /// of the total but never reached, so the curve then tops out below 1. No errors at all
    /// give an empty series.
    pub fn cumulative(name: impl Into<String>, errors: &[f64]) -> Self {
        let n = errors.len();
        let mut finite: Vec<f64> = errors.iter().copied().filter(|e| e.is_finite()).collect();
        finite.sort_by(f64::total_cmp);
        let mut points = Vec::with_capacity(2 * finite.len() + 1);
        if let Some(&first) = finite.first() {
            points.push((first.min(0.0), 0.0));
        }
        for (i, &e) in finite.iter().enumerate() {
            points.push((e, i as f64 / n as f64));
            points.push((e, (i + 1) as f64 / n as f64));
        }
        Series::new(name, points)
    }
}

/// A line plot: axes with 1-2-5 ticks and a light grid, optional log y axis, any number of
/// series in [`PALETTE`] colours, dashed vertical markers, a legend and a title.
#[derive(Debug, Clone, PartialEq)]
pub struct LinePlot {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    /// Logarithmic y axis (decades evenly spaced); points with y <= 0 are skipped.
    pub log_y: bool,
    /// Explicit x range (shown exactly); `None` fits the data (and markers), widened to ticks.
    pub x_range: Option<(f64, f64)>,
    /// Explicit y range (shown exactly); `None` fits the data within the x range.
    pub y_range: Option<(f64, f64)>,
    /// Dashed vertical marker lines at x, each with a label (may be empty), e.g. a cut-off.
    pub vlines: Vec<(f64, String)>,
    /// Image size in pixels, clamped to 1..=[`MAX_DIM`]. The text scale grows with the size
    /// (1 below 500 px in the smaller dimension, 2 from 500, ...).
    pub width: u32,
    pub height: u32,
}

impl Default for LinePlot {
    fn default() -> Self {
        LinePlot {
            title: String::new(),
            x_label: String::new(),
            y_label: String::new(),
            series: Vec::new(),
            log_y: false,
            x_range: None,
            y_range: None,
            vlines: Vec::new(),
            width: 800,
            height: 500,
        }
    }
}

/// A data-to-pixel mapping along one axis.
#[derive(Debug, Clone, Copy)]
struct Axis {
    lo: f64,
    hi: f64,
    log: bool,
    /// Pixel coordinates of `lo` and `hi`.
    p_lo: f64,
    p_hi: f64,
}

impl Axis {
    fn t(&self, v: f64) -> f64 {
        if self.log {
            v.log10()
        } else {
            v
        }
    }

    /// Pixel coordinate of data value `v` (may lie outside the plot area, or be non-finite).
    fn map(&self, v: f64) -> f64 {
        let (a, b) = (self.t(self.lo), self.t(self.hi));
        self.p_lo + (self.t(v) - a) / (b - a) * (self.p_hi - self.p_lo)
    }

    fn contains(&self, v: f64) -> bool {
        let slack = (self.hi - self.lo).abs() * 1e-9;
        v >= self.lo - slack && v <= self.hi + slack
    }
}

/// Everything about the layout that drawing needs.
#[derive(Debug, Clone)]
struct Frame {
    scale: u32,
    /// Plot area in pixels, `x0..x1` by `y0..y1` (ends exclusive); the frame lies just outside.
    x0: u32,
    y0: u32,
    x1: u32,
    y1: u32,
    x: Axis,
    y: Axis,
    x_ticks: Ticks,
    y_ticks: Ticks,
    /// False when a range is unusable: axes are drawn, data is not.
    data_ok: bool,
    notes: Vec<String>,
}

impl Frame {
    fn pad(&self) -> u32 {
        4 * self.scale
    }
}

/// Checks an explicit range; `Err` says what is wrong with it.
fn check_range(r: (f64, f64), log: bool, axis: &str) -> std::result::Result<(f64, f64), String> {
    let (a, b) = r;
    if !(a.is_finite() && b.is_finite() && (b - a).is_finite()) {
        return Err(format!("invalid {axis} range"));
    }
    if a > b {
        return Err(format!("invalid {axis} range (min > max)"));
    }
    if log && a <= 0.0 {
        return Err(format!("log {axis} range must be > 0"));
    }
    let tiny = if log {
        b / a - 1.0 <= 1e-9
    } else {
        b - a <= 1e-12 * a.abs().max(b.abs())
    };
    if tiny {
        return Err(format!("degenerate {axis} range"));
    }
    Ok((a, b))
}

/// An automatic linear range around data spanning [`a`, `b`], widened to multiples of a nice
/// step.
fn auto_linear(a: f64, b: f64) -> (f64, f64) {
    let (mut lo, mut hi) = (a, b);
    if hi - lo <= 1e-12 * lo.abs().max(hi.abs()) || !(hi - lo).is_finite() {
        let half = if lo == 0.0 { 1.0 } else { lo.abs() * 0.1 };
        lo -= half;
        hi += half;
    }
    for _ in 0..2 {
        let step = nice_step((hi - lo) / 6.0);
        let (l, h) = ((lo / step).floor() * step, (hi / step).ceil() * step);
        if l.is_finite() && h.is_finite() && h > l {
            lo = l;
            hi = h;
        }
    }
    (lo, hi)
}

/// An automatic log range around positive data spanning [`a`, `b`]: whole decades.
fn auto_log(a: f64, b: f64) -> (f64, f64) {
    let mut k_lo = (a.log10() + 1e-9).floor();
    let mut k_hi = (b.log10() - 1e-9).ceil();
    if k_hi <= k_lo {
        k_lo -= 1.0;
        k_hi = k_lo + 2.0;
    }
    let (lo, hi) = (10f64.powf(k_lo), 10f64.powf(k_hi));
    if lo > 0.0 && hi.is_finite() {
        (lo, hi)
    } else {
        (
            a.min(b / 10.0).max(f64::MIN_POSITIVE),
            b.max(a * 10.0).min(f64::MAX),
        )
    }
}

fn bounds(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    values.fold(None, |acc, v| match acc {
        None => Some((v, v)),
        Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
    })
}

impl LinePlot {
    /// An empty 800x500 plot with the given title and axis labels.
    pub fn new(
        title: impl Into<String>,
        x_label: impl Into<String>,
        y_label: impl Into<String>,
    ) -> Self {
        LinePlot {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            ..LinePlot::default()
        }
    }

    fn usable(&self, (x, y): (f64, f64)) -> bool {
        x.is_finite() && y.is_finite() && (!self.log_y || y > 0.0)
    }

    fn usable_points(&self) -> impl Iterator<Item = (f64, f64)> + '_ {
        self.series
            .iter()
            .flat_map(|s| s.points.iter().copied())
            .filter(|&p| self.usable(p))
    }

    /// Resolves both ranges; on failure a fallback range and a note. An automatic y range is
    /// raised so that the data stays in the lower `1 - headroom` of the plot (room for the
    /// legend).
    fn ranges(&self, headroom: f64) -> ((f64, f64), (f64, f64), bool, Vec<String>) {
        let mut notes = Vec::new();
        let mut ok = true;
        let have_data = self.usable_points().next().is_some();
        if !have_data {
            notes.push("no data".to_string());
            ok = false;
        }
        let markers = self.vlines.iter().map(|v| v.0).filter(|x| x.is_finite());
        let x = match self.x_range {
            Some(r) => check_range(r, false, "x"),
            None => match bounds(self.usable_points().map(|p| p.0).chain(markers)) {
                Some((a, b)) => Ok(auto_linear(a, b)),
                None => Err(String::new()),
            },
        };
        let x = x.unwrap_or_else(|msg| {
            if !msg.is_empty() {
                notes.push(msg);
            }
            ok = false;
            (0.0, 1.0)
        });
        let y = match self.y_range {
            Some(r) => check_range(r, self.log_y, "y"),
            None => {
                let in_x = |p: &(f64, f64)| self.x_range.is_none() || (p.0 >= x.0 && p.0 <= x.1);
                let keep = 1.0 - headroom.clamp(0.0, 0.5);
                match bounds(self.usable_points().filter(in_x).map(|p| p.1)) {
                    Some((a, b)) if self.log_y => {
                        let (lo, _) = auto_log(a, b);
                        let top = lo.log10() + (b.log10() - lo.log10()) / keep;
                        Ok(auto_log(a, 10f64.powf(top).clamp(b, f64::MAX)))
                    }
                    Some((a, b)) => {
                        let (lo, _) = auto_linear(a, b);
                        let top = lo + (b - lo) / keep;
                        Ok(auto_linear(a, if top.is_finite() { top.max(b) } else { b }))
                    }
                    None if have_data && ok => Err("no data in x range".to_string()),
                    None => Err(String::new()),
                }
            }
        };
        let y = y.unwrap_or_else(|msg| {
            if !msg.is_empty() {
                notes.push(msg);
            }
            ok = false;
            if self.log_y {
                (1.0, 10.0)
            } else {
                (0.0, 1.0)
            }
        });
        (x, y, ok, notes)
    }

    /// Lays the plot out on a `w` x `h` image (see [`LinePlot::ranges`] for `headroom`);
    /// `None` when the image is too small for axes.
    fn frame(&self, w: u32, h: u32, headroom: f64) -> Option<Frame> {
        let s = (w.min(h) / 250).clamp(1, 4);
        let th = GLYPH_H * s;
        let pad = 4 * s;
        let tick_len = 3 * s;
        let ((xlo, xhi), (ylo, yhi), data_ok, notes) = self.ranges(headroom);

        let top = if self.title.is_empty() {
            3 * pad
        } else {
            pad + text_size(&self.title, s).1 + 2 * pad
        };
        let x_label_h = if self.x_label.is_empty() {
            0
        } else {
            text_size(&self.x_label, s).1 + pad
        };
        let bottom = tick_len + pad + th + x_label_h + 2 * pad;
        let plot_h = h.checked_sub(top + bottom).filter(|&v| v >= 16)?;

        let max_y_ticks = (plot_h / (3 * th)).clamp(2, 11) as usize;
        let y_ticks = if self.log_y {
            log_tick_set(ylo, yhi, max_y_ticks)
        } else {
            linear_tick_set(ylo, yhi, max_y_ticks)
        };
        let y_tick_w = y_ticks
            .major
            .iter()
            .map(|t| text_width(&t.1, s))
            .max()
            .unwrap_or(0);
        let y_label_w = if self.y_label.is_empty() {
            0
        } else {
            text_size(&self.y_label, s).1 + 2 * pad
        };
        let left = pad + y_label_w + y_tick_w + pad + tick_len;
        let right = pad + 3 * ADVANCE * s;
        let plot_w = w.checked_sub(left + right).filter(|&v| v >= 16)?;

        // As many x ticks as fit without their labels touching.
        let mut max_x_ticks = (plot_w / (4 * ADVANCE * s)).clamp(2, 12) as usize;
        let x_ticks = loop {
            let ticks = linear_tick_set(xlo, xhi, max_x_ticks);
            let widest = ticks
                .major
                .iter()
                .map(|t| text_width(&t.1, s))
                .max()
                .unwrap_or(0);
            let spacing = match ticks.major.as_slice() {
                [a, b, ..] => (b.0 - a.0) / (xhi - xlo) * f64::from(plot_w),
                _ => f64::INFINITY,
            };
            if f64::from(widest + 2 * ADVANCE * s) <= spacing || max_x_ticks <= 2 {
                break ticks;
            }
            max_x_ticks -= 1;
        };

        let (x0, y0) = (left, top);
        let (x1, y1) = (left + plot_w, top + plot_h);
        Some(Frame {
            scale: s,
            x0,
            y0,
            x1,
            y1,
            x: Axis {
                lo: xlo,
                hi: xhi,
                log: false,
                p_lo: f64::from(x0),
                p_hi: f64::from(x1 - 1),
            },
            y: Axis {
                lo: ylo,
                hi: yhi,
                log: self.log_y,
                p_lo: f64::from(y1 - 1),
                p_hi: f64::from(y0),
            },
            x_ticks,
            y_ticks,
            data_ok,
            notes,
        })
    }

    /// Draws the plot. Never panics; see the module docs for what happens to bad data.
    ///
    /// The legend goes in the corner of the plot area where it hides the fewest line pixels;
    /// when every corner hides some and the y range is automatic, the range is raised to make
    /// room for it at the top.
    pub fn render(&self) -> RgbImage {
        self.render_parts().0
    }

    /// [`LinePlot::render`], also returning the layout used (for tests).
    fn render_parts(&self) -> (RgbImage, Option<Frame>) {
        let w = self.width.clamp(1, MAX_DIM);
        let h = self.height.clamp(1, MAX_DIM);
        let (img, frame, hidden) = self.render_with(w, h, 0.0);
        if let (Some(f), true) = (&frame, hidden > 0 && self.y_range.is_none()) {
            if let Some((_, box_h)) = self.legend_size(f.scale) {
                let room = f64::from(box_h + 3 * f.pad()) / f64::from(f.y1 - f.y0);
                let (img2, frame2, _) = self.render_with(w, h, room);
                return (img2, frame2);
            }
        }
        (img, frame)
    }

    /// One rendering pass; also returns how many line pixels the legend hides.
    fn render_with(&self, w: u32, h: u32, headroom: f64) -> (RgbImage, Option<Frame>, usize) {
        let mut img = RgbImage::from_pixel(w, h, BACKGROUND);
        let Some(f) = self.frame(w, h, headroom) else {
            return (img, None, 0);
        };
        draw_grid(&mut img, &f);
        if f.data_ok {
            for (x, _) in &self.vlines {
                if x.is_finite() && f.x.contains(*x) {
                    draw_dashed_vline(&mut img, &f, f.x.map(*x));
                }
            }
        }
        let ink = if f.data_ok {
            self.draw_series(&mut img, &f)
        } else {
            Vec::new()
        };
        draw_axes(&mut img, &f);
        let mut hidden = 0;
        if f.data_ok {
            self.draw_vline_labels(&mut img, &f);
            hidden = self.draw_legend(&mut img, &f, &ink);
        }
        self.draw_labels(&mut img, &f);
        if !f.notes.is_empty() {
            draw_note(&mut img, &f, &f.notes.join("; "));
        }
        (img, Some(f), hidden)
    }

    /// Renders and writes the plot as PNG to `path`.
    pub fn save_png(&self, path: &Path) -> Result<()> {
        self.render()
            .save_with_format(path, image::ImageFormat::Png)
            .map_err(|e| match e {
                image::ImageError::IoError(source) => Error::io(path, source),
                other => Error::Image {
                    path: path.to_path_buf(),
                    msg: other.to_string(),
                },
            })
    }

    /// Draws every series; returns the plot-area mask of pixels covered by some line (row-major,
    /// plot width by plot height), for placing the legend.
    fn draw_series(&self, img: &mut RgbImage, f: &Frame) -> Vec<bool> {
        let cw = (f.x1 - f.x0) as usize;
        let ch = (f.y1 - f.y0) as usize;
        let mut ink = vec![false; cw * ch];
        let mut cov = vec![0f32; cw * ch];
        let width = if f.scale >= 2 { 2.0 } else { 1.5 };
        let (ox, oy) = (f64::from(f.x0), f64::from(f.y0));
        for (i, series) in self.series.iter().enumerate() {
            cov.fill(0.0);
            let mut canvas = Coverage {
                cov: &mut cov,
                w: cw,
                h: ch,
            };
            let mut prev: Option<(f64, f64)> = None;
            let mut run = 0usize;
            for &p in &series.points {
                let q = Some(p)
                    .filter(|&p| self.usable(p))
                    .map(|(x, y)| (f.x.map(x) - ox, f.y.map(y) - oy))
                    .filter(|q| q.0.is_finite() && q.1.is_finite());
                match (prev, q) {
                    (Some(a), Some(b)) => {
                        canvas.segment(a, b, width);
                        run += 1;
                    }
                    (None, Some(_)) => run = 1,
                    (Some(a), None) if run == 1 => canvas.segment(a, a, width * 1.5),
                    _ => {}
                }
                prev = q;
            }
            if let (Some(a), 1) = (prev, run) {
                canvas.segment(a, a, width * 1.5);
            }
            let color = series_color(i);
            for (idx, &c) in cov.iter().enumerate() {
                if c > 0.0 {
                    let (x, y) = ((idx % cw) as u32 + f.x0, (idx / cw) as u32 + f.y0);
                    blend(img, x, y, color, c);
                    if c > 0.25 {
                        ink[idx] = true;
                    }
                }
            }
        }
        ink
    }

    fn draw_vline_labels(&self, img: &mut RgbImage, f: &Frame) {
        let s = f.scale;
        let pad = f.pad();
        let mut row = 0;
        for (x, label) in &self.vlines {
            if label.is_empty() || !x.is_finite() || !f.x.contains(*x) {
                continue;
            }
            let col = f.x.map(*x).round() as i64;
            let (tw, th) = text_size(label, s);
            let mut tx = col + i64::from(pad);
            if tx + i64::from(tw) >= i64::from(f.x1) {
                tx = col - i64::from(pad) - i64::from(tw);
            }
            let ty = i64::from(f.y0 + pad) + row * i64::from(th + pad);
            fill_rect(
                img,
                tx - i64::from(s),
                ty - i64::from(s),
                tx + i64::from(tw + s),
                ty + i64::from(th + s),
                BACKGROUND,
            );
            draw_text(img, tx as i32, ty as i32, label, s, MARKER);
            row += 1;
        }
    }

    /// Legend lines: series index and text, for the named series.
    fn legend_entries(&self) -> Vec<(usize, String)> {
        self.series
            .iter()
            .enumerate()
            .filter(|(_, s)| !s.name.is_empty())
            .map(|(i, s)| {
                let empty = !s.points.iter().any(|&p| self.usable(p));
                let text = if empty {
                    format!("{} (no data)", s.name)
                } else {
                    s.name.clone()
                };
                (i, text)
            })
            .collect()
    }

    /// Width and height of the legend box at text scale `s`; `None` without named series.
    fn legend_size(&self, s: u32) -> Option<(u32, u32)> {
        let entries = self.legend_entries();
        if entries.is_empty() {
            return None;
        }
        let pad = 4 * s;
        let text_w = entries
            .iter()
            .map(|e| text_width(&e.1, s))
            .max()
            .unwrap_or(0);
        let box_w = pad + LEGEND_SWATCH * s + pad + text_w + pad;
        let rows = u32::try_from(entries.len()).unwrap_or(u32::MAX);
        let box_h = (2 * pad + rows.saturating_mul(LEGEND_ROW * s)).saturating_sub(s);
        Some((box_w, box_h))
    }

    /// Draws the legend in the corner of the plot area that hides the fewest line pixels
    /// (preferring top right, top left, bottom right, bottom left); returns how many it hides.
    fn draw_legend(&self, img: &mut RgbImage, f: &Frame, ink: &[bool]) -> usize {
        let s = f.scale;
        let Some((box_w, box_h)) = self.legend_size(s) else {
            return 0;
        };
        let entries = self.legend_entries();
        let pad = f.pad();
        let th = GLYPH_H * s;
        let row_h = LEGEND_ROW * s;
        let swatch = LEGEND_SWATCH * s;
        let (pw, ph) = (f.x1 - f.x0, f.y1 - f.y0);
        let inset = 2 * pad;
        if box_w.saturating_add(2 * inset) > pw || box_h.saturating_add(2 * inset) > ph {
            return 0;
        }
        let corners = [
            (pw - inset - box_w, inset),
            (inset, inset),
            (pw - inset - box_w, ph - inset - box_h),
            (inset, ph - inset - box_h),
        ];
        let hidden = |&(bx, by): &(u32, u32)| {
            let mut n = 0usize;
            for y in by..by + box_h {
                let row = y as usize * pw as usize;
                n += ink[row + bx as usize..row + (bx + box_w) as usize]
                    .iter()
                    .filter(|&&b| b)
                    .count();
            }
            n
        };
        let mut best = corners[0];
        let mut best_hidden = hidden(&best);
        for c in &corners[1..] {
            let n = hidden(c);
            if n < best_hidden {
                best = *c;
                best_hidden = n;
            }
        }
        let bx = i64::from(f.x0 + best.0);
        let by = i64::from(f.y0 + best.1);
        let (bw, bh) = (i64::from(box_w), i64::from(box_h));
        fill_rect(img, bx, by, bx + bw, by + bh, LEGEND_BORDER);
        fill_rect(img, bx + 1, by + 1, bx + bw - 1, by + bh - 1, BACKGROUND);
        let line_h = i64::from(s.min(2));
        for (row, (i, text)) in entries.iter().enumerate() {
            let ty = by + i64::from(pad) + row as i64 * i64::from(row_h);
            let sx = bx + i64::from(pad);
            let mid = ty + i64::from(th) / 2;
            fill_rect(
                img,
                sx,
                mid - line_h / 2,
                sx + i64::from(swatch),
                mid - line_h / 2 + line_h.max(1) + 1,
                series_color(*i),
            );
            let tx = sx + i64::from(swatch + pad);
            draw_text(img, tx as i32, ty as i32, text, s, TEXT);
        }
        best_hidden
    }

    fn draw_labels(&self, img: &mut RgbImage, f: &Frame) {
        let s = f.scale;
        let pad = f.pad();
        let th = GLYPH_H * s;
        let tick_len = 3 * s;
        let mid_x = i64::from(f.x0 + f.x1) / 2;
        let mid_y = i64::from(f.y0 + f.y1) / 2;
        for (v, label) in &f.x_ticks.major {
            let px = f.x.map(*v).round() as i64;
            let tw = i64::from(text_width(label, s));
            let ty = f.y1 + tick_len + pad;
            draw_text(img, (px - tw / 2) as i32, ty as i32, label, s, TEXT);
        }
        for (v, label) in &f.y_ticks.major {
            let py = f.y.map(*v).round() as i64;
            let tw = i64::from(text_width(label, s));
            let tx = i64::from(f.x0) - i64::from(tick_len + pad) - tw;
            let ty = py - i64::from(th) / 2;
            draw_text(img, tx as i32, ty as i32, label, s, TEXT);
        }
        if !self.title.is_empty() {
            let tw = i64::from(text_width(&self.title, s));
            let tx = (mid_x - tw / 2).max(0);
            // Bold: drawn twice, one pixel apart.
            for dx in [0, 1] {
                draw_text(img, tx as i32 + dx, pad as i32, &self.title, s, TEXT);
            }
        }
        if !self.x_label.is_empty() {
            let tw = i64::from(text_width(&self.x_label, s));
            let ty = f.y1 + tick_len + pad + th + 2 * pad;
            draw_text(
                img,
                (mid_x - tw / 2) as i32,
                ty as i32,
                &self.x_label,
                s,
                TEXT,
            );
        }
        if !self.y_label.is_empty() {
            let tw = i64::from(text_width(&self.y_label, s));
            draw_text_up(img, i64::from(pad), mid_y - tw / 2, &self.y_label, s, TEXT);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Raster helpers
// ---------------------------------------------------------------------------------------------

fn blend(img: &mut RgbImage, x: u32, y: u32, color: Rgb<u8>, alpha: f32) {
    let a = alpha.clamp(0.0, 1.0);
    let p = img.get_pixel_mut(x, y);
    for c in 0..3 {
        let v = f32::from(p.0[c]) * (1.0 - a) + f32::from(color.0[c]) * a;
        p.0[c] = v.round().clamp(0.0, 255.0) as u8;
    }
}

/// Fills `x0..x1` by `y0..y1` (ends exclusive), clipped to the image.
fn fill_rect(img: &mut RgbImage, x0: i64, y0: i64, x1: i64, y1: i64, color: Rgb<u8>) {
    let (w, h) = (i64::from(img.width()), i64::from(img.height()));
    for y in y0.max(0)..y1.min(h) {
        for x in x0.max(0)..x1.min(w) {
            img.put_pixel(x as u32, y as u32, color);
        }
    }
}

fn draw_grid(img: &mut RgbImage, f: &Frame) {
    let (x0, y0, x1, y1) = (
        i64::from(f.x0),
        i64::from(f.y0),
        i64::from(f.x1),
        i64::from(f.y1),
    );
    // A minor grid only where it stays sparse (up to ~4 decades).
    if f.y_ticks.minor.len() <= 32 {
        for &v in &f.y_ticks.minor {
            let py = f.y.map(v).round() as i64;
            fill_rect(img, x0, py, x1, py + 1, GRID_MINOR);
        }
    }
    for (v, _) in &f.x_ticks.major {
        let px = f.x.map(*v).round() as i64;
        fill_rect(img, px, y0, px + 1, y1, GRID);
    }
    for (v, _) in &f.y_ticks.major {
        let py = f.y.map(*v).round() as i64;
        fill_rect(img, x0, py, x1, py + 1, GRID);
    }
}

/// The frame around the plot area and the tick marks.
fn draw_axes(img: &mut RgbImage, f: &Frame) {
    let (x0, y0, x1, y1) = (
        i64::from(f.x0),
        i64::from(f.y0),
        i64::from(f.x1),
        i64::from(f.y1),
    );
    fill_rect(img, x0 - 1, y0 - 1, x1 + 1, y0, AXIS);
    fill_rect(img, x0 - 1, y1, x1 + 1, y1 + 1, AXIS);
    fill_rect(img, x0 - 1, y0 - 1, x0, y1 + 1, AXIS);
    fill_rect(img, x1, y0 - 1, x1 + 1, y1 + 1, AXIS);
    let tick = i64::from(3 * f.scale);
    for (v, _) in &f.x_ticks.major {
        let px = f.x.map(*v).round() as i64;
        fill_rect(img, px, y1 + 1, px + 1, y1 + 1 + tick, AXIS);
    }
    for (v, _) in &f.y_ticks.major {
        let py = f.y.map(*v).round() as i64;
        fill_rect(img, x0 - 1 - tick, py, x0 - 1, py + 1, AXIS);
    }
    for &v in &f.y_ticks.minor {
        let py = f.y.map(v).round() as i64;
        fill_rect(img, x0 - 1 - tick / 2, py, x0 - 1, py + 1, AXIS);
    }
}

fn draw_dashed_vline(img: &mut RgbImage, f: &Frame, px: f64) {
    let s = i64::from(f.scale);
    let col = px.round() as i64;
    let thick = s.min(2);
    let (on, period) = (6 * s, 10 * s);
    for y in i64::from(f.y0)..i64::from(f.y1) {
        if (y - i64::from(f.y0)) % period < on {
            fill_rect(
                img,
                col - thick / 2,
                y,
                col - thick / 2 + thick,
                y + 1,
                MARKER,
            );
        }
    }
}

fn draw_note(img: &mut RgbImage, f: &Frame, note: &str) {
    let s = f.scale;
    let (tw, th) = text_size(note, s);
    let tx = i64::from(f.x0 + f.x1) / 2 - i64::from(tw) / 2;
    let ty = i64::from(f.y0 + f.y1) / 2 - i64::from(th) / 2;
    let m = i64::from(2 * s);
    fill_rect(
        img,
        tx - m,
        ty - m,
        tx + i64::from(tw) + m,
        ty + i64::from(th) + m,
        BACKGROUND,
    );
    draw_text(img, tx as i32, ty as i32, note, s, NOTE);
}

/// Anti-aliased line coverage accumulated in a plot-area buffer (max per pixel, so that joins
/// are not drawn twice).
struct Coverage<'a> {
    cov: &'a mut [f32],
    w: usize,
    h: usize,
}

impl Coverage<'_> {
    /// A segment from `a` to `b` (buffer pixel coordinates, pixel centres on integers) of the
    /// given width; `a == b` gives a round dot of that diameter.
    fn segment(&mut self, a: (f64, f64), b: (f64, f64), width: f64) {
        let r = width / 2.0;
        let margin = r + 1.0;
        let (xmax, ymax) = (self.w as f64 - 1.0 + margin, self.h as f64 - 1.0 + margin);
        let Some((a, b)) = clip_segment(a, b, (-margin, -margin), (xmax, ymax)) else {
            return;
        };
        let bx0 = (a.0.min(b.0) - margin).floor().max(0.0) as usize;
        let by0 = (a.1.min(b.1) - margin).floor().max(0.0) as usize;
        let bx1 = ((a.0.max(b.0) + margin).ceil().max(0.0) as usize).min(self.w.saturating_sub(1));
        let by1 = ((a.1.max(b.1) + margin).ceil().max(0.0) as usize).min(self.h.saturating_sub(1));
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let len2 = dx * dx + dy * dy;
        for y in by0..=by1 {
            for x in bx0..=bx1 {
                let (px, py) = (x as f64 - a.0, y as f64 - a.1);
                let t = if len2 > 1e-12 {
                    ((px * dx + py * dy) / len2).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                let (ex, ey) = (px - t * dx, py - t * dy);
                let d = (ex * ex + ey * ey).sqrt();
                let c = (r + 0.5 - d).clamp(0.0, 1.0) as f32;
                let cell = &mut self.cov[y * self.w + x];
                if c > *cell {
                    *cell = c;
                }
            }
        }
    }
}

/// Liang-Barsky: the part of segment `a`-`b` inside the rectangle `lo`..`hi`, if any.
fn clip_segment(
    a: (f64, f64),
    b: (f64, f64),
    lo: (f64, f64),
    hi: (f64, f64),
) -> Option<((f64, f64), (f64, f64))> {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in [
        (-dx, a.0 - lo.0),
        (dx, hi.0 - a.0),
        (-dy, a.1 - lo.1),
        (dy, hi.1 - a.1),
    ] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let t = q / p;
            if p < 0.0 {
                t0 = t0.max(t);
            } else {
                t1 = t1.min(t);
            }
            if t0 > t1 {
                return None;
            }
        }
    }
    if !(t0.is_finite() && t1.is_finite()) {
        return None;
    }
    let at = |t: f64| (a.0 + t * dx, a.1 + t * dy);
    Some((at(t0), at(t1)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn is_series_color(p: &Rgb<u8>, i: usize) -> bool {
        let c = series_color(i);
        (0..3).all(|k| (i32::from(p.0[k]) - i32::from(c.0[k])).abs() <= 8)
    }

    fn unit_plot(points: Vec<(f64, f64)>) -> LinePlot {
        LinePlot {
            series: vec![Series::new("line", points)],
            x_range: Some((0.0, 1.0)),
            y_range: Some((0.0, 1.0)),
            ..LinePlot::new("t", "x", "y")
        }
    }

    #[test]
    fn every_printable_ascii_char_has_a_distinct_glyph() {
        let mut seen = std::collections::HashMap::new();
        for code in 0x20u8..=0x7E {
            let c = code as char;
            let g = glyph(c).unwrap_or_else(|| panic!("no glyph for {c:?}"));
            assert!(g.iter().all(|&row| row < 32), "{c:?} wider than 5");
            if c == ' ' {
                assert_eq!(g, [0; 7]);
                continue;
            }
            assert!(g.iter().any(|&row| row != 0), "{c:?} is blank");
            if let Some(other) = seen.insert(g, c) {
                panic!("{c:?} and {other:?} share a glyph");
            }
        }
        assert_eq!(glyph('\u{e9}'), None);
        assert_eq!(glyph('\n'), None);
    }

    #[test]
    fn glyphs_exist_for_label_characters() {
        let labels = "NME (%) fraction of faces RMS error (px) frame k = 5 1e-3 0.25 -1.5 +2 \
                      a:b/c_d [x] #1 <8 %> singular value index sigma_i! ? @ & * ; ' \" |";
        for c in labels.chars() {
            assert!(glyph(c).is_some(), "missing glyph for {c:?}");
        }
    }

    #[test]
    fn text_ink_stays_inside_text_size() {
        for (text, scale) in [("H(px) = 3.5 %", 2), ("two\nMlines_g", 1), ("%", 3)] {
            let mut img = RgbImage::from_pixel(200, 80, BACKGROUND);
            draw_text(&mut img, 3, 4, text, scale, Rgb([0, 0, 0]));
            let (w, h) = text_size(text, scale);
            let (mut min_x, mut min_y, mut max_x, mut max_y) = (u32::MAX, u32::MAX, 0, 0);
            for (x, y, p) in img.enumerate_pixels() {
                if p.0 == [0, 0, 0] {
                    (min_x, min_y) = (min_x.min(x), min_y.min(y));
                    (max_x, max_y) = (max_x.max(x), max_y.max(y));
                }
            }
            assert!(min_x >= 3 && min_y >= 4, "{text:?}");
            assert!(max_x < 3 + w && max_y < 4 + h, "{text:?}");
            // The box is tight on the left and right for these strings.
            assert_eq!(min_x, 3, "{text:?}");
            assert_eq!(max_x, 3 + w - 1, "{text:?}");
        }
        assert_eq!(text_width("", 2), 0);
        assert_eq!(text_width("ab", 1), 11);
        assert_eq!(text_size("a\nb", 1), (5, 19));
        // Descenders stay inside the box.
        let mut img = RgbImage::from_pixel(20, 20, BACKGROUND);
        draw_text(&mut img, 0, 0, "gy", 1, Rgb([0, 0, 0]));
        let bottom = (0..20)
            .rev()
            .find(|&y| (0..20).any(|x| img.get_pixel(x, y).0 == [0; 3]));
        assert_eq!(bottom, Some(text_size("gy", 1).1 - 1));
    }

    #[test]
    fn draw_text_clips_and_works_on_rgba() {
        let mut img = image::RgbaImage::new(10, 10);
        draw_text(
            &mut img,
            -7,
            -3,
            "Wide text far off",
            4,
            image::Rgba([1, 2, 3, 255]),
        );
        draw_text(
            &mut img,
            i32::MAX - 5,
            i32::MIN,
            "x",
            64,
            image::Rgba([1, 2, 3, 255]),
        );
        assert!(img.pixels().any(|p| p.0 == [1, 2, 3, 255]));
    }

    #[test]
    fn nice_steps_are_1_2_5() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        for _ in 0..2000 {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let u = (state >> 11) as f64 / (1u64 << 53) as f64;
            let lo = (u - 0.5) * 10f64.powi((state % 13) as i32 - 6);
            let span = 10f64.powf((state >> 20) as f64 % 1.0 * 12.0 - 6.0);
            let max_ticks = 2 + (state % 10) as usize;
            let (step, ticks) = linear_ticks(lo, lo + span, max_ticks);
            let mantissa = step / 10f64.powf(step.log10().floor());
            assert!(
                [1.0, 2.0, 5.0]
                    .iter()
                    .any(|m| (mantissa - m).abs() < 1e-6 || (mantissa - 10.0 * m).abs() < 1e-6),
                "step {step}"
            );
            assert!(
                ticks.len() <= max_ticks,
                "{lo} {span} {max_ticks}: {ticks:?}"
            );
            if max_ticks >= 6 {
                assert!(ticks.len() >= 2, "{lo} {span} {max_ticks}: {ticks:?}");
            }
            for t in &ticks {
                assert!(*t >= lo - span * 1e-6 && *t <= lo + span * (1.0 + 1e-6));
                let k = t / step;
                assert!(
                    (k - k.round()).abs() < 1e-6 + 1e-9 * k.abs(),
                    "{t} not a multiple of {step}"
                );
            }
        }
    }

    #[test]
    fn known_tick_sets() {
        assert_eq!(
            linear_ticks(0.0, 1.0, 6),
            (0.2, vec![0.0, 0.2, 0.4, 0.6, 0.8, 1.0])
        );
        assert_eq!(linear_ticks(0.0, 10.0, 11).1.len(), 11);
        assert_eq!(
            linear_ticks(0.0, 300.0, 7),
            (50.0, vec![0.0, 50.0, 100.0, 150.0, 200.0, 250.0, 300.0])
        );
        assert_eq!(
            linear_ticks(-1.0, 1.0, 5).1,
            vec![-1.0, -0.5, 0.0, 0.5, 1.0]
        );
        assert!(linear_ticks(1.0, 1.0, 5).1.is_empty());
        assert!(linear_ticks(f64::NAN, 1.0, 5).1.is_empty());
        let labels: Vec<String> = linear_tick_set(0.0, 0.3, 4)
            .major
            .into_iter()
            .map(|t| t.1)
            .collect();
        assert_eq!(labels, ["0", "0.1", "0.2", "0.3"]);
        assert_eq!(format_tick(2.5e-6, 5e-7), "2.5e-6");
        assert_eq!(format_tick(3e7, 1e7), "3e7");
        assert_eq!(format_tick(-1e-17, 0.1), "0");
        assert_eq!(format_tick(150.0, 50.0), "150");
        assert_eq!(format_tick(0.001, 0.001), "0.001");
    }

    #[test]
    fn log_axis_maps_decades_evenly() {
        let axis = Axis {
            lo: 1e-3,
            hi: 1e3,
            log: true,
            p_lo: 600.0,
            p_hi: 0.0,
        };
        let ys: Vec<f64> = (-3..=3).map(|k| axis.map(10f64.powi(k))).collect();
        assert!((ys[0] - 600.0).abs() < 1e-9 && ys[6].abs() < 1e-9);
        for w in ys.windows(2) {
            assert!((w[0] - w[1] - 100.0).abs() < 1e-9, "{ys:?}");
        }
        let ticks = log_tick_set(1e-3, 1e3, 10);
        let labels: Vec<&str> = ticks.major.iter().map(|t| t.1.as_str()).collect();
        assert_eq!(labels, ["0.001", "0.01", "0.1", "1", "10", "100", "1000"]);
        assert_eq!(ticks.minor.len(), 6 * 8);
        // Many decades are thinned; a short span gets 2 and 5 too.
        assert!(log_tick_set(1e-20, 1e20, 8).major.len() <= 8);
        let short: Vec<f64> = log_tick_set(1.0, 100.0, 8)
            .major
            .iter()
            .map(|t| t.0)
            .collect();
        assert_eq!(short, [1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0]);
        // Under a decade: linear labels.
        assert!(log_tick_set(2.5, 4.5, 6).major.len() >= 2);
    }

    #[test]
    fn log_plot_puts_decades_evenly_in_the_image() {
        let plot = LinePlot {
            series: vec![Series::from_ys(
                "sv",
                &[1000.0, 100.0, 10.0, 1.0, 0.0, -1.0],
            )],
            log_y: true,
            ..LinePlot::new("spectrum", "index", "sigma")
        };
        let f = plot.frame(800, 500, 0.0).unwrap();
        assert_eq!((f.y.lo, f.y.hi), (1.0, 1000.0));
        let px: Vec<f64> = [1.0, 10.0, 100.0, 1000.0]
            .iter()
            .map(|&v| f.y.map(v))
            .collect();
        assert!(((px[0] - px[1]) - (px[2] - px[3])).abs() < 1e-9);
        let (img, f) = plot.render_parts();
        let f = f.unwrap();
        // The point (1, 100) is drawn in the series colour.
        let (x, y) = (f.x.map(1.0).round() as u32, f.y.map(100.0).round() as u32);
        assert!(is_series_color(img.get_pixel(x, y), 0));
    }

    #[test]
    fn horizontal_line_lands_where_expected() {
        let plot = unit_plot(vec![(0.0, 0.5), (1.0, 0.5)]);
        let (img, f) = plot.render_parts();
        let f = f.unwrap();
        let y = f.y.map(0.5).round() as u32;
        for xv in [0.1, 0.37, 0.9] {
            let x = f.x.map(xv).round() as u32;
            assert!(is_series_color(img.get_pixel(x, y), 0), "at x={xv}");
            // Well above and below: no line.
            assert!(!is_series_color(img.get_pixel(x, y - 6), 0));
            assert!(!is_series_color(img.get_pixel(x, y + 6), 0));
        }
        // Outside the plot area (left margin) nothing of the series.
        assert!(!is_series_color(img.get_pixel(f.x0 - 3, y), 0));
    }

    #[test]
    fn diagonal_line_and_second_series_colour() {
        let mut plot = unit_plot(vec![(0.0, 0.0), (1.0, 1.0)]);
        plot.series
            .push(Series::new("flat", vec![(0.0, 0.2), (1.0, 0.2)]));
        let (img, f) = plot.render_parts();
        let f = f.unwrap();
        // Pixel centres exactly on the diagonal: pick x on the line and map both.
        let xv = 0.6;
        let (x, y) = (f.x.map(xv), f.y.map(xv));
        let (xi, yi) = (x.round() as u32, y.round() as u32);
        let p = img.get_pixel(xi, yi);
        assert!(p.0 != [255, 255, 255], "diagonal missing");
        assert!(
            is_series_color(img.get_pixel(xi, yi), 0) || is_series_color(p, 0) || p.0[2] > p.0[0]
        );
        let y2 = f.y.map(0.2).round() as u32;
        assert!(is_series_color(
            img.get_pixel(f.x.map(0.8).round() as u32, y2),
            1
        ));
    }

    #[test]
    fn non_finite_points_are_skipped() {
        let pts = vec![
            (0.0, 0.0),
            (f64::NAN, 0.5),
            (0.2, f64::INFINITY),
            (0.4, 0.4),
            (0.5, 0.5),
            (f64::NEG_INFINITY, 1.0),
            (1.0, 1.0),
        ];
        let plot = LinePlot {
            series: vec![Series::new("noisy", pts)],
            ..LinePlot::new("nan", "x", "y")
        };
        let f = plot.frame(800, 500, 0.0).unwrap();
        assert!(f.data_ok && f.notes.is_empty());
        assert_eq!((f.x.lo, f.x.hi), (0.0, 1.0));
        let (img, f) = plot.render_parts();
        let f = f.unwrap();
        // The finite run (0.4, 0.4)-(0.5, 0.5) is drawn.
        let (x, y) = (f.x.map(0.45).round() as u32, f.y.map(0.45).round() as u32);
        assert!(is_series_color(img.get_pixel(x, y), 0));
        // The gap between (0, 0) and (0.4, 0.4) is not bridged.
        let (x, y) = (f.x.map(0.2).round() as u32, f.y.map(0.2).round() as u32);
        assert!(!is_series_color(img.get_pixel(x, y), 0));
    }

    #[test]
    fn empty_and_degenerate_inputs_give_valid_images() {
        let cases = vec![
            LinePlot::new("empty", "x", "y"),
            LinePlot {
                series: vec![Series::new("nan", vec![(f64::NAN, f64::NAN)])],
                ..LinePlot::default()
            },
            LinePlot {
                x_range: Some((1.0, 1.0)),
                ..unit_plot(vec![(0.0, 0.0), (1.0, 1.0)])
            },
            LinePlot {
                y_range: Some((f64::NAN, 2.0)),
                ..unit_plot(vec![(0.0, 0.0), (1.0, 1.0)])
            },
            LinePlot {
                log_y: true,
                y_range: Some((0.0, 1.0)),
                ..unit_plot(vec![(0.0, 0.0), (1.0, 1.0)])
            },
            LinePlot {
                log_y: true,
                series: vec![Series::from_ys("neg", &[-1.0, 0.0])],
                ..LinePlot::default()
            },
            LinePlot {
                series: vec![Series::new("one", vec![(3.0, 3.0)])],
                ..LinePlot::default()
            },
            LinePlot {
                series: vec![Series::new("huge", vec![(-1e308, 1e308), (1e308, -1e308)])],
                ..LinePlot::default()
            },
            LinePlot {
                series: vec![Series::new(
                    "tiny",
                    vec![(1.0, 1.0), (1.0 + 1e-15, 1.0 + 1e-15)],
                )],
                ..LinePlot::default()
            },
            LinePlot {
                x_range: Some((2.0, 3.0)),
                ..unit_plot(vec![(0.0, 0.0), (1.0, 1.0)])
            },
            LinePlot {
                width: 0,
                height: 3,
                ..unit_plot(vec![(0.0, 0.0)])
            },
            LinePlot {
                width: 40,
                height: 30,
                ..unit_plot(vec![(0.0, 0.0)])
            },
        ];
        for plot in cases {
            let img = plot.render();
            assert_eq!(img.width(), plot.width.clamp(1, MAX_DIM));
            assert_eq!(img.height(), plot.height.clamp(1, MAX_DIM));
        }
        let f = LinePlot::new("e", "", "").frame(800, 500, 0.0).unwrap();
        assert!(!f.data_ok && f.notes == ["no data"]);
        let bad = LinePlot {
            x_range: Some((1.0, 1.0)),
            ..unit_plot(vec![(0.0, 0.0)])
        };
        assert_eq!(
            bad.frame(800, 500, 0.0).unwrap().notes,
            ["degenerate x range"]
        );
        // A note is drawn (in the note colour) for the empty plot.
        let img = LinePlot::new("e", "", "").render();
        assert!(img.pixels().any(|p| *p == NOTE));
    }

    #[test]
    fn single_point_is_a_dot_and_vline_is_drawn() {
        let mut plot = unit_plot(vec![(0.3, 0.7)]);
        plot.vlines.push((0.8, "8 %".into()));
        plot.vlines.push((f64::NAN, "bad".into()));
        let (img, f) = plot.render_parts();
        let f = f.unwrap();
        let (x, y) = (f.x.map(0.3).round() as u32, f.y.map(0.7).round() as u32);
        assert!(is_series_color(img.get_pixel(x, y), 0));
        let col = f.x.map(0.8).round() as u32;
        let marker_px = (f.y0..f.y1)
            .filter(|&y| *img.get_pixel(col, y) == MARKER)
            .count();
        assert!(marker_px > (f.y1 - f.y0) as usize / 3, "{marker_px}");
    }

    #[test]
    fn cumulative_curve_is_a_monotone_staircase() {
        let s = Series::cumulative("c", &[3.0, 1.0, f64::NAN, 2.0]);
        assert_eq!(s.points.first(), Some(&(0.0, 0.0)));
        assert_eq!(s.points.last(), Some(&(3.0, 0.75)));
        for w in s.points.windows(2) {
            assert!(w[1].0 >= w[0].0 && w[1].1 >= w[0].1);
        }
        assert!(Series::cumulative("none", &[]).points.is_empty());
        let ys = Series::from_ys("f", &[5.0, 6.0]);
        assert_eq!(ys.points, vec![(0.0, 5.0), (1.0, 6.0)]);
    }

    #[test]
    fn legend_avoids_the_data() {
        // A curve filling the top half: the legend must go to a bottom corner.
        let plot = LinePlot {
            series: vec![
                Series::new("a", vec![(0.0, 0.9), (1.0, 0.9)]),
                Series::new("b", vec![(0.0, 0.75), (1.0, 0.75)]),
                Series::new("c", vec![(0.0, 0.6), (1.0, 0.6)]),
            ],
            x_range: Some((0.0, 1.0)),
            y_range: Some((0.0, 1.0)),
            ..LinePlot::default()
        };
        let (img, f) = plot.render_parts();
        let f = f.unwrap();
        let border_rows = (f.y0..f.y1)
            .filter(|&y| {
                (f.x0..f.x1)
                    .filter(|&x| *img.get_pixel(x, y) == LEGEND_BORDER)
                    .count()
                    > 20
            })
            .collect::<Vec<_>>();
        assert!(!border_rows.is_empty());
        assert!(
            border_rows.iter().all(|&y| f64::from(y) > f.y.map(0.5)),
            "{border_rows:?}"
        );
    }

    #[test]
    fn crowded_auto_range_makes_room_for_the_legend() {
        // Lines everywhere: with an automatic y range the top gets raised above the data.
        let series: Vec<Series> = (0..4)
            .map(|i| {
                let ys: Vec<f64> = (0..100)
                    .map(|t| (f64::from(t) / 5.0 + f64::from(i)).sin())
                    .collect();
                Series::from_ys(format!("s{i}"), &ys)
            })
            .collect();
        let plot = LinePlot {
            series,
            ..LinePlot::default()
        };
        let (_, f) = plot.render_parts();
        let f = f.unwrap();
        assert!(f.y.hi > 1.0, "{:?}", (f.y.lo, f.y.hi));
        let (_, box_h) = plot.legend_size(f.scale).unwrap();
        let legend_bottom = f64::from(f.y0 + 2 * f.pad() + box_h);
        assert!(f.y.map(1.0) > legend_bottom);
    }

    #[test]
    fn save_png_round_trips_and_reports_io_errors() {
        let dir = std::env::temp_dir().join(format!("facetrace_plot_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("p.png");
        let plot = LinePlot {
            width: 320,
            height: 200,
            ..unit_plot(vec![(0.0, 0.0), (1.0, 1.0)])
        };
        plot.save_png(&path).unwrap();
        let back = image::open(&path).unwrap().to_rgb8();
        assert_eq!(back, plot.render());
        std::fs::remove_dir_all(&dir).unwrap();
        let err = plot.save_png(&dir.join("missing/p.png")).unwrap_err();
        assert!(matches!(err, Error::Io { .. }), "{err}");
    }

    /// Writes example figures for eyeballing:
    /// `cargo test --lib plot::tests::example_pngs -- --ignored`.
    #[test]
    #[ignore]
    fn example_pngs() {
        let dir = std::env::var_os("PLOT_EXAMPLE_DIR")
            .map(std::path::PathBuf::from)
            .unwrap_or_else(std::env::temp_dir);
        let mut rms = LinePlot::new("RMS error per frame", "frame", "RMS error (px)");
        for (i, k) in [3, 5, 8, 12].into_iter().enumerate() {
            let ys: Vec<f64> = (0..300)
                .map(|t| {
                    let t = t as f64;
                    let base = 6.0 / (1.0 + i as f64) + 0.6;
                    base + 0.8 * (t / 17.0 + i as f64).sin() + 0.3 * (t / 3.1).cos()
                })
                .collect();
            rms.series.push(Series::from_ys(format!("k = {k}"), &ys));
        }
        rms.save_png(&dir.join("plot_example.png")).unwrap();

        let mut ced = LinePlot::new(
            "Cumulative error distribution",
            "NME (%)",
            "fraction of faces",
        );
        let errs: Vec<f64> = (0..200)
            .map(|i| 1.5 + 10.0 * ((i as f64) / 200.0).powi(2))
            .collect();
        let errs2: Vec<f64> = errs.iter().map(|e| e * 1.3).collect();
        ced.series.push(Series::cumulative("ASM", &errs));
        ced.series.push(Series::cumulative("ASM + 3D", &errs2));
        ced.x_range = Some((0.0, 15.0));
        ced.y_range = Some((0.0, 1.0));
        ced.vlines.push((8.0, "8 %".into()));
        ced.save_png(&dir.join("plot_example_ced.png")).unwrap();

        let mut sv = LinePlot::new("Singular values of W", "index", "singular value");
        sv.log_y = true;
        let vals: Vec<f64> = (0..40)
            .map(|i| 1e3 * (-(i as f64) / 4.0).exp() + 1e-2)
            .collect();
        sv.series.push(Series::new(
            "",
            vals.iter()
                .enumerate()
                .map(|(i, &v)| (i as f64 + 1.0, v))
                .collect(),
        ));
        sv.vlines.push((9.0, "rank cut k = 9".into()));
        sv.save_png(&dir.join("plot_example_spectrum.png")).unwrap();

        let mut sheet = RgbImage::from_pixel(620, 120, BACKGROUND);
        let chars: String = (0x20u8..=0x7E).map(char::from).collect();
        for (row, chunk) in chars.as_bytes().chunks(48).enumerate() {
            let line = std::str::from_utf8(chunk).unwrap();
            draw_text(&mut sheet, 8, 8 + row as i32 * 40, line, 2, TEXT);
        }
        sheet.save(dir.join("plot_glyphs.png")).unwrap();
    }
}
