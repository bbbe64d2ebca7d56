//! PNG line charts for the evaluation commands (the cumulative error curve, the singular-value
//! spectrum, RMS against time for several k), drawn with `plotters` on a bitmap in DejaVu Sans
//! (shipped in `assets/fonts/`, see its licence there).
//!
//! ```no_run
//! use facetrace::pictures::chart::{LinePlot, Series};
//! let mut plot = LinePlot::new("Cumulative error", "NME (%)", "fraction of faces");
//! plot.series.push(Series::new("facetrace", vec![(0.0, 0.0), (3.0, 0.6), (8.0, 0.98)]));
//! plot.save_png(std::path::Path::new("ced.png")).unwrap();
//! ```

use crate::error::{Error, Result};
use image::RgbImage;
use plotters::coord::ranged1d::ValueFormatter;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use std::path::Path;

/// Largest width or height a chart is drawn at.
pub const MAX_DIM: u32 = 8192;

/// The font every chart's text is set in (registered once with plotters).
const FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");
const FAMILY: &str = "sans-serif";

/// Series colours, in order (then repeated).
const PALETTE: [RGBColor; 8] = [
    RGBColor(214, 39, 40),
    RGBColor(31, 119, 180),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

/// One named polyline. A point that cannot be drawn (non-finite, or `y <= 0` on a log axis)
/// breaks the line there.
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
}

/// A line chart: axes with a light grid, an optional log y axis, any number of series, dashed
/// vertical markers with labels, a legend and a title.
#[derive(Debug, Clone, PartialEq)]
pub struct LinePlot {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    /// Logarithmic y axis; points with y <= 0 are skipped.
    pub log_y: bool,
    /// Explicit x range; `None` fits the data and the markers.
    pub x_range: Option<(f64, f64)>,
    /// Explicit y range; `None` fits the data.
    pub y_range: Option<(f64, f64)>,
    /// Dashed vertical marker lines at x, each with a label (may be empty), e.g. a cut-off.
    pub vlines: Vec<(f64, String)>,
    /// Image size in pixels, clamped to 64..=[`MAX_DIM`].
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

/// The smallest and largest of `values`, None for none.
fn bounds(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    values.fold(None, |acc, v| match acc {
        None => Some((v, v)),
        Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
    })
}

/// `r` widened when it is empty or a point, so an axis can be drawn over it.
fn usable_range((lo, hi): (f64, f64), log: bool) -> (f64, f64) {
    if hi > lo {
        return (lo, hi);
    }
    match (log, lo) {
        (true, _) => (lo / 10.0, lo * 10.0),
        (false, 0.0) => (-1.0, 1.0),
        (false, _) => (lo - 0.1 * lo.abs(), lo + 0.1 * lo.abs()),
    }
}

fn chart_error(e: impl std::fmt::Display) -> Error {
    Error::Invalid(format!("drawing a chart: {e}"))
}

impl LinePlot {
    /// An empty 800 x 500 chart with the given title and axis labels.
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

    fn drawable(&self, (x, y): (f64, f64)) -> bool {
        x.is_finite() && y.is_finite() && (!self.log_y || y > 0.0)
    }

    /// The x and y ranges: explicit ones as given, else fitted to the data (y within the x
    /// range), with a little headroom above; a chart with no data gets 0..1.
    fn ranges(&self) -> Result<((f64, f64), (f64, f64))> {
        for (r, axis) in [(self.x_range, "x"), (self.y_range, "y")] {
            if let Some((a, b)) = r {
                if !(a.is_finite() && b.is_finite() && a < b)
                    || (axis == "y" && self.log_y && a <= 0.0)
                {
                    return Err(Error::Invalid(format!(
                        "chart {:?}: invalid {axis} range {a}..{b}",
                        self.title
                    )));
                }
            }
        }
        let points = || {
            self.series
                .iter()
                .flat_map(|s| s.points.iter().copied())
                .filter(|&p| self.drawable(p))
        };
        let x = self.x_range.unwrap_or_else(|| {
            let marks = self.vlines.iter().map(|v| v.0).filter(|v| v.is_finite());
            usable_range(
                bounds(points().map(|p| p.0).chain(marks)).unwrap_or((0.0, 1.0)),
                false,
            )
        });
        let y = self.y_range.unwrap_or_else(|| {
            let inside = points().filter(|p| p.0 >= x.0 && p.0 <= x.1).map(|p| p.1);
            let default = if self.log_y { (0.1, 1.0) } else { (0.0, 1.0) };
            let (lo, hi) = usable_range(bounds(inside).unwrap_or(default), self.log_y);
            if self.log_y {
                (lo, hi * 1.5)
            } else {
                (lo, hi + 0.05 * (hi - lo))
            }
        });
        Ok((x, y))
    }

    /// Draws the chart.
    pub fn render(&self) -> Result<RgbImage> {
        static REGISTER: std::sync::Once = std::sync::Once::new();
        REGISTER.call_once(|| {
            // The font is ours and valid: registration cannot fail on it.
            let _ = plotters::style::register_font(FAMILY, FontStyle::Normal, FONT);
        });
        let (w, h) = (
            self.width.clamp(64, MAX_DIM),
            self.height.clamp(64, MAX_DIM),
        );
        let (x, y) = self.ranges()?;
        let mut buf = vec![255u8; (w * h * 3) as usize];
        {
            let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
            root.fill(&WHITE).map_err(chart_error)?;
            let text = (h.min(w) / 40).clamp(12, 48);
            let mut builder = ChartBuilder::on(&root);
            builder
                .caption(&self.title, (FAMILY, text + 6))
                .margin(text / 2 + 4)
                .x_label_area_size(3 * text)
                .y_label_area_size(6 * text);
            if self.log_y {
                let mut chart = builder
                    .build_cartesian_2d(x.0..x.1, (y.0..y.1).log_scale())
                    .map_err(chart_error)?;
                self.draw(&mut chart, text, y)?;
            } else {
                let mut chart = builder
                    .build_cartesian_2d(x.0..x.1, y.0..y.1)
                    .map_err(chart_error)?;
                self.draw(&mut chart, text, y)?;
            }
            root.present().map_err(chart_error)?;
        }
        RgbImage::from_raw(w, h, buf).ok_or_else(|| chart_error("the bitmap has the wrong size"))
    }

    /// The mesh, the series (broken at points that cannot be drawn), the markers and the legend.
    fn draw<'a, Y>(
        &self,
        chart: &mut ChartContext<'a, BitMapBackend<'a>, Cartesian2d<RangedCoordf64, Y>>,
        text: u32,
        y: (f64, f64),
    ) -> Result<()>
    where
        Y: Ranged<ValueType = f64> + ValueFormatter<f64>,
    {
        chart
            .configure_mesh()
            .x_desc(&self.x_label)
            .y_desc(&self.y_label)
            .label_style((FAMILY, text))
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(chart_error)?;
        for (i, s) in self.series.iter().enumerate() {
            let colour = PALETTE[i % PALETTE.len()];
            let style = colour.stroke_width((text / 8).max(1) + 1);
            let mut named = !s.name.is_empty();
            for run in s.points.split(|&p| !self.drawable(p)) {
                if run.is_empty() {
                    continue;
                }
                let drawn = if run.len() == 1 {
                    chart.draw_series(std::iter::once(Circle::new(run[0], 2, colour.filled())))
                } else {
                    chart.draw_series(LineSeries::new(run.iter().copied(), style))
                }
                .map_err(chart_error)?;
                if std::mem::take(&mut named) {
                    drawn.label(&s.name).legend(move |(lx, ly)| {
                        PathElement::new(vec![(lx, ly), (lx + 20, ly)], style)
                    });
                }
            }
        }
        for (at, label) in &self.vlines {
            let grey = RGBColor(90, 90, 90);
            chart
                .draw_series(DashedLineSeries::new(
                    [(*at, y.0), (*at, y.1)],
                    6,
                    4,
                    grey.stroke_width(1),
                ))
                .map_err(chart_error)?;
            if !label.is_empty() {
                chart
                    .draw_series(std::iter::once(Text::new(
                        format!(" {label}"),
                        (*at, y.1),
                        (FAMILY, text).into_font().color(&grey),
                    )))
                    .map_err(chart_error)?;
            }
        }
        if self.series.iter().any(|s| !s.name.is_empty()) {
            chart
                .configure_series_labels()
                .label_font((FAMILY, text))
                .background_style(WHITE.mix(0.85))
                .border_style(RGBColor(180, 180, 180))
                .position(SeriesLabelPosition::UpperRight)
                .draw()
                .map_err(chart_error)?;
        }
        Ok(())
    }

    /// Draws the chart into a PNG file.
    pub fn save_png(&self, path: &Path) -> Result<()> {
        self.render()?.save(path).map_err(|e| Error::Image {
            path: path.to_path_buf(),
            msg: e.to_string(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Pixels of `img` in `colour`.
    fn count(img: &RgbImage, colour: RGBColor) -> usize {
        img.pixels()
            .filter(|p| p.0 == [colour.0, colour.1, colour.2])
            .count()
    }

    #[test]
    fn draws_each_series_in_its_colour_at_the_size_asked() {
        let mut plot = LinePlot::new("t", "x", "y");
        plot.width = 640;
        plot.height = 400;
        plot.series
            .push(Series::new("a", vec![(0.0, 0.0), (1.0, 1.0)]));
        plot.series
            .push(Series::new("b", vec![(0.0, 1.0), (1.0, 0.0)]));
        let img = plot.render().unwrap();
        assert_eq!(img.dimensions(), (640, 400));
        assert!(count(&img, PALETTE[0]) > 200);
        assert!(count(&img, PALETTE[1]) > 200);
    }

    #[test]
    fn a_log_axis_skips_what_it_cannot_draw_and_nan_breaks_a_line() {
        let mut plot = LinePlot::new("spectrum", "index", "sigma");
        plot.log_y = true;
        plot.series.push(Series::new(
            "s",
            vec![
                (0.0, 100.0),
                (1.0, 10.0),
                (2.0, 0.0),
                (3.0, f64::NAN),
                (4.0, 0.01),
            ],
        ));
        plot.vlines.push((2.5, "cut".into()));
        let img = plot.render().unwrap();
        assert!(count(&img, PALETTE[0]) > 20);
    }

    #[test]
    fn no_data_draws_axes_and_a_bad_range_is_an_error() {
        let img = LinePlot::new("empty", "x", "y").render().unwrap();
        assert_eq!(img.dimensions(), (800, 500));
        let bad = LinePlot {
            x_range: Some((1.0, 1.0)),
            ..LinePlot::new("bad", "x", "y")
        };
        assert!(bad.render().is_err());
        let log = LinePlot {
            log_y: true,
            y_range: Some((0.0, 1.0)),
            ..LinePlot::new("bad", "x", "y")
        };
        assert!(log.render().is_err());
    }
}
