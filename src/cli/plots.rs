//! The PNG figures the evaluation commands write.

use facetrace::pictures::chart::{LinePlot, Series};
use std::path::Path;

/// Cumulative error curves (NME in % on x, fraction of faces on y) up to 8 %.
pub fn cumulative_error_png(path: &Path, curves: &[(String, Vec<f32>)]) -> anyhow::Result<()> {
    let series = curves
        .iter()
        .map(|(name, errors)| Series {
            name: name.clone(),
            points: facetrace::eval::metrics::cumulative_curve(errors, 0.10, 200)
                .into_iter()
                .map(|(x, y)| (100.0 * x, y))
                .collect(),
        })
        .collect();
    let plot = LinePlot {
        title: "Cumulative error distribution".into(),
        x_label: "NME (%)".into(),
        y_label: "fraction of faces".into(),
        series,
        x_range: Some((0.0, 10.0)),
        y_range: Some((0.0, 1.0)),
        vlines: vec![(8.0, "failure 8 %".into())],
        ..LinePlot::default()
    };
    plot.save_png(path)?;
    Ok(())
}
