//! An ensemble of regression trees (Kazemi & Sullivan 2014, the method of dlib's shape
//! predictor), beyond the paper: a cascade whose every stage is a boosted sum of small trees.
//! Each tree splits on the difference of two pixel intensities sampled at offsets from landmarks
//! of the current shape (in the frame normalised for its similarity, so the features turn and
//! scale with the face), and each leaf holds a shape update.

use super::regression::{apply, frame_of, mean_error, Pyramid, Sample};
use super::shape_model::Similarity;
use crate::shape::{Shape, N_POINTS};
use glam::Vec2;

/// Split levels of every tree.
pub const DEPTH: usize = 4;
/// Split nodes per tree (a complete binary tree, children of node i at 2i+1 and 2i+2).
pub const SPLITS: usize = (1 << DEPTH) - 1;
/// Leaves per tree.
pub const LEAVES: usize = 1 << DEPTH;
/// Values per shape update (x, y interleaved).
const DIM: usize = 2 * N_POINTS;

/// Go left when `pixel[a] − pixel[b] > threshold`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Split {
    pub a: u16,
    pub b: u16,
    pub threshold: f32,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Tree {
    pub splits: Vec<Split>,
    /// LEAVES x DIM updates in frame pixels, each leaf as 8-bit integers times its own scale
    /// (a quarter of the f32 size; the rounding moves a point by under 1 % of the leaf's step).
    pub leaves: Vec<i8>,
    pub leaf_scales: Vec<f32>,
}

impl Tree {
    fn leaf(&self, pixels: &[f32]) -> usize {
        let mut node = 0;
        while node < SPLITS {
            let s = self.splits[node];
            node = if pixels[s.a as usize] - pixels[s.b as usize] > s.threshold {
                2 * node + 1
            } else {
                2 * node + 2
            };
        }
        node - SPLITS
    }

    fn add_leaf(&self, leaf: usize, delta: &mut [f32; DIM]) {
        let scale = self.leaf_scales[leaf];
        for (d, &q) in delta
            .iter_mut()
            .zip(&self.leaves[leaf * DIM..(leaf + 1) * DIM])
        {
            *d += scale * q as f32;
        }
    }
}

/// One stage: its pool of shape-indexed pixels and its trees.
#[derive(Clone, Debug, PartialEq)]
pub struct TreeStage {
    /// The landmark each pool pixel is anchored to.
    pub anchors: Vec<u8>,
    /// The pixel's offset from its landmark, in frame pixels.
    pub offsets: Vec<Vec2>,
    pub trees: Vec<Tree>,
}

impl TreeStage {
    /// The pool's intensities around `shape`, whose frame is `to_frame`.
    fn pixels(&self, pyr: &Pyramid, shape: &Shape, to_frame: &Similarity, out: &mut [f32]) {
        // Frame pixels are about level pixels at the level picked for one-pixel spacing.
        let (img, f) = pyr.level_for(1.0 / to_frame.scale());
        let offset = Vec2::splat(0.5 * (f - 1.0));
        let rot = to_frame.inverse().a / f;
        for ((o, &a), d) in out.iter_mut().zip(&self.anchors).zip(&self.offsets) {
            *o = img.sample((shape[a as usize] - offset) / f + rot.rotate(*d));
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Forest {
    /// The frame's reference (as the linear cascade's: the mean shape at RMS radius 50).
    pub reference: Shape,
    pub stages: Vec<TreeStage>,
}

impl Forest {
    /// Runs every stage from `init` on the image's pyramid, calling `on_stage(stage, before,
    /// after)`; returns the refined shape in image pixels.
    pub fn run_with(
        &self,
        pyr: &Pyramid,
        init: &Shape,
        on_stage: &mut dyn FnMut(usize, &Shape, &Shape),
    ) -> Shape {
        let mut shape = *init;
        let mut pixels = Vec::new();
        for (k, stage) in self.stages.iter().enumerate() {
            let before = shape;
            let to_frame = frame_of(&shape, &self.reference);
            pixels.resize(stage.anchors.len(), 0.0);
            stage.pixels(pyr, &shape, &to_frame, &mut pixels);
            let mut delta = [0.0f32; DIM];
            for tree in &stage.trees {
                tree.add_leaf(tree.leaf(&pixels), &mut delta);
            }
            apply(&mut shape, &to_frame, &delta);
            on_stage(k, &before, &shape);
        }
        shape
    }
}

/// How the forest is grown.
#[derive(Clone, Debug, PartialEq)]
pub struct TreeOptions {
    pub stages: usize,
    pub trees_per_stage: usize,
    /// Shape-indexed pixels per stage to split on.
    pub pool: usize,
    /// Random splits tried per node.
    pub candidates: usize,
    /// Learning rate: each leaf holds this fraction of its samples' mean residual.
    pub shrinkage: f32,
    /// Pixel pairs are kept with probability exp(−distance / `pair_scale`), frame pixels:
    /// nearby pairs see local structure (Kazemi & Sullivan's prior).
    pub pair_scale: f32,
}

impl Default for TreeOptions {
    fn default() -> Self {
        TreeOptions {
            stages: 4,
            trees_per_stage: 100,
            pool: 400,
            candidates: 20,
            shrinkage: 0.1,
            pair_scale: 15.0,
        }
    }
}

/// Learns the forest stage by stage by gradient boosting of the residuals in each sample's
/// frame, moving every sample's estimate with each learned stage before the next. `uniform`
/// draws from [0, 1). Returns the forest and the mean error (frame pixels) before each stage
/// and after the last.
pub fn train(
    reference: Shape,
    samples: &mut [Sample],
    opts: &TreeOptions,
    uniform: &mut dyn FnMut() -> f32,
    progress: &mut dyn FnMut(usize, usize),
) -> (Forest, Vec<f32>) {
    let n = samples.len();
    let pool = opts.pool.clamp(2, u16::MAX as usize);
    let (min, max) = reference.bbox();
    let (lo, hi) = (min - 0.1 * (max - min), max + 0.1 * (max - min));
    let mut stages = Vec::with_capacity(opts.stages);
    let mut errors = Vec::with_capacity(opts.stages + 1);
    let mut pixels = vec![0.0f32; n * pool];
    let mut residual = vec![0.0f32; n * DIM];
    let mut frames = Vec::with_capacity(n);
    for si in 0..opts.stages {
        // The pool: points spread over the face's box, each tied to its nearest landmark.
        let positions: Vec<Vec2> = (0..pool)
            .map(|_| lo + (hi - lo) * Vec2::new(uniform(), uniform()))
            .collect();
        let mut anchors = Vec::with_capacity(pool);
        let mut offsets = Vec::with_capacity(pool);
        for &p in &positions {
            let a = (0..N_POINTS)
                .min_by(|&i, &j| {
                    (reference[i] - p)
                        .length_squared()
                        .total_cmp(&(reference[j] - p).length_squared())
                })
                .expect("shapes have points");
            anchors.push(a as u8);
            offsets.push(p - reference[a]);
        }
        let mut stage = TreeStage {
            anchors,
            offsets,
            trees: Vec::with_capacity(opts.trees_per_stage),
        };
        frames.clear();
        let mut err = 0.0;
        for (s, sample) in samples.iter().enumerate() {
            let to_frame = frame_of(&sample.current, &reference);
            stage.pixels(
                sample.pyramid,
                &sample.current,
                &to_frame,
                &mut pixels[s * pool..(s + 1) * pool],
            );
            let cur = to_frame.apply_shape(&sample.current);
            let tru = to_frame.apply_shape(&sample.truth);
            for i in 0..N_POINTS {
                let d = tru[i] - cur[i];
                residual[s * DIM + 2 * i] = d.x;
                residual[s * DIM + 2 * i + 1] = d.y;
                err += d.length();
            }
            frames.push(to_frame);
        }
        errors.push(err / (n * N_POINTS) as f32);
        let mut deltas = vec![[0.0f32; DIM]; n];
        for _ in 0..opts.trees_per_stage {
            let tree = grow(&positions, &pixels, pool, &residual, opts, uniform);
            for (s, delta) in deltas.iter_mut().enumerate() {
                let leaf = tree.leaf(&pixels[s * pool..(s + 1) * pool]);
                let mut step = [0.0f32; DIM];
                tree.add_leaf(leaf, &mut step);
                for (c, v) in step.iter().enumerate() {
                    delta[c] += v;
                    residual[s * DIM + c] -= v;
                }
            }
            stage.trees.push(tree);
        }
        for ((sample, delta), to_frame) in samples.iter_mut().zip(&deltas).zip(&frames) {
            apply(&mut sample.current, to_frame, delta);
        }
        stages.push(stage);
        progress(si + 1, opts.stages);
    }
    errors.push(mean_error(samples, &reference));
    (Forest { reference, stages }, errors)
}

/// Grows one tree on the current residuals, level by level: at each node the best of
/// `opts.candidates` random splits by the reduction of squared residual.
fn grow(
    positions: &[Vec2],
    pixels: &[f32],
    pool: usize,
    residual: &[f32],
    opts: &TreeOptions,
    uniform: &mut dyn FnMut() -> f32,
) -> Tree {
    let n = residual.len() / DIM;
    let mut order: Vec<u32> = (0..n as u32).collect();
    // Node ranges in `order`, in node order (breadth first).
    let mut ranges = vec![(0usize, n)];
    let mut splits = Vec::with_capacity(SPLITS);
    let pick =
        |uniform: &mut dyn FnMut() -> f32| ((uniform() * pool as f32) as usize).min(pool - 1);
    for node in 0..SPLITS {
        let (lo, hi) = ranges[node];
        let members = &mut order[lo..hi];
        let candidates: Vec<Split> = (0..opts.candidates)
            .map(|_| {
                // Rejection sampling of the pair prior; a bounded number of tries.
                let (mut a, mut b) = (pick(uniform), pick(uniform));
                for _ in 0..50 {
                    let d = positions[a].distance(positions[b]);
                    if a != b && uniform() < (-d / opts.pair_scale).exp() {
                        break;
                    }
                    (a, b) = (pick(uniform), pick(uniform));
                }
                // The threshold: the difference at a random member (splits where data lie).
                let threshold = if members.is_empty() {
                    0.0
                } else {
                    let s = members
                        [((uniform() * members.len() as f32) as usize).min(members.len() - 1)]
                        as usize;
                    pixels[s * pool + a] - pixels[s * pool + b]
                };
                Split {
                    a: a as u16,
                    b: b as u16,
                    threshold,
                }
            })
            .collect();
        let best = best_split(&candidates, members, pixels, pool, residual);
        let split = candidates[best];
        // Partition: left members first.
        let goes_left = |s: u32| {
            let p = &pixels[s as usize * pool..];
            p[split.a as usize] - p[split.b as usize] > split.threshold
        };
        let mut mid = 0;
        for i in 0..members.len() {
            if goes_left(members[i]) {
                members.swap(i, mid);
                mid += 1;
            }
        }
        ranges.push((lo, lo + mid));
        ranges.push((lo + mid, hi));
        splits.push(split);
    }
    let mut leaves = vec![0i8; LEAVES * DIM];
    let mut leaf_scales = vec![0.0f32; LEAVES];
    for leaf in 0..LEAVES {
        let (lo, hi) = ranges[SPLITS + leaf];
        if hi == lo {
            continue;
        }
        let mut mean = [0.0f32; DIM];
        for &s in &order[lo..hi] {
            for (m, r) in mean.iter_mut().zip(&residual[s as usize * DIM..]) {
                *m += r;
            }
        }
        let k = opts.shrinkage / (hi - lo) as f32;
        let peak = mean.iter().fold(0.0f32, |m, v| m.max(v.abs())) * k;
        if peak <= 0.0 {
            continue;
        }
        leaf_scales[leaf] = peak / 127.0;
        for (q, m) in leaves[leaf * DIM..(leaf + 1) * DIM].iter_mut().zip(&mean) {
            *q = (m * k / leaf_scales[leaf]).round().clamp(-127.0, 127.0) as i8;
        }
    }
    Tree {
        splits,
        leaves,
        leaf_scales,
    }
}

/// The index of the candidate whose split leaves the least squared residual: the largest
/// `|ΣL|²/nL + |ΣR|²/nR`.
fn best_split(
    candidates: &[Split],
    members: &[u32],
    pixels: &[f32],
    pool: usize,
    residual: &[f32],
) -> usize {
    if members.len() < 2 {
        return 0;
    }
    // Large nodes are summed in two halves on two threads (training runs on two cores).
    let Sums {
        total,
        left,
        counts,
    } = if members.len() >= 4096 {
        let (a, b) = members.split_at(members.len() / 2);
        std::thread::scope(|scope| {
            let other = scope.spawn(|| left_sums(candidates, b, pixels, pool, residual));
            let mut sums = left_sums(candidates, a, pixels, pool, residual);
            sums.add(&other.join().expect("the summing thread does not panic"));
            sums
        })
    } else {
        left_sums(candidates, members, pixels, pool, residual)
    };
    let n = members.len();
    let mut best = (0, f32::NEG_INFINITY);
    for (c, l) in left.iter().enumerate() {
        let nl = counts[c];
        let mut score = 0.0;
        if nl > 0 {
            score += l.iter().map(|v| v * v).sum::<f32>() / nl as f32;
        }
        if nl < n {
            score += l
                .iter()
                .zip(&total)
                .map(|(l, t)| (t - l) * (t - l))
                .sum::<f32>()
                / (n - nl) as f32;
        }
        if score > best.1 {
            best = (c, score);
        }
    }
    best.0
}

/// The residual sums of a node's members: all, and per candidate split those that go left.
struct Sums {
    total: [f32; DIM],
    left: Vec<[f32; DIM]>,
    counts: Vec<usize>,
}

impl Sums {
    fn add(&mut self, other: &Sums) {
        for (t, v) in self.total.iter_mut().zip(&other.total) {
            *t += v;
        }
        for (l, m) in self.left.iter_mut().zip(&other.left) {
            for (l, v) in l.iter_mut().zip(m) {
                *l += v;
            }
        }
        for (c, d) in self.counts.iter_mut().zip(&other.counts) {
            *c += d;
        }
    }
}

fn left_sums(
    candidates: &[Split],
    members: &[u32],
    pixels: &[f32],
    pool: usize,
    residual: &[f32],
) -> Sums {
    let mut total = [0.0f32; DIM];
    let mut left = vec![[0.0f32; DIM]; candidates.len()];
    let mut counts = vec![0usize; candidates.len()];
    for &s in members {
        let s = s as usize;
        let p = &pixels[s * pool..(s + 1) * pool];
        let r = &residual[s * DIM..(s + 1) * DIM];
        for (t, v) in total.iter_mut().zip(r) {
            *t += v;
        }
        for (c, split) in candidates.iter().enumerate() {
            if p[split.a as usize] - p[split.b as usize] > split.threshold {
                counts[c] += 1;
                for (l, v) in left[c].iter_mut().zip(r) {
                    *l += v;
                }
            }
        }
    }
    Sums {
        total,
        left,
        counts,
    }
}
