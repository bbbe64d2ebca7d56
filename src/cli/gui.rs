//! `gui [VIDEO]` (and `facetrace` / `facetrace VIDEO`): the desktop app; without a display, a
//! notice and the headless demo instead.

use clap::Parser;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// The video to open (default: the embedded demo clip).
    pub video: Option<PathBuf>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    if !facetrace::app::display_available() {
        if let Some(v) = &a.video {
            anyhow::bail!(
                "no display (neither DISPLAY nor WAYLAND_DISPLAY is set): the desktop app cannot \
                 open {}; headless, `facetrace track {} --k 10 --out track.csv` tracks and fits it",
                v.display(),
                v.display()
            );
        }
        eprintln!(
            "facetrace: no display (neither DISPLAY nor WAYLAND_DISPLAY is set), so the desktop \
             app cannot open; running the headless demo instead (`facetrace demo`; \
             `facetrace --help` lists every command)"
        );
        let demo = super::Cli::parse_from(["facetrace", "demo"])
            .command
            .expect("`demo` parses as a command");
        return super::run(super::Cli {
            command: Some(demo),
            video: None,
        });
    }
    facetrace::app::run(facetrace::app::AppOptions {
        video: a.video,
        ..Default::default()
    })
}
