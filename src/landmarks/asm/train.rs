//! ASM training: Procrustes + PCA shape model, per-level per-landmark profile Gaussians, and the
//! placement of the mean shape in the detector's boxes.

use super::local::LocalOptions;
use super::trees::{self, TreeOptions};
use super::{
    annotation_axis, profile, regression, AsmConfig, AsmModel, BoxPlacement, FaceFrame,
    ProfileModel, ShapeModel,
};
use crate::error::{Error, Result};
use crate::gray::GrayImage;
use crate::landmarks::detect::{Detector, FaceBox};
use crate::shape::{read_pts, Shape, N_POINTS};
use glam::Vec2;
use std::path::{Path, PathBuf};

/// An annotated face on disk: an image and its `.pts`.
#[derive(Clone, Debug)]
pub struct AnnotatedFace {
    pub image: PathBuf,
    pub shape: Shape,
}

/// Every `.pts` in the folders with an image of the same stem (`.jpg`, `.jpeg` or `.png`),
/// sorted by path.
pub fn list_faces(dirs: &[PathBuf]) -> Result<Vec<AnnotatedFace>> {
    let mut out = Vec::new();
    for dir in dirs {
        for p in crate::shape::list_pts(dir)? {
            let image = ["jpg", "jpeg", "png"]
                .iter()
                .map(|ext| p.with_extension(ext))
                .find(|i| i.exists())
                .ok_or_else(|| Error::Image {
                    path: p.clone(),
                    msg: "no image (.jpg, .jpeg or .png) with the same name".into(),
                })?;
            out.push(AnnotatedFace {
                image,
                shape: read_pts(&p)?,
            });
        }
    }
    if out.is_empty() {
        return Err(Error::Invalid(format!(
            "no annotated faces (.pts + image) in {}",
            dirs.iter()
                .map(|d| d.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        )));
    }
    Ok(out)
}

pub fn load_gray(path: &Path) -> Result<GrayImage> {
    let img = ::image::open(path).map_err(|e| Error::Image {
        path: path.to_path_buf(),
        msg: e.to_string(),
    })?;
    Ok(GrayImage::from_luma8(&img.to_luma8()))
}

#[derive(Clone, Debug)]
pub struct TrainOptions {
    pub config: AsmConfig,
    /// Add the mirror image of every face (with the point order mirrored).
    pub mirror: bool,
    /// How far right a mirror image's annotation is put beyond the mirror of the photo's, in
    /// frame pixels (the face's RMS radius being [`regression::FRAME_RADIUS`]). 300-W's points
    /// are not placed mirror-symmetrically: a model that learnt from the plain mirrors put
    /// HELEN's training faces' points 0.72 % of the eyes' distance (0.85 px, 0.58 frame px)
    /// left of their annotations (along the eyes' line, 118 faces; dlib's shipped model leaves
    /// the test faces' 0.86 px left), a bias the regressions cannot learn since it flips
    /// between a face and its mirror. Shifting the mirrors' annotations by twice that makes
    /// both follow the photos' convention.
    pub mirror_shift: f32,
    /// Fraction of shape variance the PCA keeps.
    pub keep_variance: f64,
    /// Ridge added to each profile covariance, as a fraction of its mean diagonal.
    pub ridge: f32,
    /// Descriptor spacing of each regression stage (frame pixels); empty: no refinement.
    pub regression_spacings: Vec<f32>,
    /// Starts per training view for the regression: the detector's box, then perturbed copies.
    pub regression_starts: usize,
    /// Ridge penalty of the regression, relative to the mean feature energy.
    pub regression_ridge: f32,
    /// The layout of the regression's descriptors.
    pub regression_descriptor: regression::Descriptor,
    /// Directions each regression is reduced to (136: none left out).
    pub regression_rank: usize,
    /// The cascade's last step, landmark by landmark; None: none.
    pub regression_local: Option<LocalOptions>,
    /// The ensemble of regression trees, trained to refine the cascade's result; None: none.
    pub trees: Option<TreeOptions>,
}

impl Default for TrainOptions {
    fn default() -> Self {
        TrainOptions {
            config: AsmConfig::default(),
            mirror: true,
            mirror_shift: 1.16,
            keep_variance: 0.98,
            ridge: 0.05,
            // A seventh, finest stage: HELEN 3.78 → 3.67 %, the demo's NME 3.03 → 2.86 %, franck's
            // agreement with dlib 2.24 → 2.22 % (jitter 0.418 → 0.427 px); affordable since the
            // descriptors and the product were made faster (search 0.37-0.48 ms).
            regression_spacings: vec![8.0, 6.0, 4.0, 3.0, 2.0, 1.5, 1.0],
            regression_starts: 8,
            // With 3 x 3 cells the penalty that fits the training views best generalises worst
            // (HELEN's NME with the cascade alone at full rank: 0.5: 3.88 %, 1: 3.81 %, 2: 3.80 %).
            regression_ridge: 2.0,
            regression_descriptor: regression::Descriptor::NINTHS,
            // Rank 40 of 136: HELEN 3.78 % (full rank 3.80 %, 24: 3.80 %), the model 2.4 MB
            // instead of 5.1 MB and its search 0.62 ms instead of 0.76 ms.
            regression_rank: 40,
            regression_local: Some(LocalOptions::default()),
            trees: Some(TreeOptions::default()),
        }
    }
}

impl TrainOptions {
    /// The cascade's part of the options.
    fn cascade(&self) -> regression::CascadeOptions {
        regression::CascadeOptions {
            spacings: self.regression_spacings.clone(),
            ridge: self.regression_ridge,
            descriptor: self.regression_descriptor,
            rank: self.regression_rank,
            local: self.regression_local.clone().map(|l| LocalOptions {
                // The training lists each view's starts together, the detector's first.
                every: self.regression_starts.max(1),
                ..l
            }),
        }
    }
}

#[derive(Clone, Debug)]
pub struct TrainReport {
    pub faces: usize,
    pub shapes: usize,
    pub detected: usize,
    /// Variance share of each kept shape mode.
    pub mode_shares: Vec<f64>,
    /// Mean landmark error of the regression's training starts before each step (the stages,
    /// then the local step) and after the last, in frame pixels (shape RMS radius 50 px).
    pub regression_errors: Vec<f32>,
    /// The same for the trees' training starts.
    pub tree_errors: Vec<f32>,
    /// Seconds spent reading the faces (detection, profiles) and training the regression.
    pub seconds_faces: f64,
    pub seconds_regression: f64,
    pub seconds_trees: f64,
}

/// Running sums for one profile Gaussian.
struct ProfileStats {
    n: f64,
    sum: Vec<f64>,
    outer: Vec<f64>,
}

impl ProfileStats {
    fn new(len: usize) -> Self {
        ProfileStats {
            n: 0.0,
            sum: vec![0.0; len],
            outer: vec![0.0; len * len],
        }
    }

    fn add(&mut self, l: &[f32]) {
        let len = self.sum.len();
        self.n += 1.0;
        for r in 0..len {
            self.sum[r] += l[r] as f64;
            for c in 0..len {
                self.outer[r * len + c] += (l[r] * l[c]) as f64;
            }
        }
    }

    fn model(&self, ridge: f32) -> ProfileModel {
        let len = self.sum.len();
        let n = self.n.max(2.0);
        let mean: Vec<f64> = self.sum.iter().map(|s| s / n).collect();
        let mut cov = nalgebra::DMatrix::<f64>::zeros(len, len);
        for r in 0..len {
            for c in 0..len {
                cov[(r, c)] = (self.outer[r * len + c] - n * mean[r] * mean[c]) / (n - 1.0);
            }
        }
        let mean_diag = cov.trace() / len as f64;
        for r in 0..len {
            cov[(r, r)] += ridge as f64 * mean_diag + 1e-9;
        }
        let inv = cov
            .try_inverse()
            .unwrap_or_else(|| nalgebra::DMatrix::identity(len, len));
        ProfileModel {
            mean: mean.iter().map(|&v| v as f32).collect(),
            inv_cov: inv.iter().map(|&v| v as f32).collect(),
        }
    }
}

/// Trains an ASM on annotated faces; `progress(done, total)` is called after each face.
pub fn train(
    faces: &[AnnotatedFace],
    opts: &TrainOptions,
    provenance: &str,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<(AsmModel, TrainReport)> {
    let start = std::time::Instant::now();
    let config = opts.config;
    let len = 2 * config.profile_half + 1;
    let mut stats: Vec<Vec<ProfileStats>> = (0..config.levels)
        .map(|_| (0..N_POINTS).map(|_| ProfileStats::new(len)).collect())
        .collect();
    let mut shapes = Vec::new();
    let mut radii = Vec::new();
    let mut offsets = Vec::new();
    let mut detector = Detector::new();
    let mut profile_buf = vec![0.0; len];
    // Each view (a face or its mirror image) with its pyramid and the detector's box, kept for
    // the regression stage.
    let mut kept: Vec<(regression::Pyramid<'static>, Shape, Option<FaceBox>)> = Vec::new();
    for (done, face) in faces.iter().enumerate() {
        if !face.shape.is_finite() || face.shape.rms_radius() < 1.0 {
            return Err(Error::Invalid(format!(
                "{}: degenerate annotation (points coincide or are not finite)",
                face.image.display()
            )));
        }
        let img = load_gray(&face.image)?;
        // Where the detector puts this face: the largest box holding the landmarks' centroid.
        let c = face.shape.centroid();
        let found = detector
            .detect(&img)
            .into_iter()
            .filter(|b| b.contains(c))
            .max_by(|a, b| a.area().total_cmp(&b.area()));
        if let Some(b) = found {
            radii.push(face.shape.rms_radius() / b.width);
            offsets.push((c - b.centre()) / b.width);
        }
        let mut views = vec![(img, face.shape, found)];
        if opts.mirror {
            let m = views[0].0.mirrored();
            let axis = views[0].0.mirror_axis();
            // The detector's box is mirrored as the image is; the annotation by 300-W's
            // convention.
            let mirrored_box = found.map(|b| FaceBox {
                x: 2.0 * axis - b.x - b.width,
                ..b
            });
            let shape = face
                .shape
                .mirrored(annotation_axis(axis, opts.mirror_shift, &face.shape));
            views.push((m, shape, mirrored_box));
        }
        for (img, shape, found) in views {
            let shape = &shape;
            let frame = FaceFrame::for_shape(shape, &config);
            let pyr = frame.pyramid(&img, &config);
            let fs = frame.to_frame(shape);
            for (level, limg) in pyr.iter().enumerate() {
                let mut ls = fs;
                for p in ls.0.iter_mut() {
                    *p = profile::to_level(*p, level);
                }
                let normals = profile::normals(&ls);
                for i in 0..N_POINTS {
                    profile::derivatives(
                        limg,
                        ls[i],
                        normals[i],
                        config.profile_half,
                        &mut profile_buf,
                    );
                    profile::normalise(&mut profile_buf);
                    stats[level][i].add(&profile_buf);
                }
            }
            shapes.push(*shape);
            if !opts.regression_spacings.is_empty() || opts.trees.is_some() {
                kept.push((regression::Pyramid::owning(img), *shape, found));
            }
        }
        progress(done + 1, faces.len());
    }
    let (aligned, mean) = super::shape_model::procrustes(&shapes)?;
    let (shape_model, mode_shares) = ShapeModel::train(&aligned, &mean, opts.keep_variance)?;
    if radii.is_empty() {
        return Err(Error::Invalid(
            "the face detector found none of the training faces; cannot learn where faces sit in its boxes"
                .into(),
        ));
    }
    let placement = BoxPlacement {
        radius: median(&mut radii),
        offset: Vec2::new(
            median(&mut offsets.iter().map(|o| o.x).collect::<Vec<_>>()),
            median(&mut offsets.iter().map(|o| o.y).collect::<Vec<_>>()),
        ),
    };
    let mut model = AsmModel {
        config,
        shape: shape_model,
        profiles: Vec::new(),
        placement,
        cascade: None,
        forest: None,
        mirror_shift: if opts.mirror { opts.mirror_shift } else { 0.0 },
        provenance: provenance.to_string(),
    };
    let seconds_faces = start.elapsed().as_secs_f64();
    let reference = model.shape.mean.transformed(
        regression::FRAME_RADIUS / model.shape.mean.rms_radius(),
        0.0,
        Vec2::ZERO,
    );
    let mut rng = SplitMix(0x5eed_f00d);
    let mut samples = starts(&model, &kept, opts.regression_starts, &mut rng);
    let tree_starts = opts
        .trees
        .as_ref()
        .map(|_| held_out_cascade_results(reference, &samples, opts, &mut rng));
    let mut regression_errors = Vec::new();
    if !opts.regression_spacings.is_empty() {
        let (cascade, errors) = regression::train(
            reference,
            &opts.cascade(),
            &mut samples,
            &mut || rng.normal(),
            progress,
        );
        model.cascade = Some(cascade);
        regression_errors = errors;
    }
    let seconds_regression = start.elapsed().as_secs_f64() - seconds_faces;
    let mut tree_errors = Vec::new();
    if let (Some(tree_opts), Some(currents)) = (&opts.trees, tree_starts) {
        for (s, c) in samples.iter_mut().zip(currents) {
            s.current = c;
        }
        let (forest, errors) = trees::train(
            reference,
            &mut samples,
            tree_opts,
            &mut || rng.uniform(),
            progress,
        );
        model.forest = Some(forest);
        tree_errors = errors;
    }
    model.profiles = stats
        .iter()
        .map(|level| level.iter().map(|s| s.model(opts.ridge)).collect())
        .collect();
    let report = TrainReport {
        faces: faces.len(),
        shapes: shapes.len(),
        detected: radii.len(),
        mode_shares,
        regression_errors,
        tree_errors,
        seconds_faces,
        seconds_regression,
        seconds_trees: start.elapsed().as_secs_f64() - seconds_faces - seconds_regression,
    };
    Ok((model, report))
}

/// Where the trees start: the cascade's results on faces it did not learn from (on the faces it
/// learned from it ends closer to the truth, with errors of another kind). The faces are split
/// in two folds (a face and its mirror image in the same one); each fold's starts are refined
/// by a cascade trained on the other. Without a cascade, the starts themselves.
fn held_out_cascade_results(
    reference: Shape,
    samples: &[regression::Sample],
    opts: &TrainOptions,
    rng: &mut SplitMix,
) -> Vec<Shape> {
    let mut out: Vec<Shape> = samples.iter().map(|s| s.current).collect();
    if opts.regression_spacings.is_empty() {
        return out;
    }
    let views_per_face = if opts.mirror { 2 } else { 1 };
    let fold = |k: usize| (k / opts.regression_starts.max(1) / views_per_face) % 2;
    for held_out in 0..2 {
        let mut learn: Vec<regression::Sample> = samples
            .iter()
            .enumerate()
            .filter(|(k, _)| fold(*k) != held_out)
            .map(|(_, s)| regression::Sample {
                pyramid: s.pyramid,
                truth: s.truth,
                current: s.current,
            })
            .collect();
        let (cascade, _) = regression::train(
            reference,
            &opts.cascade(),
            &mut learn,
            &mut || rng.normal(),
            &mut |_, _| {},
        );
        for (k, s) in samples.iter().enumerate() {
            if fold(k) == held_out {
                out[k] = cascade.run_with(s.pyramid, &s.current, &mut |_, _, _| {});
            }
        }
    }
    out
}

/// Training starts like those the search will meet, `count` per view: the mean shape in the
/// detector's box (or fitted to the annotation's bounding box where the detector missed), then
/// copies of it moved by random similarities.
fn starts<'a>(
    model: &AsmModel,
    views: &'a [(regression::Pyramid<'static>, Shape, Option<FaceBox>)],
    count: usize,
    rng: &mut SplitMix,
) -> Vec<regression::Sample<'a>> {
    let mut samples = Vec::with_capacity(views.len() * count);
    for (pyramid, truth, found) in views {
        let base = match found {
            Some(b) => model.shape_in_box(b),
            None => {
                let (min, max) = truth.bbox();
                model.shape_in_bbox(min, max)
            }
        };
        for k in 0..count {
            samples.push(regression::Sample {
                pyramid,
                truth: *truth,
                current: if k == 0 {
                    base
                } else {
                    jittered(&base, 0.06, rng)
                },
            });
        }
    }
    samples
}

/// `s` moved by a random similarity: shift and log-scale of standard deviation `amount` (of
/// the shape's RMS radius), turn of 100 · `amount` degrees.
fn jittered(s: &Shape, amount: f32, rng: &mut SplitMix) -> Shape {
    let r = s.rms_radius();
    let c = s.centroid();
    let scale = (amount * rng.normal()).exp();
    let angle = (100.0 * amount).to_radians() * rng.normal();
    let shift = Vec2::new(rng.normal(), rng.normal()) * amount * r;
    let mut out = *s;
    for p in out.0.iter_mut() {
        *p = Vec2::from_angle(angle).rotate(*p - c) * scale + c + shift;
    }
    out
}

/// A small deterministic generator (SplitMix64) so training is reproducible.
struct SplitMix(u64);

impl SplitMix {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    fn uniform(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 + 0.5) / (1u64 << 24) as f32
    }

    /// A standard normal sample (Box-Muller).
    fn normal(&mut self) -> f32 {
        let (u, v) = (self.uniform(), self.uniform());
        (-2.0 * u.ln()).sqrt() * (std::f32::consts::TAU * v).cos()
    }
}

fn median(v: &mut [f32]) -> f32 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}
