//! A one-line progress bar on stderr, redrawn at most ten times a second.

use std::io::{IsTerminal, Write};
use std::time::{Duration, Instant};

pub struct ProgressBar {
    label: String,
    start: Instant,
    last: Option<Instant>,
}

impl ProgressBar {
    pub fn new(label: &str) -> ProgressBar {
        ProgressBar {
            label: label.to_string(),
            start: Instant::now(),
            last: None,
        }
    }

    /// Reports `done` of `total` (total 0 when unknown).
    pub fn update(&mut self, done: usize, total: usize) {
        let now = Instant::now();
        let finished = total > 0 && done >= total;
        // Redrawing a line only makes sense on a terminal; a log gets the final line alone.
        if !finished && !std::io::stderr().is_terminal() {
            return;
        }
        if !finished
            && self
                .last
                .is_some_and(|t| now - t < Duration::from_millis(100))
        {
            return;
        }
        self.last = Some(now);
        let secs = (now - self.start).as_secs_f64();
        let rate = done as f64 / secs.max(1e-9);
        let line = if total > 0 {
            let frac = done as f64 / total as f64;
            let filled = (frac * 30.0).round() as usize;
            format!(
                "{} [{}{}] {done}/{total} {:.0}/s",
                self.label,
                "#".repeat(filled),
                " ".repeat(30 - filled.min(30)),
                rate
            )
        } else {
            format!("{} {done} {:.0}/s", self.label, rate)
        };
        let mut err = std::io::stderr();
        let _ = write!(err, "\r{line}");
        if finished {
            let _ = writeln!(err);
        }
        let _ = err.flush();
    }
}
