//! The argument groups several commands share, declared once: the 3D model (`--bases FILE`),
//! the per-frame fit's settings, the tracker, the ASM model file and the decoder. A command
//! flattens the groups it takes, so one flag means one thing everywhere.

use facetrace::face3d::FaceModel3d;
use facetrace::fit::{ContourRule, FitOptions};
use facetrace::landmarks::asm::AsmModel;
use facetrace::landmarks::track::{OneEuroParams, Tracker, TrackerOptions};
use facetrace::pipeline::FitStage;
use std::path::{Path, PathBuf};

/// The 3D model a command fits with.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct ModelArgs {
    /// The 3D model (a face3d `.ftb` file, as `build-bases` writes); default: the embedded one.
    #[arg(long, value_name = "FILE")]
    pub bases: Option<PathBuf>,
}

impl ModelArgs {
    /// The model of `--bases`, else the embedded one.
    pub fn load(&self) -> facetrace::Result<FaceModel3d> {
        FaceModel3d::load_or_default(self.bases.as_deref())
    }
}

/// The per-frame 3D fit: its model, prior weight and camera.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct FitArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    /// Tikhonov weight of the coefficient prior, px² (0: the paper's unregularised fit).
    #[arg(long, default_value_t = 0.0)]
    pub lambda: f32,
    /// Focal length in pixels (default: a 60° horizontal field of view).
    #[arg(long)]
    pub focal: Option<f32>,
    /// The jaw contour's points: `silhouette`, where 300-W and the trackers trained on it put
    /// them (those the head turns away from the camera are left out of the fit); `fixed`, points
    /// fixed on the face like the others (the paper's fit).
    #[arg(long, value_enum, default_value = "silhouette")]
    pub fit_contour: FitContour,
}

#[derive(Clone, Copy, Debug, Default, clap::ValueEnum)]
pub enum FitContour {
    #[default]
    Silhouette,
    Fixed,
}

impl From<FitContour> for ContourRule {
    fn from(c: FitContour) -> ContourRule {
        match c {
            FitContour::Silhouette => ContourRule::Silhouette,
            FitContour::Fixed => ContourRule::Fixed,
        }
    }
}

impl FitArgs {
    /// The fit stage with the first `k` bases of `model` (checked).
    pub fn stage(&self, model: FaceModel3d, k: usize) -> facetrace::Result<FitStage> {
        model.check_k(k)?;
        let options = FitOptions {
            lambda: self.lambda,
            contour: self.fit_contour.into(),
            ..FitOptions::default()
        };
        Ok(FitStage::new(model, k, options, self.focal))
    }
}

/// The ASM model file of the landmark search.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct AsmArgs {
    /// An ASM model file (as `train-asm` writes); default: the embedded one.
    #[arg(long, value_name = "FILE")]
    pub asm_model: Option<PathBuf>,
    /// End the cascade without its local step (landmark by landmark), as it was before it.
    #[arg(long)]
    pub no_local: bool,
}

impl AsmArgs {
    pub fn load(&self) -> facetrace::Result<AsmModel> {
        let mut model = AsmModel::load_or_default(self.asm_model.as_deref())?;
        if let Some(c) = model.cascade.as_mut().filter(|_| self.no_local) {
            c.local = None;
        }
        Ok(model)
    }
}

/// How to track through video (`track`, `eval-track`, `demo`, `rms-vs-k`).
#[derive(clap::Args, Clone, Debug)]
pub struct TrackerArgs {
    /// `default`: the regression cascade and trees restarted from the previous frame, smoothed;
    /// `cascade`: the same with the cascade alone (the default before issue 18);
    /// `paper`: the paper's profile search from the previous frame's shape, unsmoothed.
    #[arg(long, default_value = "default")]
    pub mode: TrackMode,
    /// Turn the One-Euro smoothing off (default mode only).
    #[arg(long)]
    pub no_smooth: bool,
    /// One-Euro smoothing: the cutoff at rest, Hz.
    #[arg(long, default_value_t = OneEuroParams::default().min_cutoff)]
    pub smooth_cutoff: f32,
    /// One-Euro smoothing: how fast the cutoff rises with speed, per px/s.
    #[arg(long, default_value_t = OneEuroParams::default().beta)]
    pub smooth_beta: f32,
    /// Check the track with the face detector every N frames after a detection, the interval
    /// doubling while the checks pass, up to N × `--verify-backoff`.
    #[arg(long, default_value_t = 5)]
    pub verify_every: usize,
    /// How many times `--verify-every` the interval may grow to while the checks pass (1: fixed).
    #[arg(long, default_value_t = TrackerOptions::default().verify_backoff)]
    pub verify_backoff: usize,
    #[command(flatten)]
    pub asm: AsmArgs,
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum TrackMode {
    Default,
    Cascade,
    Paper,
}

impl TrackerArgs {
    pub fn tracker(&self) -> facetrace::Result<Tracker> {
        let mut opts = match self.mode {
            TrackMode::Default => TrackerOptions::default(),
            TrackMode::Cascade => TrackerOptions {
                search: facetrace::landmarks::asm::SearchOptions::default(),
                ..TrackerOptions::default()
            },
            TrackMode::Paper => TrackerOptions::paper(),
        };
        if self.no_smooth {
            opts.smoothing = None;
        } else if let Some(p) = opts.smoothing.as_mut() {
            p.min_cutoff = self.smooth_cutoff;
            p.beta = self.smooth_beta;
        }
        opts.verify_every = self.verify_every.max(1);
        opts.verify_backoff = self.verify_backoff;
        Ok(Tracker::new(self.asm.load()?, opts))
    }
}

/// Which decoder reads a video.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct DecoderArgs {
    /// Decode through FFmpeg even where a native decoder exists (to compare the two; FFmpeg
    /// conceals damage in H.264 B-frames that OpenH264 cannot).
    #[cfg(feature = "ffmpeg")]
    #[arg(long, conflicts_with = "native")]
    ffmpeg: bool,
    /// Decode H.264 MP4 with OpenH264 alone, even after damage (by default this build goes on
    /// through FFmpeg from the first frame OpenH264 loses).
    #[cfg(feature = "ffmpeg")]
    #[arg(long)]
    native: bool,
}

impl DecoderArgs {
    pub fn open(
        &self,
        path: &Path,
    ) -> facetrace::Result<Box<dyn facetrace::io::video::FrameSource>> {
        #[cfg(feature = "ffmpeg")]
        if self.ffmpeg {
            return facetrace::io::video::open_ffmpeg(path);
        } else if self.native {
            return facetrace::io::video::open_native(path);
        }
        facetrace::io::video::open(path)
    }
}

/// `on`/`off` (also `yes`/`no`, `true`/`false`, `1`/`0`) for switches that take a value, so a
/// list of them (`--skull-anchor off,on`) sweeps both.
pub fn switch() -> clap::builder::BoolishValueParser {
    clap::builder::BoolishValueParser::new()
}
