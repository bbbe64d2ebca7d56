//! The one face that `export-mesh` and `render` show: a video frame tracked and fitted, or a
//! still image (detect, ASM, fit), through the same pipeline as `track`.

use super::args::{AsmArgs, FitArgs};
use anyhow::{bail, Context};
use facetrace::camera::Camera;
use facetrace::face3d::FaceModel3d;
use facetrace::fit::FrameFit;
use facetrace::io::video::Frame;
use facetrace::landmarks::track::{Tracker, TrackerOptions};
use facetrace::pictures::texture::{
    self, ClipTexture, Dressed, TextureChoice, TextureImages, ATLAS_SIZE,
};
use facetrace::pipeline::{FrameResult, Pipeline};
use facetrace::shape::Shape;
use image::RgbImage;
use std::path::PathBuf;

#[derive(clap::Args, Clone)]
pub struct FaceInput {
    /// The video (MP4/H.264, GIF, Y4M, a folder of images; anything FFmpeg reads in an
    /// `ffmpeg` build). Give this or --image.
    #[arg(required_unless_present = "image", conflicts_with = "image")]
    pub video: Option<PathBuf>,
    /// A still image instead of a video: the face is detected, searched and fitted in it.
    #[arg(long)]
    pub image: Option<PathBuf>,
    /// The video frame to show (0-based).
    #[arg(long, default_value_t = 0)]
    pub frame: usize,
    /// Start tracking this many frames before --frame (default: track from frame 0).
    #[arg(long)]
    pub warmup: Option<usize>,
    /// Bases to fit (default: 10, or all the model has if fewer).
    #[arg(long)]
    pub k: Option<usize>,
    #[command(flatten)]
    pub fit: FitArgs,
    #[command(flatten)]
    pub asm: AsmArgs,
}

/// A frame with its tracked landmarks and 3D fit.
pub struct FittedFace {
    /// "VIDEO frame N" or "IMAGE".
    pub name: String,
    pub rgb: RgbImage,
    pub shape: Shape,
    pub fit: FrameFit,
    pub camera: Camera,
    pub model: FaceModel3d,
}

impl FaceInput {
    /// Tracks and fits the chosen frame (video) or the still, handing every processed frame (the warm-up ones and the last)
    /// to `on_frame` with the camera.
    pub fn load_with(
        &self,
        on_frame: &mut dyn FnMut(&Frame, &FrameResult, &Camera),
    ) -> anyhow::Result<FittedFace> {
        let model = self.fit.model.load()?;
        let k = self.k.unwrap_or(10.min(model.num_bases()));
        let mut pipeline = Pipeline {
            tracker: Tracker::new(self.asm.load()?, TrackerOptions::default()),
            fit: Some(self.fit.stage(model.clone(), k)?),
        };
        let (name, frame, result) = if let Some(path) = &self.image {
            let rgb = image::open(path)
                .with_context(|| format!("{}: cannot read the image", path.display()))?
                .to_rgb8();
            let frame = Frame {
                index: 0,
                timestamp_s: 0.0,
                rgb,
            };
            let r = pipeline.process(&frame, 0.0);
            on_frame(&frame, &r, &r.camera.expect("the fit stage is set"));
            (path.display().to_string(), frame, r)
        } else {
            let path = self.video.as_ref().expect("clap requires VIDEO or --image");
            let mut source = facetrace::io::video::open(path)?;
            if let Some(n) = source.frame_count() {
                if self.frame >= n {
                    bail!(
                        "{}: --frame {} but the video has {n} frames",
                        path.display(),
                        self.frame
                    );
                }
            }
            let start = self.warmup.map_or(0, |w| self.frame.saturating_sub(w));
            source.seek(start)?;
            let mut bar = super::progress::ProgressBar::new("tracking");
            let total = self.frame + 1 - start;
            let mut last = None;
            for done in 1..=total {
                let Some(frame) = source.next_frame()? else {
                    bail!(
                        "{}: the video ended before frame {}",
                        path.display(),
                        self.frame
                    );
                };
                let r = pipeline.process(&frame, 0.0);
                on_frame(&frame, &r, &r.camera.expect("the fit stage is set"));
                bar.update(done, total);
                last = Some((frame, r));
            }
            let (frame, r) = last.expect("at least one frame is tracked");
            (
                format!("{} frame {}", path.display(), frame.index),
                frame,
                r,
            )
        };
        let Some(shape) = result.track.shape else {
            bail!("{name}: no face found");
        };
        let Some(fit) = result.fit else {
            bail!(
                "{name}: the 3D fit failed: {}",
                result.fit_error.map_or_else(String::new, |e| e.to_string())
            );
        };
        let camera = result.camera.expect("the fit stage is set");
        println!(
            "{name}: face tracked (confidence {:.2}); fit k = {k}: RMS {:.2} px, pose ({:.1}°, {:.1}°, {:.1}°), T ({:.1}, {:.1}, {:.1}) cm",
            result.track.confidence,
            fit.rms_px,
            fit.pose.angles_deg[0],
            fit.pose.angles_deg[1],
            fit.pose.angles_deg[2],
            fit.pose.translation_cm.x,
            fit.pose.translation_cm.y,
            fit.pose.translation_cm.z,
        );
        Ok(FittedFace {
            name,
            rgb: frame.rgb,
            shape,
            fit,
            camera,
            model,
        })
    }
}

/// The texture the face wears, on the command line.
#[derive(clap::Args, Clone)]
pub struct TextureArgs {
    /// frame (the frame itself, through the tracked landmarks), clip (gathered over the tracked
    /// frames, each texel from the frames that saw it best, the unseen from the mirror side) or
    /// ratio (the clip's texture with this frame's expression: the paper's expression ratio
    /// image).
    #[arg(long, default_value = "ratio")]
    pub texture: TextureChoice,
}

/// A fitted face and the clip texture gathered up to it (None for the frame's own texture).
pub struct TexturedFace {
    pub face: FittedFace,
    pub images: Option<TextureImages>,
    pub choice: TextureChoice,
}

impl TexturedFace {
    /// The mesh of `shape3` (the model's frame or the camera's) wearing the chosen texture.
    pub fn dress(
        &self,
        shape3: &facetrace::face3d::Shape3,
        opts: &facetrace::pictures::mesh::MeshOptions,
    ) -> facetrace::Result<Dressed<'_>> {
        let f = &self.face;
        texture::dress(
            self.choice,
            shape3,
            &f.shape,
            &f.rgb,
            &f.fit,
            &f.camera,
            self.images.as_ref(),
            opts,
        )
    }
}

impl FaceInput {
    /// [`FaceInput::load_with`], and for a texture other than the frame's own, the clip
    /// texture gathered over the tracked frames.
    pub fn load_textured(&self, t: &TextureArgs) -> anyhow::Result<TexturedFace> {
        let choice = t.texture;
        let mut gathered = (choice != TextureChoice::Frame)
            .then(|| ClipTexture::new(ATLAS_SIZE))
            .transpose()?;
        let mut add_error = None;
        let face = self.load_with(&mut |frame, r, camera| {
            let (Some(t), Some(fit)) = (gathered.as_mut(), &r.fit) else {
                return;
            };
            if let Err(e) = t.add(&frame.rgb, fit, camera, frame.timestamp_s) {
                add_error.get_or_insert(e);
            }
        })?;
        if let Some(e) = add_error {
            return Err(e.into());
        }
        if let Some(t) = &gathered {
            println!("clip texture gathered over {} frames", t.frames());
        }
        Ok(TexturedFace {
            face,
            images: gathered.map(|t| t.images()),
            choice,
        })
    }
}

/// Mesh-building options on the command line.
#[derive(clap::Args, Clone)]
pub struct MeshArgs {
    /// Levels of midpoint subdivision (0-4).
    #[arg(long, default_value_t = 2)]
    pub subdivisions: u32,
    /// Fill the mouth opening (for a face with closed lips).
    #[arg(long)]
    pub closed_lips: bool,
    /// Flat midpoints instead of rounded (PN-triangle) ones.
    #[arg(long)]
    pub flat: bool,
}

impl MeshArgs {
    pub fn options(&self) -> facetrace::pictures::mesh::MeshOptions {
        facetrace::pictures::mesh::MeshOptions {
            subdivisions: self.subdivisions,
            closed_lips: self.closed_lips,
            curved: !self.flat,
            ..Default::default()
        }
    }
}
