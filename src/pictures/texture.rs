//! The face's texture over a clip, and the paper's expression ratio image (§2: the recovered
//! faces are rendered "with expression ratio images for realism", its ref. [16]: Liu, Shan and
//! Zhang, *Expressive expression mapping with ratio images*, 2001).
//!
//! - [`ClipTexture`] gathers a texture over the tracked frames in a frontal atlas
//!   ([`FrontalTexture`]). Each frame is seen through its fitted mesh (in the camera frame, its
//!   texture coordinates the fit's projection, so depth, normals and pixels agree), each texel
//!   weighted by how squarely and how unoccluded the frame sees it ([`AtlasLayout::sample`]),
//!   times the whole frame's quality ([`FrameWeights`]): how well it is fitted and how sharp it
//!   is. Texels no frame saw come from the mirror side of the face, seams blended
//!   ([`FrontalTexture::composite`]). A second atlas gathers the clip's *neutral* face: the same
//!   weights times how neutral the fitted shape is (lips as closed and eyes as open as the clip
//!   has shown so far).
//! - [`expression_ratio`]: the ratio of this frame's texture to the clip's neutral texture,
//!   applied to the clip's texture, `B' = B · A'/A` (Liu et al.'s expression ratio image, with A
//!   the neutral face, A' the same face with this frame's expression and B the face to carry
//!   it). Their method assumes one lighting for A and A'; a video's lighting changes, so the
//!   frame is first normalised for illumination: the smooth part of the log ratio of its
//!   luminance to the neutral's (a quadratic over the atlas, fitted robustly) is divided out,
//!   and what is left — creases, the mouth's inside, the eyes — follows the frame, while the
//!   texels the frame does not see keep the clip's texture.

use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::face3d::Shape3;
use crate::fit::FrameFit;
use crate::gray::GrayImage;
use crate::pictures::mesh::{self, AtlasLayout, FrameAtlas, FrontalTexture, Mesh, MeshOptions};
use glam::Vec2;
use image::{Rgb, RgbImage};

/// The atlas size the app and the exports use (texels along each side).
pub const ATLAS_SIZE: u32 = 256;
/// Gathered frames between two pictures of a clip texture gathered while tracking (the app's):
/// a picture ([`ClipTexture::images`]) costs about what one frame's update does.
pub const IMAGES_EVERY: usize = 10;
/// The most frames a second of video the clip texture gathers (a frame closer than
/// `1 / GATHER_HZ` s after the last one gathered is passed over): at 25 frames/s, every third
/// frame. Frames that close see the face nearly alike, and the update costs more than the
/// tracking's budget allows on every frame.
pub const GATHER_HZ: f64 = 10.0;
/// The fit's RMS error (px) at which a frame's weight halves.
pub const FIT_RMS_PX: f32 = 2.0;
/// How much wider than the clip's most closed mouth (as a share of the face's width) a frame's
/// mouth may open before its neutral weight falls to e⁻¹.
pub const MOUTH_NEUTRAL: f32 = 0.015;
/// A frame's texels count fully in the ratio image from this visibility up (how well the frame
/// sees them, [`AtlasLayout::sample`]); below it, the ratio fades toward 1.
pub const RATIO_SEEN: f32 = 0.15;
/// Texels over which a frame's share of the ratio image fades in from the edge of what it sees:
/// an occlusion edge (the far cheek behind the nose) or a triangle turned away ends the seen
/// region at once, and the light the ratio still carries showed there as a seam.
pub const RATIO_FADE_TEXELS: usize = 6;

/// Which texture the 3D face wears.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum TextureChoice {
    /// This frame's own pixels through its tracked landmarks (wherever the mesh lies in the
    /// frame, the background included).
    Frame,
    /// The texture gathered over the clip.
    Clip,
    /// The clip's texture with this frame's expression (the expression ratio image; the
    /// paper's rendering).
    #[default]
    Ratio,
}

impl TextureChoice {
    pub const ALL: [TextureChoice; 3] = [
        TextureChoice::Frame,
        TextureChoice::Clip,
        TextureChoice::Ratio,
    ];

    pub fn name(&self) -> &'static str {
        match self {
            TextureChoice::Frame => "frame",
            TextureChoice::Clip => "clip",
            TextureChoice::Ratio => "ratio",
        }
    }
}

impl std::str::FromStr for TextureChoice {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<TextureChoice, String> {
        TextureChoice::ALL
            .into_iter()
            .find(|c| c.name() == s)
            .ok_or_else(|| format!("unknown texture {s:?} (frame, clip, ratio)"))
    }
}

/// The mesh options of the atlas: eyes and mouth closed over, so the texture covers them.
pub fn atlas_options() -> MeshOptions {
    MeshOptions {
        closed_lips: true,
        closed_eyes: true,
        ..MeshOptions::default()
    }
}

/// What one frame's texels were weighted by, beyond how each is seen.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrameWeights {
    /// `1 / (1 + (rms / FIT_RMS_PX)²)`.
    pub fit: f32,
    /// `min(1, (s / s̄)²)`: s the frame's sharpness over the face, s̄ the clip's mean so far.
    pub focus: f32,
    /// How neutral the fitted shape is, 0..1 (the neutral atlas's extra factor).
    pub neutral: f32,
}

/// The clip's gathered texture and its neutral texture.
#[derive(Clone, Debug)]
pub struct ClipTexture {
    clip: FrontalTexture,
    neutral: FrontalTexture,
    sharpness_sum: f64,
    sharpness_frames: usize,
    /// The most closed mouth and most open eyes seen so far (shares of face and eye width).
    mouth_min: f32,
    eyes_max: f32,
    /// The timestamp of the last frame gathered.
    last_s: Option<f64>,
}

/// A clip's texture at one moment: what the 3D view and the exports show.
#[derive(Clone, Debug)]
pub struct TextureImages {
    pub layout: AtlasLayout,
    pub clip: RgbImage,
    pub neutral: RgbImage,
    /// Frames gathered.
    pub frames: usize,
}

impl ClipTexture {
    /// An empty `size` x `size` clip texture.
    pub fn new(size: u32) -> Result<ClipTexture> {
        let clip = FrontalTexture::new(size, &atlas_options())?;
        Ok(ClipTexture {
            neutral: clip.clone(),
            clip,
            sharpness_sum: 0.0,
            sharpness_frames: 0,
            mouth_min: f32::INFINITY,
            eyes_max: 0.0,
            last_s: None,
        })
    }

    pub fn layout(&self) -> &AtlasLayout {
        self.clip.layout()
    }

    /// The gathered atlas (its weights say which texels were seen).
    pub fn clip(&self) -> &FrontalTexture {
        &self.clip
    }

    /// Frames gathered.
    pub fn frames(&self) -> usize {
        self.clip.frames()
    }

    /// Adds one tracked frame: `fit` of `frame` (at `timestamp_s` in the video) under
    /// `camera`. None when the frame comes too soon after the last one gathered
    /// ([`GATHER_HZ`]) and is passed over.
    pub fn add(
        &mut self,
        frame: &RgbImage,
        fit: &FrameFit,
        camera: &Camera,
        timestamp_s: f64,
    ) -> Result<Option<FrameWeights>> {
        // A timestamp before the last (a seek back) starts the spacing afresh.
        if self
            .last_s
            .is_some_and(|last| (0.0..1.0 / GATHER_HZ - 1e-6).contains(&(timestamp_s - last)))
        {
            return Ok(None);
        }
        let m = frame_mesh(self.layout(), fit, camera, frame.dimensions())?;
        let seen = self.layout().sample(frame, &m)?;
        let s = sharpness(frame, &m);
        self.sharpness_sum += s as f64;
        self.sharpness_frames += 1;
        let mean = (self.sharpness_sum / self.sharpness_frames as f64) as f32;
        let (mouth, eyes) = openings(&fit.landmarks3d);
        self.mouth_min = self.mouth_min.min(mouth);
        self.eyes_max = self.eyes_max.max(eyes);
        let closed = ((mouth - self.mouth_min) / MOUTH_NEUTRAL).powi(2);
        let open = smoothstep(0.5, 0.8, eyes / self.eyes_max.max(1e-6));
        let w = FrameWeights {
            fit: 1.0 / (1.0 + (fit.rms_px / FIT_RMS_PX).powi(2)),
            focus: if mean > 0.0 {
                (s / mean).powi(2).min(1.0)
            } else {
                1.0
            },
            // Never quite 0: a clip that never rests still has a neutral texture.
            neutral: ((-closed).exp() * open).max(1e-3),
        };
        let frame_weight = w.fit * w.focus;
        self.clip.add_sample(&seen, frame_weight);
        self.neutral.add_sample(&seen, frame_weight * w.neutral);
        self.last_s = Some(timestamp_s);
        Ok(Some(w))
    }

    /// The clip's texture and its neutral texture as they stand.
    pub fn images(&self) -> TextureImages {
        TextureImages {
            layout: self.layout().clone(),
            clip: self.clip.composite(),
            neutral: self.neutral.composite(),
            frames: self.frames(),
        }
    }
}

/// A fitted frame's mesh for the atlas `layout`: the fitted landmarks in the camera frame, each
/// vertex's texture coordinate its projection by `camera` into a frame of `frame_size` (so the
/// frame is read where the surface is, the subdivided and forehead vertices included).
pub fn frame_mesh(
    layout: &AtlasLayout,
    fit: &FrameFit,
    camera: &Camera,
    frame_size: (u32, u32),
) -> Result<Mesh> {
    let mut m = mesh::build(
        &fit.landmarks_camera(),
        &fit.project(camera),
        frame_size,
        layout.options(),
    )?;
    if !m.positions.iter().all(|p| p.z > 0.0) {
        return Err(Error::Invalid(
            "clip texture: the fitted face reaches behind the camera".into(),
        ));
    }
    let size = Vec2::new(frame_size.0 as f32, frame_size.1 as f32);
    for (uv, p) in m.uvs.iter_mut().zip(&m.positions) {
        *uv = (camera.project(*p) + 0.5) / size;
    }
    Ok(m)
}

/// How `frame` sees `layout`'s atlas through its fit (the ratio image's A').
pub fn frame_atlas(
    layout: &AtlasLayout,
    frame: &RgbImage,
    fit: &FrameFit,
    camera: &Camera,
) -> Result<FrameAtlas> {
    let m = frame_mesh(layout, fit, camera, frame.dimensions())?;
    layout.sample(frame, &m)
}

/// The mouth's opening (inner lips, a share of the face's width) and the eyes' (lids, a share
/// of the eyes' width) of a 3D shape.
fn openings(s: &Shape3) -> (f32, f32) {
    let mean_gap = |pairs: &[(usize, usize)]| {
        pairs.iter().map(|&(a, b)| s[a].distance(s[b])).sum::<f32>() / pairs.len() as f32
    };
    let face = s[0].distance(s[16]).max(1e-6);
    let mouth = mean_gap(&[(61, 67), (62, 66), (63, 65)]) / face;
    let eye_width = 0.5 * (s[36].distance(s[39]) + s[42].distance(s[45]));
    let eyes = mean_gap(&[(37, 41), (38, 40), (43, 47), (44, 46)]) / eye_width.max(1e-6);
    (mouth, eyes)
}

fn smoothstep(a: f32, b: f32, x: f32) -> f32 {
    let t = ((x - a) / (b - a)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

fn luminance(c: &[f32; 3]) -> f32 {
    0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2]
}

/// The frame's sharpness over the face: the mean absolute luminance difference between
/// neighbouring pixels inside the mesh's bounding box (on every other row and column), times the box's width (so that it does
/// not change with the face's size in the frame).
fn sharpness(frame: &RgbImage, m: &Mesh) -> f32 {
    let (w, h) = frame.dimensions();
    let px = m.uvs.iter().map(|uv| (uv.x * w as f32, uv.y * h as f32));
    let (mut x0, mut y0, mut x1, mut y1) = (f32::INFINITY, f32::INFINITY, 0.0f32, 0.0f32);
    for (x, y) in px {
        (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
    }
    let x0 = x0.clamp(0.0, w as f32 - 1.0) as u32;
    let y0 = y0.clamp(0.0, h as f32 - 1.0) as u32;
    let x1 = x1.clamp(0.0, w as f32 - 1.0) as u32;
    let y1 = y1.clamp(0.0, h as f32 - 1.0) as u32;
    if x1 <= x0 || y1 <= y0 {
        return 0.0;
    }
    let lum = |x, y| luminance(&frame.get_pixel(x, y).0.map(f32::from));
    let (mut sum, mut n) = (0.0f64, 0usize);
    // Every other row and column: an average needs no more.
    for y in (y0..y1).step_by(2) {
        for x in (x0..x1).step_by(2) {
            let c = lum(x, y);
            sum += ((lum(x + 1, y) - c).abs() + (lum(x, y + 1) - c).abs()) as f64;
            n += 1;
        }
    }
    (sum / n as f64) as f32 * (x1 - x0) as f32
}

/// The expression ratio image of one frame and what it makes.
#[derive(Clone, Debug)]
pub struct ExpressionRatio {
    /// This frame's texture normalised for illumination (black where the frame does not see).
    pub current: RgbImage,
    /// The ratio current / neutral, drawn on a log scale: grey 128 is 1, each 64 levels a
    /// factor of 2.
    pub ratio: RgbImage,
    /// The clip's texture times the ratio: the clip's texture with this frame's expression.
    pub textured: RgbImage,
}

/// Liu, Shan & Zhang's expression ratio image: `frame`'s atlas (A') over the clip's `neutral`
/// texture (A), normalised for illumination, applied to the clip's texture `clip` (B), each
/// texel as far as the frame sees it. All three must be of one size.
pub fn expression_ratio(
    clip: &RgbImage,
    neutral: &RgbImage,
    frame: &FrameAtlas,
) -> Result<ExpressionRatio> {
    let n = frame.size;
    if clip.dimensions() != (n, n) || neutral.dimensions() != (n, n) {
        return Err(Error::Invalid(format!(
            "expression ratio: atlases of {:?}, {:?} and {n} x {n}",
            clip.dimensions(),
            neutral.dimensions()
        )));
    }
    // Offsets that keep dark texels (the mouth's inside) from dividing noise.
    const DARK: f32 = 8.0;
    let texel = |img: &RgbImage, k: usize| -> [f32; 3] {
        let p = img.as_raw();
        [p[3 * k] as f32, p[3 * k + 1] as f32, p[3 * k + 2] as f32]
    };
    let log_ratio: Vec<f32> = (0..(n * n) as usize)
        .map(|k| {
            if frame.seen[k] > 0.0 {
                ((luminance(&frame.rgb[k]) + DARK) / (luminance(&texel(neutral, k)) + DARK)).ln()
            } else {
                0.0
            }
        })
        .collect();
    let light = fit_illumination(&log_ratio, &frame.seen, n);
    let share = ratio_share(&frame.seen, n as usize);
    let mut current = RgbImage::new(n, n);
    let mut ratio = RgbImage::from_pixel(n, n, Rgb([128; 3]));
    let mut textured = clip.clone();
    for y in 0..n {
        for x in 0..n {
            let k = (y * n + x) as usize;
            let seen = frame.seen[k];
            if seen <= 0.0 {
                continue;
            }
            let gain = (-light(x, y)).exp();
            let a = texel(neutral, k);
            let b = texel(clip, k);
            let t = share.sample(Vec2::new(x as f32 - 0.5, y as f32 - 0.5) * 0.5);
            let mut cur = [0u8; 3];
            let mut vis = [0u8; 3];
            let mut out = [0u8; 3];
            for c in 0..3 {
                let now = frame.rgb[k][c] * gain;
                let r = ((now + DARK) / (a[c] + DARK)).clamp(0.1, 4.0);
                cur[c] = now.round().clamp(0.0, 255.0) as u8;
                vis[c] = (128.0 + 64.0 * r.log2()).round().clamp(0.0, 255.0) as u8;
                out[c] = (b[c] * (1.0 + t * (r - 1.0))).round().clamp(0.0, 255.0) as u8;
            }
            current.put_pixel(x, y, Rgb(cur));
            ratio.put_pixel(x, y, Rgb(vis));
            textured.put_pixel(x, y, Rgb(out));
        }
    }
    Ok(ExpressionRatio {
        current,
        ratio,
        textured,
    })
}

/// Per texel, how much of the frame's ratio it takes (sample at `(x − 0.5) / 2`, `(y − 0.5) / 2`
/// for texel x, y): its visibility over [`RATIO_SEEN`] (at most 1), eroded and then averaged
/// over squares [`RATIO_FADE_TEXELS`] either way, so that it falls to 0 smoothly, inside the
/// seen region, wherever that region ends. At half the atlas's resolution: it is smooth, and
/// this runs per frame shown.
fn ratio_share(seen: &[f32], n: usize) -> GrayImage {
    let full = GrayImage {
        width: n,
        height: n,
        data: seen.iter().map(|&s| (s / RATIO_SEEN).min(1.0)).collect(),
    };
    let mut share = full.half();
    let m = share.width;
    let least = |w: &[f32]| w.iter().copied().fold(1.0, f32::min);
    let mean = |w: &[f32]| w.iter().sum::<f32>() / w.len() as f32;
    share.data = over_squares(&over_squares(&share.data, m, least), m, mean);
    share
}

/// `reduce` of each value's neighbours up to half [`RATIO_FADE_TEXELS`] away in an n x n image,
/// along its row, then the same along the columns of the result (windows cut at the edges).
fn over_squares(v: &[f32], n: usize, reduce: impl Fn(&[f32]) -> f32) -> Vec<f32> {
    let r = RATIO_FADE_TEXELS / 2;
    let along_rows = |v: &[f32]| {
        let mut out = vec![0.0f32; n * n];
        for (o, line) in out.chunks_exact_mut(n).zip(v.chunks_exact(n)) {
            for (i, value) in o.iter_mut().enumerate() {
                *value = reduce(&line[i.saturating_sub(r)..(i + r + 1).min(n)]);
            }
        }
        out
    };
    transposed(&along_rows(&transposed(&along_rows(v), n)), n)
}

fn transposed(v: &[f32], n: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; n * n];
    for (y, row) in v.chunks_exact(n).enumerate() {
        for (x, &value) in row.iter().enumerate() {
            out[x * n + y] = value;
        }
    }
    out
}

/// The smooth part of a log ratio over the atlas: a quadratic in the texel's position, fitted by
/// least squares weighted by `seen` (on every other texel each way), three times reweighted (Cauchy, scale 0.2) so that what an
/// expression changes (the mouth, creases) does not pull it. Zero where nothing is seen.
fn fit_illumination(log_ratio: &[f32], seen: &[f32], n: u32) -> impl Fn(u32, u32) -> f32 {
    let at = move |x: u32, y: u32| {
        let (u, v) = (
            2.0 * x as f64 / (n - 1).max(1) as f64 - 1.0,
            2.0 * y as f64 / (n - 1).max(1) as f64 - 1.0,
        );
        [1.0, u, v, u * u, u * v, v * v]
    };
    let mut coef = nalgebra::Vector6::<f64>::zeros();
    for round in 0..4 {
        let mut ata = nalgebra::Matrix6::<f64>::zeros();
        let mut atb = nalgebra::Vector6::<f64>::zeros();
        // Every other texel each way: a quadratic needs no more, and this runs per frame shown.
        for y in (0..n).step_by(2) {
            for x in (0..n).step_by(2) {
                let k = (y * n + x) as usize;
                if seen[k] <= 0.0 {
                    continue;
                }
                let b = nalgebra::Vector6::from(at(x, y));
                let r = log_ratio[k] as f64;
                let mut w = seen[k] as f64;
                if round > 0 {
                    let e = (r - coef.dot(&b)) / 0.2;
                    w /= 1.0 + e * e;
                }
                ata += w * b * b.transpose();
                atb += w * r * b;
            }
        }
        // A little ridge toward flat lighting, for a frame that sees only a strip.
        for i in 1..6 {
            ata[(i, i)] += 1e-3 * ata[(0, 0)].max(1e-9);
        }
        match ata.cholesky() {
            Some(c) => coef = c.solve(&atb),
            None => break,
        }
    }
    move |x, y| coef.dot(&nalgebra::Vector6::from(at(x, y))) as f32
}

/// The clip's texture `images` with the expression of `frame` (seen through `fit` under
/// `camera`): [`expression_ratio`]'s result.
pub fn ratio_texture(
    images: &TextureImages,
    frame: &RgbImage,
    fit: &FrameFit,
    camera: &Camera,
) -> Result<RgbImage> {
    let seen = frame_atlas(&images.layout, frame, fit, camera)?;
    Ok(expression_ratio(&images.clip, &images.neutral, &seen)?.textured)
}

/// A face mesh and the image it is textured with.
pub struct Dressed<'a> {
    pub mesh: Mesh,
    pub texture: std::borrow::Cow<'a, RgbImage>,
    /// The texture worn: `choice`, or [`TextureChoice::Frame`] while the clip has none.
    pub choice: TextureChoice,
}

/// The mesh of `shape3` (where to draw it: model space or the camera frame) wearing `choice`:
/// the frame through the tracked landmarks `shape2d` on a mesh of `frame_opts`, or the clip's
/// texture `images` on a mesh of the atlas's options (eyes and mouth closed over) whose uvs
/// point into the atlas, with this frame's expression for [`TextureChoice::Ratio`] (seen
/// through `fit` under `camera`).
#[allow(clippy::too_many_arguments)]
pub fn dress<'a>(
    choice: TextureChoice,
    shape3: &Shape3,
    shape2d: &crate::shape::Shape,
    frame: &'a RgbImage,
    fit: &FrameFit,
    camera: &Camera,
    images: Option<&TextureImages>,
    frame_opts: &MeshOptions,
) -> Result<Dressed<'a>> {
    let (images, choice) = match (images, choice) {
        (Some(i), TextureChoice::Clip | TextureChoice::Ratio) if i.frames > 0 => (i, choice),
        _ => {
            let mesh = mesh::build(shape3, shape2d, frame.dimensions(), frame_opts)?;
            return Ok(Dressed {
                mesh,
                texture: std::borrow::Cow::Borrowed(frame),
                choice: TextureChoice::Frame,
            });
        }
    };
    let mut mesh = mesh::build(shape3, shape2d, frame.dimensions(), images.layout.options())?;
    mesh.uvs = images.layout.uvs().to_vec();
    let texture = match choice {
        TextureChoice::Ratio => ratio_texture(images, frame, fit, camera)?,
        _ => images.clip.clone(),
    };
    Ok(Dressed {
        mesh,
        texture: std::borrow::Cow::Owned(texture),
        choice,
    })
}
