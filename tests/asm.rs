//! The ASM stage: shape model, model file, and search on an image with a known answer.

use facetrace::eval::metrics::nme;
use facetrace::gray::GrayImage;
use facetrace::landmarks::asm::local::LocalOptions;
use facetrace::landmarks::asm::regression::{Descriptor, Pyramid, Stage};
use facetrace::landmarks::asm::shape_model::{align, procrustes, ShapeModel};
use facetrace::landmarks::asm::train::TrainOptions;
use facetrace::landmarks::asm::{search, AsmModel, Mirror, SearchOptions};
use facetrace::shape::{parse_pts, Shape, N_POINTS};
use facetrace::Error;
use glam::Vec2;
use std::path::Path;

static MEAN_FACE_PNG: &[u8] = include_bytes!("../assets/meanface.png");
static MEAN_FACE_PTS: &str = include_str!("../assets/meanface.pts");

fn mean_face() -> (GrayImage, Shape) {
    let img = image::load_from_memory(MEAN_FACE_PNG).unwrap().to_luma8();
    let shape = parse_pts(MEAN_FACE_PTS, Path::new("meanface.pts")).unwrap();
    (GrayImage::from_luma8(&img), shape)
}

/// A deterministic jitter so the shapes differ without a random-number crate.
fn jittered(base: &Shape, seed: usize, amount: f32) -> Shape {
    let mut s = *base;
    for i in 0..N_POINTS {
        let h = ((i * 7919 + seed * 104_729) % 1000) as f32 / 1000.0 - 0.5;
        let g = ((i * 6007 + seed * 15_485_863) % 1000) as f32 / 1000.0 - 0.5;
        s[i] += Vec2::new(h, g) * amount;
    }
    s
}

#[test]
fn procrustes_is_invariant_to_a_similarity_transform() {
    let model = AsmModel::default_model();
    let base = model.shape.mean.transformed(300.0, 0.0, Vec2::ZERO);
    let shapes: Vec<Shape> = (0..12).map(|k| jittered(&base, k, 6.0)).collect();
    let moved: Vec<Shape> = shapes
        .iter()
        .enumerate()
        .map(|(k, s)| {
            s.transformed(
                0.5 + 0.2 * k as f32,
                0.3 * k as f32 - 1.0,
                Vec2::new(40.0 * k as f32, -7.0),
            )
        })
        .collect();
    let (a, mean_a) = procrustes(&shapes).unwrap();
    let (b, mean_b) = procrustes(&moved).unwrap();
    // The aligned shapes agree up to one common similarity.
    let common = align(&mean_b, &mean_a, None);
    for (x, y) in a.iter().zip(&b) {
        assert!(common.apply_shape(y).mean_distance(x) < 1e-4 * x.rms_radius().max(1e-3));
    }
}

#[test]
fn pca_reconstructs_a_training_shape() {
    let model = AsmModel::default_model();
    let base = model.shape.mean;
    let shapes: Vec<Shape> = (0..40)
        .map(|k| {
            // Two modes of variation: a mouth opening and a head turn.
            let mut s = base;
            let open = (k as f32 * 0.7).sin() * 0.01;
            let turn = (k as f32 * 1.3).cos() * 0.01;
            for i in 48..68 {
                s[i].y += open * (s[i].y - base[57].y).signum();
            }
            for i in 0..N_POINTS {
                s[i].x += turn * (1.0 - s[i].x.abs() * 5.0);
            }
            s
        })
        .collect();
    let (aligned, mean) = procrustes(&shapes).unwrap();
    let (pca, shares) = ShapeModel::train(&aligned, &mean, 0.999).unwrap();
    assert!(
        pca.modes.len() <= 4,
        "two modes of variation need few PCA modes, got {}",
        pca.modes.len()
    );
    assert!(shares[0] > 0.3);
    let x = aligned[7];
    let b = pca.parameters(&x);
    let back = pca.instance(&b);
    assert!(
        back.mean_distance(&x) < 1e-3 * x.rms_radius(),
        "{}",
        back.mean_distance(&x)
    );
}

#[test]
fn shipped_model_loads_and_round_trips() {
    let model = AsmModel::default_model();
    assert_eq!(model.config.levels, 3);
    assert_eq!(model.profiles.len(), 3);
    assert!(model.cascade.is_some() && model.forest.is_some());
    assert!(model.provenance.contains("300w"), "{}", model.provenance);
    let bytes = model.to_bytes();
    let back = AsmModel::from_bytes(&bytes, Path::new("copy.ftasm")).unwrap();
    assert_eq!(back, model);
}

/// Where the shipped model's cascade begins in its file: its length without the cascade and the
/// trees, less their two zero counts and the mirror shift.
fn cascade_offset(model: &AsmModel) -> usize {
    let bare = AsmModel {
        cascade: None,
        forest: None,
        ..model.clone()
    };
    bare.to_bytes().len() - 12
}

#[test]
fn version_3_models_read_as_two_by_two_cells_and_odd_layouts_are_rejected() {
    let model = AsmModel::default_model();
    let bytes = model.to_bytes();
    // The cascade's stage count, then (since version 4) its cells.
    let at = cascade_offset(&model) + 4;
    let cells = u32::from_le_bytes(bytes[at..at + 4].try_into().unwrap());
    assert_eq!(
        cells as usize,
        model.cascade.as_ref().unwrap().descriptor.cells
    );

    // A version-3 file of a 2 x 2 cascade of full rank: the same bytes without the cells and
    // rank fields.
    let mut quarters = model.clone();
    let c = quarters.cascade.as_mut().unwrap();
    c.descriptor = Descriptor::QUARTERS;
    // Version 3 and 4 files have no local step.
    c.local = None;
    for st in &mut c.stages {
        let mut weights = st.weights();
        weights.resize(Descriptor::QUARTERS.rows() * 136, 3);
        *st = Stage::new(st.spacing, &weights, vec![1e-3; 136], None, st.bias.clone());
    }
    // Files before version 6 have no mirror shift.
    quarters.mirror_shift = 0.0;
    let v5 = as_version_5(&quarters.to_bytes());
    let v4 = without_local_count(&quarters, &v5);
    let mut v3 = [&v4[..at], &v4[at + 8..]].concat();
    v3[8..12].copy_from_slice(&3u32.to_le_bytes());
    let back = AsmModel::from_bytes(&v3, Path::new("old.ftasm")).unwrap();
    assert_eq!(back, quarters);

    let mut odd = bytes.clone();
    odd[at..at + 4].copy_from_slice(&7u32.to_le_bytes());
    let err = AsmModel::from_bytes(&odd, Path::new("odd.ftasm")).unwrap_err();
    assert!(err.to_string().contains("7 x 7 cells"), "{err}");

    let mut wide = bytes.clone();
    wide[at + 4..at + 8].copy_from_slice(&137u32.to_le_bytes());
    let err = AsmModel::from_bytes(&wide, Path::new("wide.ftasm")).unwrap_err();
    assert!(err.to_string().contains("regression rank 137"), "{err}");
}

/// Where a model's local step begins in its file (its count of spacings): before the trees'
/// part (the model's bytes without the trees, less their zero count and the mirror shift) and
/// the local step's own bytes.
fn local_offset(model: &AsmModel) -> usize {
    let bare = AsmModel {
        forest: None,
        ..model.clone()
    };
    let local = model.cascade.as_ref().and_then(|c| c.local.as_ref());
    let own = local.map_or(4, |l| 4 + 4 * (l.spacings.len() + l.weights.len()));
    bare.to_bytes().len() - 8 - own
}

/// `bytes` (a file of this version) as version 5 wrote it: without the mirror shift at its end.
fn as_version_5(bytes: &[u8]) -> Vec<u8> {
    let mut v5 = bytes[..bytes.len() - 4].to_vec();
    v5[8..12].copy_from_slice(&5u32.to_le_bytes());
    v5
}

/// `bytes` (a version-5 file of `model`, whose cascade has no local step) as version 4 wrote
/// it: without the local step's zero count.
fn without_local_count(model: &AsmModel, bytes: &[u8]) -> Vec<u8> {
    let at = local_offset(model);
    assert_eq!(bytes[at..at + 4], [0; 4]);
    let mut v4 = [&bytes[..at], &bytes[at + 4..]].concat();
    v4[8..12].copy_from_slice(&4u32.to_le_bytes());
    v4
}

#[test]
fn the_shipped_cascade_ends_with_its_local_step_and_version_4_files_read_without_one() {
    let model = AsmModel::default_model();
    let c = model.cascade.as_ref().unwrap();
    let local = c
        .local
        .as_ref()
        .expect("the shipped cascade has its local step");
    assert_eq!(local.spacings, LocalOptions::default().spacings);
    assert_eq!(c.steps(), c.stages.len() + 1);

    let mut bare = model.clone();
    bare.cascade.as_mut().unwrap().local = None;
    bare.mirror_shift = 0.0;
    let v4 = without_local_count(&bare, &as_version_5(&bare.to_bytes()));
    let back = AsmModel::from_bytes(&v4, Path::new("v4.ftasm")).unwrap();
    assert_eq!(back, bare);

    // A spacing of 0, and the local step's weights cut short.
    let bytes = model.to_bytes();
    let at = local_offset(&model) + 4;
    let mut zero = bytes.clone();
    zero[at..at + 4].copy_from_slice(&0f32.to_le_bytes());
    let err = AsmModel::from_bytes(&zero, Path::new("zero.ftasm")).unwrap_err();
    assert!(err.to_string().contains("local step spacing 0"), "{err}");
    let cut = &bytes[..at + 4 * local.spacings.len() + 100];
    let err = AsmModel::from_bytes(cut, Path::new("cut.ftasm")).unwrap_err();
    assert!(err.to_string().contains("truncated"), "{err}");
}

#[test]
fn the_shipped_model_keeps_its_mirror_shift_and_older_files_read_without_one() {
    let model = AsmModel::default_model();
    assert_eq!(model.mirror_shift, TrainOptions::default().mirror_shift);
    assert!(model.mirror_shift > 0.0);
    // Mirroring about the annotation axis twice is the identity, and a point's mirror lies the
    // shift right of its geometric mirror,
    // scaled to the face's size.
    let s = model
        .shape
        .mean
        .transformed(80.0 / model.shape.mean.rms_radius(), 0.0, Vec2::ZERO);
    let axis = model.annotation_axis(100.0, &s);
    assert!(s.mirrored(axis).mirrored(axis).mean_distance(&s) < 1e-4);
    let (p, q) = (s.mirrored(100.0), s.mirrored(axis));
    let shift = model.mirror_shift * 80.0 / 50.0;
    assert!((q.0[30].x - p.0[30].x - shift).abs() < 1e-3);

    let bytes = model.to_bytes();
    let old = AsmModel::from_bytes(&as_version_5(&bytes), Path::new("v5.ftasm")).unwrap();
    assert_eq!(old.mirror_shift, 0.0);
    assert_eq!(
        AsmModel {
            mirror_shift: model.mirror_shift,
            ..old
        },
        model
    );

    let mut far = bytes.clone();
    let end = far.len();
    far[end - 4..].copy_from_slice(&20f32.to_le_bytes());
    let err = AsmModel::from_bytes(&far, Path::new("far.ftasm")).unwrap_err();
    assert!(
        err.to_string().contains("mirror shift 20 frame px"),
        "{err}"
    );
}

#[test]
fn the_local_step_moves_each_landmark_back_to_its_place_on_the_mean_face() {
    let model = AsmModel::default_model();
    let c = model.cascade.as_ref().unwrap();
    let (img, truth) = moved_mean_face(1.0, 0.05, Vec2::new(3.0, -2.0));
    let pyr = Pyramid::new(&img);
    // The step alone, from the truth with every point moved its own way by up to 2 px (the
    // eyes 105 px apart): measured 1.65 % -> 1.03 %.
    let moved = jittered(&truth, 3, 4.0);
    let after = c.run_stages(&pyr, &moved, c.stages.len().., &mut |_, _, _| {});
    let (before, after) = (nme(&moved, &truth), nme(&after, &truth));
    assert!(
        after < 0.75 * before,
        "the local step alone: {before:.4} -> {after:.4}"
    );

    // The whole search with and without it, from the landmarks' box: on this blurred average
    // face the step no longer pays (measured 1.55 % against 1.52 %; before the mirror shift
    // 1.99 % against 2.01 %), so it is held to the search's accuracy, not to a gain.
    let mut bare = model.clone();
    bare.cascade.as_mut().unwrap().local = None;
    let (min, max) = truth.bbox();
    let init = model.shape_in_bbox(min, max);
    let opts = SearchOptions::default();
    let with = nme(&search(&model, &img, &init, &opts).shape, &truth);
    let without = nme(&search(&bare, &img, &init, &opts).shape, &truth);
    assert!(
        with < 0.017 && with < without + 0.001,
        "with the local step {with:.4}, without {without:.4}"
    );
}

#[test]
fn bad_model_files_are_rejected_with_a_clear_message() {
    let bytes = AsmModel::default_model().to_bytes();
    let check = |data: &[u8], expect: &str| match AsmModel::from_bytes(data, Path::new("m.ftasm")) {
        Err(e @ Error::Model { .. }) => {
            let msg = e.to_string();
            assert!(msg.contains("m.ftasm") && msg.contains(expect), "{msg}");
        }
        other => panic!("expected a model error, got {:?}", other.map(|_| ())),
    };
    check(b"", "empty file");
    check(b"PNG\x89 not a model at all", "wrong magic");
    check(&bytes[..bytes.len() / 2], "truncated");
    check(&bytes[..40], "truncated");
    let mut version = bytes.clone();
    version[8] = 99;
    check(&version, "format version 99");
    let mut extra = bytes.clone();
    extra.extend_from_slice(&[0, 0, 0, 0]);
    check(&extra, "unexpected bytes");
    let mut nan = bytes.clone();
    // The last tree ends with its leaves' scales (f32) and then their 8-bit updates.
    use facetrace::landmarks::asm::trees::LEAVES;
    let at = nan.len() - LEAVES * 136 - 4 * LEAVES;
    nan[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    check(&nan, "non-finite");
}

/// The mean face moved by a similarity: an image whose landmarks are known exactly.
fn moved_mean_face(scale: f32, angle: f32, shift: Vec2) -> (GrayImage, Shape) {
    let (img, shape) = mean_face();
    let c = Vec2::splat(0.5 * img.width as f32);
    let fwd = |p: Vec2| Vec2::from_angle(angle).rotate(p - c) * scale + c + shift;
    let inv = |q: Vec2| Vec2::from_angle(-angle).rotate(q - c - shift) / scale + c;
    let mut out = GrayImage::new(img.width, img.height);
    for y in 0..img.height {
        for x in 0..img.width {
            out.data[y * img.width + x] = img.sample(inv(Vec2::new(x as f32, y as f32)));
        }
    }
    let mut s = shape;
    for p in s.0.iter_mut() {
        *p = fwd(*p);
    }
    (out, s)
}

#[test]
fn search_converges_on_a_moved_mean_face_from_a_displaced_start() {
    let model = AsmModel::default_model();
    for (scale, angle, shift) in [
        (1.0, 0.0, Vec2::ZERO),
        (0.9, 0.12, Vec2::new(6.0, -4.0)),
        (1.1, -0.1, Vec2::new(-5.0, 3.0)),
    ] {
        let (img, truth) = moved_mean_face(scale, angle, shift);
        // Start from the mean shape displaced by 6 % of the face size and 5 % in scale.
        let r = truth.rms_radius();
        let (min, max) = truth.bbox();
        let start = model.shape_in_bbox(min, max);
        let c = start.centroid();
        let mut init = start;
        for p in init.0.iter_mut() {
            *p = (*p - c) * 1.05 + c + Vec2::new(0.06 * r, -0.04 * r);
        }
        let before = nme(&init, &truth);
        // The mean face is blurrier than any photo, so the bounds are looser than on real
        // faces; measured: the regression lands at about 4.2 %, the profile search at 5-8 %.
        for (name, opts, ratio, bound) in [
            ("default", SearchOptions::default(), 0.6, 0.05),
            ("profiles", SearchOptions::profiles(), 0.9, 0.085),
        ] {
            let found = search(&model, &img, &init, &opts);
            let after = nme(&found.shape, &truth);
            assert!(
                after < ratio * before && after < bound,
                "{name}: NME {before:.3} -> {after:.3}"
            );
        }
    }
}

#[test]
fn a_mirror_averaged_search_gives_the_mirror_image_of_its_result_on_the_mirror_image() {
    let model = AsmModel::default_model();
    let (img, truth) = moved_mean_face(0.9, 0.12, Vec2::new(6.0, -4.0));
    let (min, max) = truth.bbox();
    let init = model.shape_in_bbox(min, max);
    let (axis, flipped) = (img.mirror_axis(), img.mirrored());
    // Mirrored back by the model's annotation convention, as the averaged searches do.
    let in_mirror = |opts: &SearchOptions| {
        let found = search(&model, &flipped, &init.mirrored(axis), opts).shape;
        found.mirrored(model.annotation_axis(axis, &found))
    };
    for mode in [SearchOptions::default(), SearchOptions::trees()] {
        let with = |mirror| SearchOptions {
            mirror,
            ..mode.clone()
        };
        let (plain, first, averaged) = (
            with(Mirror::Off),
            with(Mirror::FirstStage),
            with(Mirror::Whole),
        );
        // A single search leans one way: its result on the mirror image, mirrored back, is
        // not its result (measured: 0.74 px apart with the cascade, 0.67 px with the trees; with
        // the first stage averaged 0.59 and 0.57 px).
        let leaning = search(&model, &img, &init, &plain)
            .shape
            .mean_distance(&in_mirror(&plain));
        let found = search(&model, &img, &init, &averaged);
        let apart = found.shape.mean_distance(&in_mirror(&averaged));
        // The first stage averaged (the default) takes out part of the leaning.
        let first_apart = search(&model, &img, &init, &first)
            .shape
            .mean_distance(&in_mirror(&first));
        eprintln!(
            "a single search {leaning:.4} px, first stage averaged {first_apart:.4} px, \
             mirror-averaged {apart:.6} px apart"
        );
        assert!(leaning > 0.3, "{leaning}");
        assert!(first_apart < leaning, "{first_apart} {leaning}");
        assert!(apart < 1e-3, "{apart}");
        assert!(nme(&found.shape, &truth) < 0.05);
        assert!(found.profile_cost.is_finite() && found.shape_cost.is_finite());
    }
}

/// The mean face on the shipped 3D head, turned by `yaw_deg` (the synthetic clip's renderer,
/// no expression), searched from the mean shape in the landmarks' box: the NME per mode.
/// The bound on the NME at ±40° yaw. Measured with the shipped model, the first stage averaged
/// with the mirror image's and the local step: 3.00 % at +40°, 2.97 % at −40° (with the trees
/// 2.99 %, 2.80 %; before the local step 3.13 %, 3.25 %, with the trees 3.23 %, 3.24 %; a
/// single search 3.23 %, 3.20 %; six stages before 3.57 %, 3.36 %; the 2 x 2 cells 4.19 %, 3.11 %; five cascade
/// stages 4.37 %, 3.46 %; before the turned training faces 4.25 %, 3.37 %); the far
/// contour is hidden there, and the truth keeps its 3D point where the 300-W annotation (and so
/// the model) puts it on the silhouette.
const BOUND40: f32 = 0.04;

fn turned_mean_face_nme(yaw_deg: f32, opts: &SearchOptions) -> f32 {
    use facetrace::eval::synth::{Synth, SynthOptions};
    let synth = Synth::new(SynthOptions {
        frames: 200,
        pose_amplitude_deg: [yaw_deg.abs(), 0.0, 0.0],
        expressions: false,
        lighting_change: false,
        ..SynthOptions::default()
    })
    .unwrap();
    // The frame of the 8 s head path turned furthest toward the sign of `yaw_deg`.
    let yaw = |t: usize| yaw_deg.signum() * synth.truth(t).pose.angles_deg[1];
    let t = (0..200).max_by(|&a, &b| yaw(a).total_cmp(&yaw(b))).unwrap();
    let (frame, truth) = synth.frame(t);
    assert!(yaw(t) > yaw_deg.abs() - 0.5, "frame {t} turned {}°", yaw(t));
    let want = truth.landmarks.expect("the face is in view");
    let model = AsmModel::default_model();
    let (min, max) = want.bbox();
    let init = model.shape_in_bbox(min, max);
    nme(&search(&model, &frame.gray(), &init, opts).shape, &want)
}

/// Asserts `nme_at(yaw, mode)` under `bound` at ±40° for the cascade and with the trees.
fn found_at_40_degrees_either_way(nme_at: fn(f32, &SearchOptions) -> f32, bound: f32) {
    for yaw in [40.0, -40.0] {
        let cascade = nme_at(yaw, &SearchOptions::default());
        let trees = nme_at(yaw, &SearchOptions::trees());
        eprintln!(
            "yaw {yaw}°: NME {:.2} % (with the trees: {:.2} %)",
            100.0 * cascade,
            100.0 * trees
        );
        assert!(cascade < bound && trees < bound, "yaw {yaw}°");
    }
}

#[test]
fn the_shipped_model_finds_a_face_turned_40_degrees_either_way() {
    found_at_40_degrees_either_way(turned_mean_face_nme, BOUND40);
}

// Faces turned in 3D, the training faces of `turn-faces`.

use facetrace::landmarks::asm::turn::{fit_photo, turn, TurnOptions};

fn rms_px(a: &Shape, b: &Shape) -> f32 {
    let s: f32 = (0..N_POINTS).map(|i| (a[i] - b[i]).length_squared()).sum();
    (s / N_POINTS as f32).sqrt()
}

#[test]
fn a_face_turned_to_its_own_yaw_comes_back_as_it_was() {
    let model = facetrace::face3d::default_model();
    let (img, shape) = facetrace::eval::meanface::embedded();
    let opts = TurnOptions::default();
    let fitted = fit_photo(&model, img.dimensions(), &shape, &opts).unwrap();
    let same = turn(&fitted, &img, &shape, fitted.yaw_deg(), &opts)
        .unwrap()
        .unwrap();
    // The landmarks are the 3D fit's, so they sit within its residual of the annotation.
    let moved = rms_px(&same.shape, &shape);
    assert!(moved < 2.0, "landmarks moved {moved} px RMS");
    assert!(!same.slid.iter().any(|&s| s), "{:?}", same.slid);
    let diff = mean_abs_diff(&same.image, &img);
    assert!(
        diff < 6.0,
        "picture changed by {diff} grey levels on average"
    );
}

fn mean_abs_diff(a: &image::RgbImage, b: &image::RgbImage) -> f32 {
    let s: u64 = a
        .as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(&x, &y)| x.abs_diff(y) as u64)
        .sum();
    s as f32 / a.as_raw().len() as f32
}

#[test]
fn a_turn_hides_the_far_contour_on_the_silhouette_and_moves_the_surroundings_smoothly() {
    let model = facetrace::face3d::default_model();
    let (img, shape) = facetrace::eval::meanface::embedded();
    let opts = TurnOptions::default();
    let fitted = fit_photo(&model, img.dimensions(), &shape, &opts).unwrap();
    for yaw in [35.0f32, -35.0] {
        let t = turn(&fitted, &img, &shape, yaw, &opts).unwrap().unwrap();
        assert!(t.shape.is_finite());
        let slid: Vec<usize> = (0..N_POINTS).filter(|&i| t.slid[i]).collect();
        // Only jaw points slide, and only on one side: the one turned away.
        assert!(slid.len() >= 2, "yaw {yaw}: slid {slid:?}");
        assert!(
            slid.iter().all(|&i| i < 8) || slid.iter().all(|&i| (9..=16).contains(&i)),
            "yaw {yaw}: slid {slid:?}"
        );
        // A point that slid lies nearer the nose (in x) than the jaw point next to it further out.
        let nose = t.shape[30].x;
        for &i in &slid {
            let outer = if i < 8 {
                i.saturating_sub(1)
            } else {
                (i + 1).min(16)
            };
            if outer != i && !t.slid[outer] {
                assert!((t.shape[i].x - nose).abs() <= (t.shape[outer].x - nose).abs() + 1.0);
            }
        }
        // The picture's corners, far from the face, are the photo's.
        for (x, y) in [(0, 0), (255, 0), (0, 255), (255, 255)] {
            let (a, b) = (t.image.get_pixel(x, y).0, img.get_pixel(x, y).0);
            assert!(
                (0..3).all(|c| a[c].abs_diff(b[c]) <= 12),
                "yaw {yaw}: corner ({x}, {y}) {a:?} against {b:?}"
            );
        }
    }
    // Too far from the photo's own yaw: not made.
    assert!(turn(&fitted, &img, &shape, 70.0, &opts).unwrap().is_none());
}

/// The NME of the shipped model on the embedded mean face turned by [`turn`] to `yaw_deg`,
/// searched from the mean shape in the turned landmarks' box; the truth's contour follows
/// 300-W's convention (on the silhouette where the turn hides it).
fn mean_face_turned_in_3d_nme(yaw_deg: f32, opts: &SearchOptions) -> f32 {
    let model3d = facetrace::face3d::default_model();
    let (img, shape) = facetrace::eval::meanface::embedded();
    let opts3d = TurnOptions {
        max_turn_deg: 45.0,
        ..TurnOptions::default()
    };
    let fitted = fit_photo(&model3d, img.dimensions(), &shape, &opts3d).unwrap();
    let t = turn(&fitted, &img, &shape, yaw_deg, &opts3d)
        .unwrap()
        .unwrap();
    let gray = GrayImage::from_luma8(&image::DynamicImage::ImageRgb8(t.image).to_luma8());
    let model = AsmModel::default_model();
    let (min, max) = t.shape.bbox();
    let init = model.shape_in_bbox(min, max);
    nme(&search(&model, &gray, &init, opts).shape, &t.shape)
}

/// The bound at ±40°. Measured with the shipped model (trained with faces turned to 30° by
/// `turn-faces`; the mean face is not among them), the first stage averaged with the mirror
/// image's, and the local step: 2.26 % at +40°, 2.08 % at −40° (with the trees 2.27 %, 2.15 %;
/// before the local step 2.37 %, 2.07 %, with the trees 2.36 %, 2.20 %; a single search
/// 2.31 %, 2.08 %; six stages before 2.56 %, 2.57 %; the 2 x 2 cells 3.40 %, 2.55 %; five cascade stages 2.86 %, 2.76 %);
/// the model trained on the 300-W photos alone: 6.62 %, 4.84 % (6.15 %, 5.38 %).
const BOUND_TURNED_IN_3D: f32 = 0.03;

#[test]
fn the_shipped_model_finds_the_mean_face_turned_in_3d_to_40_degrees_either_way() {
    found_at_40_degrees_either_way(mean_face_turned_in_3d_nme, BOUND_TURNED_IN_3D);
}
