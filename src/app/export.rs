//! What the app writes to disk: the track (the `track` command's CSV columns), the current 3D
//! face (OBJ + MTL + PNG texture, or PLY with colours: the texture the 3D view shows) and a
//! PNG of the current 3D view. The
//! writers are the core's; this only picks what to hand them.

use super::clip::Clip;
use crate::error::{Error, Result};
use crate::io::track_csv::{FitColumns, TrackWriter};
use crate::pictures::mesh::{self, Mesh};
use std::io::Write as _;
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

/// Writes every tracked frame of `clip` as the `track --k` CSV, with the fits in use and a
/// first comment line naming their 3D model. Returns the rows written.
pub fn write_track(clip: &Clip, path: &Path) -> Result<usize> {
    let file = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    let fits = clip.fit_set();
    let mut out = std::io::BufWriter::new(file);
    writeln!(
        out,
        "# 3D model: {} ({})",
        fits.label(),
        fits.model.provenance
    )
    .map_err(|e| Error::io(path, e))?;
    let mut w = TrackWriter::new(out, Some(fits.k)).map_err(|e| Error::io(path, e))?;
    for (f, o) in clip.frames.iter().zip(&fits.frames) {
        let fit = o.fit.as_ref().map(FitColumns::from);
        w.write(
            f.index,
            f.timestamp_s,
            f.track.shape.as_ref(),
            f.track.confidence,
            fit.as_ref(),
        )
        .map_err(|e| Error::io(path, e))?;
    }
    w.finish().map_err(|e| Error::io(path, e))?;
    Ok(clip.frames.len())
}

/// Writes `mesh` as OBJ (with its MTL and `texture`, the image its uvs point into, beside it)
/// or, for a `.ply` path, as PLY with per-vertex colours from it; `note` says which 3D model
/// it is.
pub fn write_mesh(mesh: &Mesh, texture: &image::RgbImage, path: &Path, note: &str) -> Result<()> {
    let ply = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("ply"));
    if ply {
        return mesh::write_ply(path, mesh, &mesh.sample_colors(texture), note);
    }
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let stem = path
        .file_stem()
        .map_or("face".into(), |s| s.to_string_lossy().into_owned());
    mesh::write_obj(dir, &stem, mesh, texture, note).map(|_| ())
}
