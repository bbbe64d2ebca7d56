//! ASM search (paper §1.1): coarse to fine over the pyramid, move each landmark to the best
//! candidate along its normal, then project onto the shape model; iterate to convergence.

use super::regression::{frame_of, Cascade, Pyramid};
use super::trace::{points, LandmarkStep, SearchTrace, TraceStep};
use super::{profile, AsmModel, FaceFrame};
use crate::gray::GrayImage;
use crate::shape::{Shape, N_POINTS};

/// How candidates are scored and when a level stops.
#[derive(Clone, Debug, PartialEq)]
pub struct SearchOptions {
    /// Weight the Mahalanobis distance by edge strength, `(C − K)·d` (paper eq. 3).
    pub edge_weighted: bool,
    /// The constant C of eq. 3 (400 for 8-bit grey in the paper).
    pub edge_c: f32,
    /// Candidates tried on each side of the current point, in pixels of the level.
    pub search_half: usize,
    pub max_iters_per_level: usize,
    /// Shape parameters are limited to ±`b_limit`·√λ.
    pub b_limit: f32,
    /// Refine with the learned regression cascade instead of the profile search (when the
    /// model has one).
    pub regression: bool,
    /// Refine with the learned ensemble of regression trees (when the model has one), after
    /// the linear cascade when both are on.
    pub trees: bool,
    /// Pyramid levels searched, finest first (at most the model's).
    pub levels: usize,
    /// A level has converged when this fraction of points moved at most half the search range.
    pub converged_fraction: f32,
    /// What of the search also runs on the mirror image, from the mirrored start, averaged
    /// with its result in the image (mirrored back): the search's left-right leanings cancel.
    pub mirror: Mirror,
}

/// How much of a search is averaged with its mirror image's ([`SearchOptions::mirror`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Mirror {
    /// One search.
    Off,
    /// The cascade's first stage, which makes the largest step from the start: averaged, the
    /// later stages once (HELEN 3.67 → 3.63 %, failures 1.8 → 1.2 %; the demo's rotation error
    /// 1.54° → 1.36°), at about a seventh more of the search's time.
    #[default]
    FirstStage,
    /// The whole search (symmetric by construction), at twice its time.
    Whole,
}

impl std::str::FromStr for Mirror {
    type Err = String;
    /// `off`, `first-stage` or `whole` (the command line's names).
    fn from_str(s: &str) -> std::result::Result<Mirror, String> {
        match s {
            "off" => Ok(Mirror::Off),
            "first-stage" => Ok(Mirror::FirstStage),
            "whole" => Ok(Mirror::Whole),
            _ => Err(format!("unknown mirror {s:?} (off, first-stage, whole)")),
        }
    }
}

impl SearchOptions {
    /// The paper's configuration: edge-weighted grey profiles over 3 levels.
    pub fn paper() -> SearchOptions {
        SearchOptions {
            edge_weighted: true,
            edge_c: 400.0,
            search_half: 3,
            max_iters_per_level: 8,
            b_limit: 3.0,
            converged_fraction: 0.9,
            levels: 3,
            regression: false,
            trees: false,
            mirror: Mirror::Off,
        }
    }

    /// The classic profile search without the edge weighting.
    pub fn profiles() -> SearchOptions {
        SearchOptions {
            edge_weighted: false,
            ..SearchOptions::paper()
        }
    }
}

impl Default for SearchOptions {
    /// facetrace's default: the learned regression cascade.
    fn default() -> Self {
        SearchOptions {
            regression: true,
            mirror: Mirror::FirstStage,
            ..SearchOptions::profiles()
        }
    }
}

impl SearchOptions {
    /// The cascade, then the regression trees (Kazemi & Sullivan's method) refining its result.
    pub fn trees() -> SearchOptions {
        SearchOptions {
            trees: true,
            ..SearchOptions::default()
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct SearchResult {
    /// The found shape in image pixels.
    pub shape: Shape,
    /// Mean over landmarks of the best candidate's Mahalanobis distance per profile value at
    /// the finest level: low when every landmark found a profile like its training profiles.
    pub profile_cost: f32,
    /// Mean of bⱼ²/λⱼ: how far the shape is from the mean in units of the training spread.
    pub shape_cost: f32,
    pub iterations: usize,
    /// Shape parameters that hit their limit in the last projection.
    pub clamped: usize,
}

/// [`search`], recording every step ([`SearchTrace`]).
pub fn search_traced(
    model: &AsmModel,
    img: &GrayImage,
    init: &Shape,
    opts: &SearchOptions,
) -> (SearchResult, SearchTrace) {
    let learned =
        (model.cascade.is_some() && opts.regression) || (model.forest.is_some() && opts.trees);
    let method = match (learned, opts.edge_weighted) {
        (true, _) => "regression",
        (_, true) => "paper",
        _ => "profiles",
    };
    let mut trace = SearchTrace {
        method: method.into(),
        init: points(init),
        steps: Vec::new(),
        result: Vec::new(),
        first_stage_mirrored: false,
        local_step: None,
    };
    let result = run_search(model, img, init, opts, Some(&mut trace));
    trace.result = points(&result.shape);
    (result, trace)
}

/// Fits the model to `img` starting from `init` (image pixels).
///
/// An `init` with a non-finite point, or so large that its size overflows f32 (beyond about
/// 1e18), cannot be searched from: the result is `init` itself with infinite costs (a failed
/// search, confidence 0), never NaN made here.
pub fn search(
    model: &AsmModel,
    img: &GrayImage,
    init: &Shape,
    opts: &SearchOptions,
) -> SearchResult {
    run_search(model, img, init, opts, None)
}

fn run_search(
    model: &AsmModel,
    img: &GrayImage,
    init: &Shape,
    opts: &SearchOptions,
    trace: Option<&mut SearchTrace>,
) -> SearchResult {
    let found = search_once(model, img, init, opts, trace);
    if opts.mirror != Mirror::Whole || !searchable(init) {
        return found;
    }
    let axis = img.mirror_axis();
    let other = search_once(model, &img.mirrored(), &init.mirrored(axis), opts, None);
    let shape = averaged_with_mirror(model, &found.shape, &other.shape, axis);
    scored(model, img, shape, found.iterations + other.iterations, opts)
}

/// Whether a search can start from `init` (see [`search`]).
fn searchable(init: &Shape) -> bool {
    init.is_finite() && init.rms_radius().is_finite()
}

/// `shape` found after `iterations`, with its costs.
fn scored(
    model: &AsmModel,
    img: &GrayImage,
    shape: Shape,
    iterations: usize,
    opts: &SearchOptions,
) -> SearchResult {
    let proj = model.shape.project(&shape, None, opts.b_limit);
    SearchResult {
        shape,
        profile_cost: profile_cost(model, img, &shape),
        shape_cost: shape_cost(model, &proj.b),
        iterations,
        clamped: proj.clamped,
    }
}

fn search_once(
    model: &AsmModel,
    img: &GrayImage,
    init: &Shape,
    opts: &SearchOptions,
    mut trace: Option<&mut SearchTrace>,
) -> SearchResult {
    if !searchable(init) {
        return SearchResult {
            shape: *init,
            profile_cost: f32::INFINITY,
            shape_cost: f32::INFINITY,
            iterations: 0,
            clamped: 0,
        };
    }
    let cascade = model.cascade.as_ref().filter(|_| opts.regression);
    let forest = model.forest.as_ref().filter(|_| opts.trees);
    if cascade.is_none() && forest.is_none() {
        return profile_search(model, img, init, opts, trace);
    }
    let pyr = Pyramid::new(img);
    let mirrored_first =
        opts.mirror == Mirror::FirstStage && cascade.is_some_and(|c| !c.stages.is_empty());
    if let Some(t) = trace.as_deref_mut() {
        t.first_stage_mirrored = mirrored_first;
        t.local_step = cascade
            .filter(|c| c.local.is_some())
            .map(|c| c.stages.len());
    }
    let mut record = |stage: usize, before: &Shape, after: &Shape| {
        if let Some(t) = trace.as_deref_mut() {
            let after = points(after);
            t.steps.push(TraceStep {
                level: stage,
                iteration: 0,
                before: points(before),
                targets: after.clone(),
                after,
                clamped_modes: Vec::new(),
                landmarks: Vec::new(),
            });
        }
    };
    let mut shape = *init;
    let mut iterations = 0;
    if let Some(c) = cascade {
        let mut first = 0;
        if mirrored_first {
            shape = mirror_averaged_first_stage(model, c, &pyr, &shape);
            record(0, init, &shape);
            first = 1;
        }
        shape = c.run_stages(&pyr, &shape, first.., &mut record);
        iterations += c.steps();
    }
    if let Some(f) = forest {
        let first = iterations;
        shape = f.run_with(&pyr, &shape, &mut |k, before, after| {
            record(first + k, before, after)
        });
        iterations += f.stages.len();
    }
    scored(model, img, shape, iterations, opts)
}

/// The cascade's first stage (of `model`) from `init` in `img` (its pyramid `pyr`) and in its
/// mirror image, the two results averaged ([`Mirror::FirstStage`]).
fn mirror_averaged_first_stage(
    model: &AsmModel,
    c: &Cascade,
    pyr: &Pyramid,
    init: &Shape,
) -> Shape {
    // Only the level the stage reads is mirrored.
    let scale = frame_of(init, &c.reference).scale();
    let (mirrored, axis) = pyr.mirrored_level(c.stages[0].spacing / scale);
    let shape = c.run_stages(pyr, init, 0..1, &mut |_, _, _| {});
    let other = c.run_stages(&mirrored, &init.mirrored(axis), 0..1, &mut |_, _, _| {});
    averaged_with_mirror(model, &shape, &other, axis)
}

/// The mean of `shape` and `in_mirror` (a result in the image mirrored about `axis`) mirrored
/// back by the model's annotation convention ([`AsmModel::annotation_axis`]).
fn averaged_with_mirror(model: &AsmModel, shape: &Shape, in_mirror: &Shape, axis: f32) -> Shape {
    let back = in_mirror.mirrored(model.annotation_axis(axis, in_mirror));
    let mut out = *shape;
    for (p, q) in out.0.iter_mut().zip(back.0) {
        *p = 0.5 * (*p + q);
    }
    out
}

/// Mean Mahalanobis distance per profile value of the finest level's profiles at `shape`.
pub fn profile_cost(model: &AsmModel, img: &GrayImage, shape: &Shape) -> f32 {
    let frame = FaceFrame::for_shape(shape, &model.config);
    let normals = profile::normals(shape);
    let half = model.config.profile_half;
    let mut buf = [0.0f32; 32];
    let buf = &mut buf[..2 * half + 1];
    let mut total = 0.0;
    for i in 0..N_POINTS {
        // One frame pixel along the normal is 1/scale image pixels.
        profile::derivatives(img, shape[i], normals[i] / frame.scale, half, buf);
        profile::normalise(buf);
        total += model.profiles[0][i].mahalanobis(buf);
    }
    total / (N_POINTS * buf.len()) as f32
}

fn shape_cost(model: &AsmModel, b: &[f32]) -> f32 {
    b.iter()
        .zip(&model.shape.eigenvalues)
        .map(|(b, l)| b * b / l.max(1e-12))
        .sum::<f32>()
        / b.len().max(1) as f32
}

fn profile_search(
    model: &AsmModel,
    img: &GrayImage,
    init: &Shape,
    opts: &SearchOptions,
    mut trace: Option<&mut SearchTrace>,
) -> SearchResult {
    let config = &model.config;
    let frame = FaceFrame::for_shape(init, config);
    let pyr = frame.pyramid(img, config);
    let k = config.profile_half;
    let len = 2 * k + 1;
    let ns = opts.search_half;
    let span = ns + k;
    let mut long = vec![0.0f32; 2 * span + 1];
    let mut window = [0.0f32; 32];
    let mut cur = frame.to_frame(init);
    let mut iterations = 0;
    let mut profile_cost = 0.0;
    let mut last = None;
    for level in (0..opts.levels.clamp(1, config.levels)).rev() {
        let limg = &pyr[level];
        let models = &model.profiles[level];
        for iteration in 0..opts.max_iters_per_level {
            iterations += 1;
            let mut steps: Vec<LandmarkStep> = Vec::new();
            let mut ls = cur;
            for p in ls.0.iter_mut() {
                *p = profile::to_level(*p, level);
            }
            let normals = profile::normals(&ls);
            let mut target = ls;
            let mut close = 0;
            let mut cost_sum = 0.0;
            for i in 0..N_POINTS {
                let n = normals[i];
                profile::derivatives(limg, ls[i], n, span, &mut long);
                let mut best = (f32::INFINITY, 0isize, f32::INFINITY);
                let mut step = trace.is_some().then(|| LandmarkStep {
                    normal: [n.x, n.y],
                    offsets: Vec::new(),
                    mahalanobis: Vec::new(),
                    edge: Vec::new(),
                    score: Vec::new(),
                    chosen: 0,
                    profile: Vec::new(),
                    mean_profile: models[i].mean.clone(),
                });
                for j in 0..=2 * ns {
                    let w = &mut window[..len];
                    w.copy_from_slice(&long[j..j + len]);
                    profile::normalise(w);
                    let d = models[i].mahalanobis(w);
                    let offset = j as isize - ns as isize;
                    let q = ls[i] + n * offset as f32;
                    // The Sobel magnitude is only read where it weighs the score or is traced.
                    let edge = if opts.edge_weighted || step.is_some() {
                        limg.sobel_at(q.x.round() as isize, q.y.round() as isize)
                    } else {
                        0.0
                    };
                    let score = if opts.edge_weighted {
                        (opts.edge_c - edge).max(1.0) * d
                    } else {
                        d
                    };
                    let improved = score < best.0;
                    if improved {
                        best = (score, offset, d);
                    }
                    if let Some(st) = step.as_mut() {
                        st.offsets.push(offset as i32);
                        st.mahalanobis.push(d);
                        st.edge.push(edge);
                        st.score.push(score);
                        if improved {
                            st.chosen = j;
                            st.profile = w.to_vec();
                        }
                    }
                }
                steps.extend(step);
                if best.1.unsigned_abs() * 2 <= ns {
                    close += 1;
                }
                cost_sum += best.2;
                target[i] = ls[i] + n * best.1 as f32;
            }
            profile_cost = cost_sum / (N_POINTS * len) as f32;
            for p in target.0.iter_mut() {
                *p = profile::from_level(*p, level);
            }
            let proj = model.shape.project(&target, None, opts.b_limit);
            if let Some(t) = trace.as_deref_mut() {
                let limits = model
                    .shape
                    .eigenvalues
                    .iter()
                    .map(|l| opts.b_limit * l.sqrt());
                t.steps.push(TraceStep {
                    level,
                    iteration,
                    before: points(&frame.to_image(&cur)),
                    targets: points(&frame.to_image(&target)),
                    after: points(&frame.to_image(&proj.shape)),
                    clamped_modes: proj
                        .b
                        .iter()
                        .zip(limits)
                        .enumerate()
                        .filter(|(_, (b, lim))| b.abs() >= lim * (1.0 - 1e-5))
                        .map(|(j, _)| j)
                        .collect(),
                    landmarks: steps,
                });
            }
            cur = proj.shape;
            last = Some(proj);
            if close as f32 >= opts.converged_fraction * N_POINTS as f32 {
                break;
            }
        }
    }
    let proj = last.expect("at least one iteration ran");
    SearchResult {
        shape: frame.to_image(&cur),
        profile_cost,
        shape_cost: shape_cost(model, &proj.b),
        iterations,
        clamped: proj.clamped,
    }
}
