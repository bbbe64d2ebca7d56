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
    /// Stop tracking the clip (what was tracked stays); for a live camera, stop the camera.
    StopTracking,
    /// Show the "Open camera…" window (it lists the cameras on a thread).
    OpenCameraDialog,
    /// Ask where to record the live camera, in a dialog.
    RecordDialog,
    /// Record the live camera to this MP4 (its track CSV beside it).
    Record(PathBuf),
    StopRecording,
    /// Show the newest frame of the live camera again.
    FollowLive,
    DismissErrors,
    /// Fit every frame with this model and the settings' k (at once when it was fitted so
    /// before; else built and refitted in the background).
    UseModel(crate::app::clip::ModelSource),
    /// Refit every frame with the model in use and the settings' k.
    Refit,
    /// Ask for a 3D model file in a dialog.
    ModelDialog,
    /// Fit every frame with these bases (built in the teaching views).
    UseBases(
        crate::app::clip::ModelSource,
        Box<crate::face3d::FaceModel3d>,
    ),
    /// Stop the build or refit running.
    CancelModelWork,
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
