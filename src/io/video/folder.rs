//! A folder of PNG/JPEG frames, in natural name order (`f2.png` before `f10.png`), or one still.
//!
//! Every file's header is read when the folder opens, so a frame of another size is reported
//! up front, by name. A file that cannot be read is a damaged frame: reported when it is reached,
//! and the frames after it go on. Folders carry no timing: the frame rate is the caller's
//! (default 25).

use std::path::{Path, PathBuf};

use super::{
    check_dimensions, check_seek, damaged, natural_cmp, video_err, Backend, Frame, FrameSource,
    VideoInfo,
};
use crate::error::{Error, Result};

/// Frame rate assumed for image folders.
pub const DEFAULT_FPS: f64 = 25.0;

pub struct ImageFolderSource {
    info: VideoInfo,
    files: Vec<PathBuf>,
    pos: usize,
}

fn is_frame_file(p: &Path) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .map(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
        .unwrap_or(false)
}

impl ImageFolderSource {
    /// Opens every `.png`, `.jpg` and `.jpeg` file in `dir` (not recursing).
    pub fn open(dir: &Path, fps: f64) -> Result<ImageFolderSource> {
        let mut names: Vec<(String, PathBuf)> = Vec::new();
        for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
            let entry = entry.map_err(|e| Error::io(dir, e))?;
            let p = entry.path();
            if p.is_file() && is_frame_file(&p) {
                names.push((entry.file_name().to_string_lossy().into_owned(), p));
            }
        }
        if names.is_empty() {
            return Err(video_err(dir, "folder holds no .png or .jpg frames"));
        }
        names.sort_by(|a, b| natural_cmp(&a.0, &b.0));
        let files: Vec<PathBuf> = names.into_iter().map(|(_, p)| p).collect();
        Self::from_files(dir, files, fps, "image folder")
    }

    /// One PNG or JPEG as a one-frame video.
    pub fn open_single(file: &Path, fps: f64) -> Result<ImageFolderSource> {
        Self::from_files(file, vec![file.to_path_buf()], fps, "still image")
    }

    fn from_files(
        path: &Path,
        files: Vec<PathBuf>,
        fps: f64,
        container: &str,
    ) -> Result<ImageFolderSource> {
        if !(fps.is_finite() && fps > 0.0) {
            return Err(video_err(path, format!("frame rate {fps} is not positive")));
        }
        let mut size = None;
        let mut formats = Vec::new();
        let mut first_unreadable = None;
        for f in &files {
            // An unreadable frame is reported when it is reached; only a folder of nothing but
            // unreadable files (or an unreadable still) cannot open.
            let (format, dims) = match read_header(f) {
                Ok(h) => h,
                Err(e) => {
                    first_unreadable.get_or_insert(e);
                    continue;
                }
            };
            match size {
                None => size = Some((dims, f)),
                Some((s, first)) if s != dims => {
                    return Err(video_err(
                        f,
                        format!(
                            "frame is {}x{} but {} is {}x{}: all frames must have one size",
                            dims.0,
                            dims.1,
                            first.display(),
                            s.0,
                            s.1
                        ),
                    ))
                }
                Some(_) => {}
            }
            if let Some(fm) = format {
                let name = format!("{fm:?}").to_uppercase();
                if !formats.contains(&name) {
                    formats.push(name);
                }
            }
        }
        let Some(((w, h), _)) = size else {
            return Err(first_unreadable.expect("every file was unreadable"));
        };
        Ok(ImageFolderSource {
            info: VideoInfo {
                path: path.to_path_buf(),
                container: container.into(),
                codec: formats.join("+"),
                backend: Backend::Native,
                width: w,
                height: h,
                fps,
                frame_count: Some(files.len()),
            },
            files,
            pos: 0,
        })
    }

    fn decode(&self, index: usize) -> Result<image::RgbImage> {
        let f = &self.files[index];
        let img = image::ImageReader::open(f)
            .map_err(|e| Error::io(f, e))?
            .with_guessed_format()
            .map_err(|e| Error::io(f, e))?
            .decode()
            .map_err(|e| video_err(f, format!("not a readable image: {e}")))?;
        let rgb = img.into_rgb8();
        if rgb.dimensions() != (self.info.width, self.info.height) {
            return Err(video_err(
                f,
                format!(
                    "the frame is {}x{}, not {}x{} (the file changed?)",
                    rgb.width(),
                    rgb.height(),
                    self.info.width,
                    self.info.height
                ),
            ));
        }
        Ok(rgb)
    }

    /// The frame files in playback order.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }
}

impl FrameSource for ImageFolderSource {
    fn info(&self) -> &VideoInfo {
        &self.info
    }

    fn timestamp_s(&self, index: usize) -> Option<f64> {
        (index < self.files.len()).then(|| index as f64 / self.info.fps)
    }

    fn position(&self) -> usize {
        self.pos
    }

    fn next_frame(&mut self) -> Result<Option<Frame>> {
        let index = self.pos;
        if index >= self.files.len() {
            return Ok(None);
        }
        self.pos += 1;
        match self.decode(index) {
            Ok(rgb) => Ok(Some(Frame {
                index,
                timestamp_s: index as f64 / self.info.fps,
                rgb,
            })),
            // The message names the file; the frame is reported lost and the next one follows.
            Err(e) => Err(damaged(&self.files[index], index..index + 1, e.to_string())),
        }
    }

    fn seek(&mut self, index: usize) -> Result<()> {
        let n = self.files.len();
        check_seek(&self.info.path, index, n)?;
        self.pos = index;
        Ok(())
    }
}

/// A frame file's format and size, read from its header.
fn read_header(f: &Path) -> Result<(Option<image::ImageFormat>, (u32, u32))> {
    let reader = image::ImageReader::open(f)
        .map_err(|e| Error::io(f, e))?
        .with_guessed_format()
        .map_err(|e| Error::io(f, e))?;
    let format = reader.format();
    let dims = reader
        .into_dimensions()
        .map_err(|e| video_err(f, format!("not a readable image: {e}")))?;
    check_dimensions(f, dims.0, dims.1)?;
    Ok((format, dims))
}
