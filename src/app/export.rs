//! What the app writes to disk: the track (the `track` command's CSV columns), the current 3D
//! face (OBJ + MTL + PNG texture, or PLY with colours) and a PNG of the current 3D view. The
//! writers are the core's; this only picks what to hand them.

use super::state::ClipCache;
use crate::error::{Error, Result};
use crate::mesh::{self, Mesh};
use crate::track_csv::{FitColumns, TrackWriter};
use std::path::Path;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Export {
    Track,
    Mesh,
    View,
}

impl Export {
    /// The file name a save dialog suggests, and the extensions it offers.
    pub fn suggestion(&self) -> (&'static str, &'static [&'static str]) {
        match self {
            Export::Track => ("track.csv", &["csv"]),
            Export::Mesh => ("face.obj", &["obj", "ply"]),
            Export::View => ("face-view.png", &["png"]),
        }
    }
}

/// Writes every tracked frame of `clip` as the `track --k` CSV. Returns the rows written.
pub fn write_track(clip: &ClipCache, path: &Path) -> Result<usize> {
    let file = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    let mut w = TrackWriter::new(std::io::BufWriter::new(file), Some(clip.k))
        .map_err(|e| Error::io(path, e))?;
    for e in &clip.frames {
        let r = &e.result;
        let fit = r.fit.as_ref().map(FitColumns::from);
        w.write(
            r.index,
            r.timestamp_s,
            r.track.shape.as_ref(),
            r.track.confidence,
            fit.as_ref(),
        )
        .map_err(|e| Error::io(path, e))?;
    }
    w.finish().map_err(|e| Error::io(path, e))?;
    Ok(clip.frames.len())
}

/// Writes `mesh` as OBJ (with its MTL and the frame as texture beside it) or, for a `.ply`
/// path, as PLY with per-vertex colours from the frame.
pub fn write_mesh(mesh: &Mesh, frame: &image::RgbImage, path: &Path) -> Result<()> {
    let ply = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("ply"));
    if ply {
        return mesh::write_ply(path, mesh, &mesh.sample_colors(frame));
    }
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let stem = path
        .file_stem()
        .map_or("face".into(), |s| s.to_string_lossy().into_owned());
    mesh::write_obj(dir, &stem, mesh, frame).map(|_| ())
}
