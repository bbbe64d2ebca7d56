//! The clip texture scored on a synthetic clip, whose true texture is known (the image the
//! head wears, warped into the atlas through its own landmarks):
//! - the mean absolute error (grey levels, over the three channels) of the clip texture and of
//!   each frame's single-frame texture (the frame through its tracked landmarks, what the 3D
//!   view showed before the clip texture) against the truth, over every texel of the face (all
//!   of it turns toward the camera somewhere in the clip), the mouth's opening left out (the head shows its dark inside
//!   there, not the texture);
//! - background on the face: at frames turned [`BACKGROUND_YAW_DEG`] or more, the texels of the
//!   clip texture as it stands then that are closer to the background the single-frame texture
//!   would show there than to the true skin under any light the clip has ([`SHADES`]: the
//!   gathered texture is lit, the truth is not), where the two differ by [`DISTINCT`] or more.
//!   The true skin is the texel's own or its mirror texel's: a texel no frame saw well takes
//!   its mirror's colour, as it should, and the face is not quite symmetric.

use super::{FrameTruth, Synth};
use crate::error::Result;
use crate::pictures::mesh::{self, inside, FrameAtlas};
use crate::pictures::texture::{atlas_options, ClipTexture, ATLAS_SIZE};
use crate::pipeline::FrameResult;
use glam::Vec2;
use image::RgbImage;

/// Frames turned at least this far (|yaw|, degrees) have their single-frame texture scored.
pub const SCORED_YAW_DEG: f32 = 20.0;
/// Frames turned at least this far are checked for background on the face.
pub const BACKGROUND_YAW_DEG: f32 = 30.0;
/// A texel's background and true skin must differ by this much (RGB distance) to tell them
/// apart.
pub const DISTINCT: f32 = 30.0;
/// The factors the synthetic light multiplies the texture by (ambient 0.35 to 0.55, plus up
/// to 0.65 of diffuse light).
pub const SHADES: std::ops::RangeInclusive<f32> = 0.35..=1.2;

/// One scored frame.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameScore {
    pub index: usize,
    pub yaw_deg: f32,
    /// The single-frame texture's error.
    pub single_mae: f32,
    /// Texels of the clip texture closer to the background than to the skin (frames turned
    /// [`BACKGROUND_YAW_DEG`] or more; else 0).
    pub background_texels: usize,
}

/// The scores of a clip.
#[derive(Clone, Debug, PartialEq)]
pub struct TextureReport {
    pub clip_mae: f32,
    /// Texels scored (the face's, outside the mouth's opening).
    pub texels: usize,
    /// Frames turned [`SCORED_YAW_DEG`] or more.
    pub frames: Vec<FrameScore>,
}

impl TextureReport {
    /// The largest clip / single-frame error ratio over the scored frames.
    pub fn worst_ratio(&self) -> Option<f32> {
        self.frames
            .iter()
            .map(|f| self.clip_mae / f.single_mae.max(1e-6))
            .max_by(f32::total_cmp)
    }
}

/// Gathers a synthetic clip's texture as it is tracked and scores it.
pub struct TextureScore {
    pub texture: ClipTexture,
    truth: FrameAtlas,
    /// Texels inside the mesh and outside the mouth's opening.
    face: Vec<bool>,
    /// Per scored frame, its index, true yaw and the single-frame texture's error per texel.
    singles: Vec<(usize, f32, Vec<u8>)>,
    background: Vec<usize>,
    /// Per texel, the frames checked for background at which it was closer to the background.
    background_at: Vec<u32>,
    background_image: RgbImage,
}

impl TextureScore {
    pub fn new(synth: &Synth) -> Result<TextureScore> {
        let texture = ClipTexture::new(ATLAS_SIZE)?;
        let layout = texture.layout();
        let (image, shape) = synth.texture();
        let m = mesh::build(
            &synth.model.mean,
            shape,
            image.dimensions(),
            &atlas_options(),
        )?;
        let truth = layout.warp(image, &m)?;
        let lips: Vec<Vec2> = (60..68).map(|i| layout.landmark_pixel(i)).collect();
        let n = layout.size();
        let face = (0..n * n)
            .map(|k| {
                let p = Vec2::new((k % n) as f32, (k / n) as f32);
                truth.seen[k as usize] > 0.0 && !inside(&lips, p)
            })
            .collect();
        Ok(TextureScore {
            texture,
            truth,
            face,
            singles: Vec::new(),
            background: Vec::new(),
            background_at: vec![0; (n * n) as usize],
            background_image: synth.background().clone(),
        })
    }

    /// Adds a tracked frame (`r` of `frame`, whose truth is `truth`); a frame without a fit
    /// is skipped.
    pub fn add(&mut self, frame: &RgbImage, r: &FrameResult, truth: &FrameTruth) -> Result<()> {
        let (Some(fit), Some(shape), Some(camera)) = (&r.fit, &r.track.shape, &r.camera) else {
            return Ok(());
        };
        self.texture.add(frame, fit, camera, truth.timestamp_s)?;
        let yaw = truth.pose.angles_deg[1];
        if yaw.abs() < SCORED_YAW_DEG {
            return Ok(());
        }
        let layout = self.texture.layout();
        let tracked = mesh::build(
            &fit.landmarks3d,
            shape,
            frame.dimensions(),
            layout.options(),
        )?;
        let single = layout.warp(frame, &tracked)?;
        let error = (0..single.seen.len())
            .map(|k| {
                let d = if single.seen[k] > 0.0 {
                    mean_abs(single.rgb[k], self.truth.rgb[k])
                } else {
                    // Off the frame: the 3D view showed nothing there.
                    255.0
                };
                d.round() as u8
            })
            .collect();
        self.singles.push((truth.index, yaw, error));
        let mut behind = 0;
        if yaw.abs() >= BACKGROUND_YAW_DEG {
            let clip = self.texture.clip().composite();
            let bg = layout.warp(&self.background_image, &tracked)?;
            for k in 0..bg.seen.len() {
                if !self.face[k] || bg.seen[k] <= 0.0 {
                    continue;
                }
                let (skin, wall) = (self.truth.rgb[k], bg.rgb[k]);
                if distance_to_skin(wall, skin) < DISTINCT {
                    continue;
                }
                let c = clip.as_raw();
                let c = [c[3 * k], c[3 * k + 1], c[3 * k + 2]].map(f32::from);
                // A texel may wear its mirror's skin: that is where the gather takes what
                // no frame saw well from.
                let mirror = self.truth.rgb[layout.mirror(k)];
                let to_skin = distance_to_skin(c, skin).min(distance_to_skin(c, mirror));
                if distance(c, wall) < to_skin {
                    behind += 1;
                    self.background_at[k] += 1;
                }
            }
        }
        self.background.push(behind);
        Ok(())
    }

    /// Pictures of the atlas as it stands: `clip` (the clip texture), `truth` (the true
    /// texture), `error` (the clip texture's error per scored texel, 4 grey levels of picture
    /// per grey level of error; blue where not scored) and `weight` (the clip texture's summed
    /// weight per texel, 1 = white; red where no frame saw it), `background` (per texel, red
    /// as often as it was closer to the background than to the skin, over the clip texture).
    pub fn pictures(&self) -> [(&'static str, RgbImage); 5] {
        let clip = self.texture.clip().composite();
        let n = clip.width();
        let weights = self.texture.clip().weights();
        let truth = RgbImage::from_fn(n, n, |x, y| {
            let k = (y * n + x) as usize;
            image::Rgb(self.truth.rgb[k].map(|v| v.round().clamp(0.0, 255.0) as u8))
        });
        let error = RgbImage::from_fn(n, n, |x, y| {
            let k = (y * n + x) as usize;
            if !self.face[k] {
                return image::Rgb([0, 0, 160]);
            }
            let got = clip.get_pixel(x, y).0.map(f32::from);
            let e = (4.0 * mean_abs(got, self.truth.rgb[k])).round().min(255.0) as u8;
            image::Rgb([e; 3])
        });
        let weight = RgbImage::from_fn(n, n, |x, y| {
            let w = weights[(y * n + x) as usize];
            if w <= 0.0 {
                image::Rgb([160, 0, 0])
            } else {
                image::Rgb([(255.0 * w.min(1.0)).round() as u8; 3])
            }
        });
        let most = self.background_at.iter().copied().max().unwrap_or(0).max(1);
        let background = RgbImage::from_fn(n, n, |x, y| {
            let k = (y * n + x) as usize;
            let c = clip.get_pixel(x, y).0;
            match self.background_at[k] {
                0 => image::Rgb(c.map(|v| v / 2)),
                b => image::Rgb([(128 + 127 * b / most) as u8, 0, 0]),
            }
        });
        [
            ("background", background),
            ("clip", clip),
            ("truth", truth),
            ("error", error),
            ("weight", weight),
        ]
    }

    /// The scores over the face's texels.
    pub fn report(&self) -> TextureReport {
        let scored: Vec<usize> = (0..self.face.len()).filter(|&k| self.face[k]).collect();
        let clip = self.texture.clip().composite();
        let c = clip.as_raw();
        let count = scored.len().max(1) as f64;
        let clip_mae = scored
            .iter()
            .map(|&k| {
                let got = [c[3 * k], c[3 * k + 1], c[3 * k + 2]].map(f32::from);
                mean_abs(got, self.truth.rgb[k]) as f64
            })
            .sum::<f64>()
            / count;
        let frames = self
            .singles
            .iter()
            .zip(&self.background)
            .map(|((index, yaw, error), &behind)| FrameScore {
                index: *index,
                yaw_deg: *yaw,
                single_mae: (scored.iter().map(|&k| error[k] as f64).sum::<f64>() / count) as f32,
                background_texels: behind,
            })
            .collect();
        TextureReport {
            clip_mae: clip_mae as f32,
            texels: scored.len(),
            frames,
        }
    }
}

fn mean_abs(a: [f32; 3], b: [f32; 3]) -> f32 {
    ((a[0] - b[0]).abs() + (a[1] - b[1]).abs() + (a[2] - b[2]).abs()) / 3.0
}

/// The RGB distance from `c` to the nearest of `skin` lit by the [`SHADES`].
fn distance_to_skin(c: [f32; 3], skin: [f32; 3]) -> f32 {
    let dot = c[0] * skin[0] + c[1] * skin[1] + c[2] * skin[2];
    let norm = skin[0] * skin[0] + skin[1] * skin[1] + skin[2] * skin[2];
    let g = (dot / norm.max(1e-6)).clamp(*SHADES.start(), *SHADES.end());
    distance(c, skin.map(|v| g * v))
}

fn distance(a: [f32; 3], b: [f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}
