//! One error type for the whole core: every variant names the input it is about and what was wrong.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The I/O error is in the message, not chained as a source, so that a printer walking
    /// the chain (`{:#}`) says it once.
    #[error("{path}: {err}")]
    Io { path: PathBuf, err: std::io::Error },
    #[error("{path}:{line}: {msg}")]
    Pts {
        path: PathBuf,
        line: usize,
        msg: String,
    },
    #[error("{path}: not a valid {kind} file: {msg}")]
    Model {
        path: PathBuf,
        kind: &'static str,
        msg: String,
    },
    #[error("{path}: {msg}")]
    Image { path: PathBuf, msg: String },
    #[error("{path}: {msg}")]
    Video { path: PathBuf, msg: String },
    /// Frames of a video that could not be decoded; the stream goes on after them (see
    /// `video::FrameSource::next_frame`).
    #[error("{path}: {damage}")]
    Damaged {
        path: PathBuf,
        damage: crate::io::video::Damage,
    },
    /// A camera that is missing, busy, refuses a mode or stopped delivering.
    #[error("camera {device}: {msg}")]
    Camera { device: String, msg: String },
    #[error("{path}:{line}: {msg}")]
    Csv {
        path: PathBuf,
        line: usize,
        msg: String,
    },
    /// Degenerate or non-finite numbers reaching an algorithm (all points equal, NaN, divergence).
    #[error("{stage}: {msg}")]
    Numeric { stage: &'static str, msg: String },
    /// A request that cannot be met with the given arguments (too few frames, k above m, ...).
    #[error("{0}")]
    Invalid(String),
    /// The caller asked a long computation to stop (see `bases::CancelFlag`).
    #[error("{0}: cancelled")]
    Cancelled(&'static str),
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            err: source,
        }
    }
}
