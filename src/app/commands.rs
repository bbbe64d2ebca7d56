//! User actions: panels push them while drawing, the app applies them all at the end of the
//! frame, so no panel changes state another panel has already drawn.

use super::export::Export;
use super::worker::Input;
use std::path::PathBuf;

#[derive(Clone, Debug, PartialEq)]
pub enum Command {
    TogglePlay,
    Pause,
    /// Move by this many frames (clamped to the tracked frames).
    Step(i64),
    Seek(usize),
    First,
    Last,
    /// Start tracking another clip; the current one stays until the new one has a frame.
    Open(Input),
    /// Ask for a file in a dialog (on a thread).
    OpenDialog,
    /// Re-track the current clip with a new pipeline k (the inspector refits the shown frame at
    /// once either way).
    Retrack,
    DismissErrors,
    /// Fit with this 3D model from now on (bases built in the teaching views), re-tracking the
    /// clip.
    UseModel(Box<crate::face3d::FaceModel3d>),
    /// Ask where to write an export, in a dialog (on a thread).
    Export(Export),
    /// Write an export to this path.
    ExportTo(Export, PathBuf),
}

/// The frame's queue of commands.
#[derive(Debug, Default)]
pub struct Commands(Vec<Command>);

impl Commands {
    pub fn push(&mut self, c: Command) {
        self.0.push(c);
    }

    pub fn take(&mut self) -> Vec<Command> {
        std::mem::take(&mut self.0)
    }
}
