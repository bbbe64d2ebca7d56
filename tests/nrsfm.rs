//! Non-rigid structure from motion and the 3D model file, on synthetic data with known truth
//! (no ../shared data needed).

use facetrace::bases::{self, synthetic, Measurements, Method, Options, PaperCompletion};
use facetrace::face3d::{default_model, FaceModel3d, Shape3};
use facetrace::shape::{Shape, MIRROR, N_POINTS, SKULL_POINTS};
use facetrace::Error;
use glam::{Vec2, Vec3};

fn rigid_model() -> FaceModel3d {
    let m = default_model();
    FaceModel3d {
        mean: m.mean,
        bases: vec![],
        variances: vec![],
        provenance: "test".into(),
    }
}

/// The default mean face with two hand-made deformations, each an affine displacement field
/// on part of the face (so that, like a real deformation, it has rank 3 in 3D): a jaw drop on
/// the jaw, chin and lower lip, and a smile on the mouth.
fn two_basis_model() -> FaceModel3d {
    let mean = default_model().mean;
    let field = |points: &[usize], a: [[f32; 3]; 3], t: Vec3| {
        let mut b = [Vec3::ZERO; N_POINTS];
        let a = glam::Mat3::from_cols_array_2d(&a).transpose();
        for &j in points {
            b[j] = a * mean[j] + t;
        }
        b
    };
    let jaw_pts: Vec<usize> = (3..=13).chain(55..=59).chain(64..=67).collect();
    let jaw = field(
        &jaw_pts,
        [[0.05, 0.0, 0.02], [0.0, 0.1, 0.1], [0.03, -0.15, 0.05]],
        Vec3::new(0.0, 0.8, 0.2),
    );
    let mouth_pts: Vec<usize> = (48..=67).collect();
    let smile = field(
        &mouth_pts,
        [[0.25, 0.02, 0.0], [0.05, -0.1, 0.05], [0.1, 0.0, 0.1]],
        Vec3::new(0.0, -0.3, 0.2),
    );
    FaceModel3d {
        mean,
        bases: vec![jaw, smile],
        variances: vec![0.5, 0.5],
        provenance: "test".into(),
    }
}

fn recovered_shapes(rec: &bases::Reconstruction) -> Vec<Shape3> {
    (0..rec.frames.len()).map(|i| rec.frame_shape(i)).collect()
}

#[test]
fn rigid_shape_is_recovered_exactly_under_random_rotations() {
    let model = rigid_model();
    let syn = synthetic::sequence(&model, 40, 0, 0.0, 11);
    let w = Measurements::from_shapes(&syn.shapes).unwrap();
    for method in [Method::Paper, Method::Robust] {
        let rec = bases::factorize(&w, 0, method, &mut |_| {}).unwrap();
        let s = bases::score(&rec, &syn.truth, &syn.rotations);
        // f32 input: numerical precision is about 1e-6 relative.
        assert!(s.e3d < 1e-4, "{method}: e3D {}", s.e3d);
        assert!(
            s.rotation_deg < 0.01,
            "{method}: pose error {}°",
            s.rotation_deg
        );
        assert!(
            rec.diagnostics.reprojection_rms_px < 1e-3,
            "{method}: {:?}",
            rec.diagnostics
        );
        // Metric scale: the (rigid) eye-corner distance is 9 cm.
        let eye = rec.model.mean[36].distance(rec.model.mean[45]);
        assert!((eye - 9.0).abs() < 1e-3, "{method}: eye distance {eye}");
        // Facing the camera: the nose tip is nearer than the centroid.
        assert!(
            rec.model.mean[30].z < -1.0,
            "{method}: nose z {}",
            rec.model.mean[30].z
        );
    }
}

#[test]
fn reconstruction_is_in_the_upright_frontal_frame() {
    // The truth in an arbitrary frame (pitched, turned, rolled): the model frame comes from the
    // shape alone, not from the input.
    let turn = glam::Mat3::from_euler(glam::EulerRot::XYZ, 0.4, -0.3, 0.2);
    let mut model = rigid_model();
    model.mean = model.mean.map(|p| turn * p);
    let syn = synthetic::sequence(&model, 40, 0, 0.0, 11);
    let w = Measurements::from_shapes(&syn.shapes).unwrap();
    for method in [Method::Paper, Method::Robust] {
        let s = bases::factorize(&w, 0, method, &mut |_| {})
            .unwrap()
            .model
            .mean;
        // The default mean is left-right symmetric: x = 0 is its mirror plane.
        for (j, &mj) in MIRROR.iter().enumerate() {
            let d = s[j] - Vec3::new(-s[mj].x, s[mj].y, s[mj].z);
            assert!(
                d.length() < 1e-3,
                "{method}: point {j} vs its mirror {mj}: {d}"
            );
        }
        // The eye corners' and mouth corners' centres lie in one plane facing the camera.
        let centre = |pts: &[usize]| pts.iter().map(|&j| s[j]).sum::<Vec3>() / pts.len() as f32;
        let down = centre(&[48, 54]) - centre(&[36, 39, 42, 45]);
        assert!(
            down.y > 4.0 && down.x.abs() < 1e-3 && down.z.abs() < 1e-3,
            "{method}: eyes to mouth {down}"
        );
    }
}

#[test]
fn non_rigid_sequence_from_two_known_bases_is_recovered() {
    let model = two_basis_model();
    let syn = synthetic::sequence(&model, 200, 2, 0.0, 5);
    let w = Measurements::from_shapes(&syn.shapes).unwrap();
    let paper = bases::factorize(&w, 2, Method::Paper, &mut |_| {}).unwrap();
    let sp = bases::score(&paper, &syn.truth, &syn.rotations);
    assert!(sp.e3d < 1e-3 && sp.rotation_deg < 0.1, "paper: {sp:?}");
    let robust = bases::factorize(&w, 2, Method::Robust, &mut |_| {}).unwrap();
    let sr = bases::score(&robust, &syn.truth, &syn.rotations);
    // Noise-free, EM stops at the default tolerance after 7 iterations with about 0.4° of pose
    // error: the images hardly tell a turn of the head from a deformation (iterating on drifts
    // along that trade, to about 1° after 1,000 iterations).
    assert!(sr.e3d < 0.01 && sr.rotation_deg < 1.0, "robust: {sr:?}");
    // Without the bases the same data is clearly worse: the deformation is really there.
    let rigid = bases::factorize(&w, 0, Method::Robust, &mut |_| {}).unwrap();
    let s0 = bases::score(&rigid, &syn.truth, &syn.rotations);
    assert!(
        s0.e3d > 3.0 * sr.e3d.max(1e-3),
        "rigid {s0:?} vs robust {sr:?}"
    );
    // Two bases span the deformation: the variance shares sum to 1, largest first.
    for rec in [&paper, &robust] {
        let share = &rec.diagnostics.variance_share;
        assert_eq!(share.len(), 2);
        assert!((share.iter().sum::<f64>() - 1.0).abs() < 1e-9 && share[0] >= share[1]);
        assert!(rec.model.variances[0] >= rec.model.variances[1]);
    }
    // The per-frame shapes are a linear model: recovered shapes have the truth's e3D.
    let e =
        facetrace::eval::metrics::mean_e3d(syn.truth.iter().zip(recovered_shapes(&paper).iter()));
    assert!((e - sp.e3d).abs() < 1e-6);
}

/// Speech-like data with known truth: 300 weak-perspective views (14 px/cm, σ = 0.5 px) of the
/// default mean face under smooth head motion, with 8 deformations, each a small turn of one
/// part of the face (jaw, mouth, a brow, a lid...) about a pivot of its own, zero on the skull
/// points, and each on a third of the time.
fn speech_like_sequence() -> synthetic::Synthetic {
    let mean = default_model().mean;
    let regions: [Vec<usize>; 8] = [
        (3..=13).chain(55..=59).chain(64..=67).collect(),
        (48..=67).collect(),
        (17..=21).collect(),
        (22..=26).collect(),
        vec![37, 38, 40, 41],
        vec![43, 44, 46, 47],
        (31..=35).chain(48..=54).collect(),
        (2..=14).collect(),
    ];
    let mut rng = facetrace::eval::ict::Rng::new(3);
    let mut gaussian3 = || {
        Vec3::new(
            rng.gaussian() as f32,
            rng.gaussian() as f32,
            rng.gaussian() as f32,
        )
    };
    let mut bases = Vec::new();
    for region in &regions {
        let axis = gaussian3().normalize();
        let centre = region.iter().map(|&j| mean[j]).sum::<Vec3>() / region.len() as f32;
        let pivot = centre + 3.0 * gaussian3();
        let shift = 0.3 * gaussian3();
        let mut b = [Vec3::ZERO; N_POINTS];
        for &j in region.iter().filter(|j| !SKULL_POINTS.contains(j)) {
            b[j] = 0.15 * axis.cross(mean[j] - pivot) + shift;
        }
        bases.push(b);
    }
    let model = FaceModel3d {
        mean,
        variances: vec![1.0; bases.len()],
        bases,
        provenance: "test".into(),
    };
    let mut rng = facetrace::eval::ict::Rng::new(4);
    let waves: Vec<(f64, f64)> = (0..model.num_bases())
        .map(|_| {
            (
                30.0 + 60.0 * rng.uniform(),
                std::f64::consts::TAU * rng.uniform(),
            )
        })
        .collect();
    let mut out = synthetic::Synthetic {
        shapes: vec![],
        truth: vec![],
        rotations: vec![],
        coefficients: vec![],
    };
    for f in 0..300 {
        let wave =
            |period: f64, phase: f64| (std::f64::consts::TAU * f as f64 / period + phase).sin();
        let yaw = 30.0 * wave(120.0, 0.0);
        let r = facetrace::pose::rotation_deg(15.0 * wave(90.0, 1.0), yaw, 8.0 * wave(150.0, 2.0))
            .as_mat3();
        let coeffs: Vec<f32> = waves
            .iter()
            .map(|&(period, phase)| (1.5 * (wave(period, phase) - 0.3)).max(0.0) as f32)
            .collect();
        let truth = model.shape(&coeffs);
        let c = truth.iter().copied().sum::<Vec3>() / N_POINTS as f32;
        let mut shape = Shape::default();
        for (o, q) in shape.0.iter_mut().zip(&truth) {
            let p = r * (*q - c);
            let noise = 0.5 * Vec2::new(rng.gaussian() as f32, rng.gaussian() as f32);
            *o = Vec2::new(320.0, 240.0) + 14.0 * Vec2::new(p.x, p.y) + noise;
        }
        out.shapes.push(Some(shape));
        out.truth.push(truth);
        out.rotations.push(r);
        out.coefficients.push(coeffs);
    }
    out
}

/// The turn a basis gives the skull points, linearised: `Σ (sⱼ − s̄) × (bⱼ − b̄)` over them,
/// zero exactly when the least-squares rigid motion of those points under `basis` has no turn.
fn skull_torque(mean: &Shape3, basis: &Shape3) -> (f32, f32) {
    let n = SKULL_POINTS.len() as f32;
    let sbar = SKULL_POINTS.iter().map(|&j| mean[j]).sum::<Vec3>() / n;
    let bbar = SKULL_POINTS.iter().map(|&j| basis[j]).sum::<Vec3>() / n;
    let (mut torque, mut scale) = (Vec3::ZERO, 0.0);
    for &j in &SKULL_POINTS {
        let (s, b) = (mean[j] - sbar, basis[j] - bbar);
        torque += s.cross(b);
        scale += s.length() * b.length();
    }
    (torque.length(), scale)
}

#[test]
fn skull_anchor_gives_the_head_turn_to_the_rotations() {
    // The deformations leave the skull points still, as expressions do. Unanchored, the
    // robust method's bases carry part of the head's turn and its rotations err by 1.5° (0.5°
    // anchored).
    let syn = speech_like_sequence();
    let w = Measurements::from_shapes(&syn.shapes).unwrap();
    let run = |method, skull_anchor| {
        let opts = Options {
            skull_anchor,
            ..Options::default()
        };
        bases::factorize_with(&w, 8, method, &opts, &mut |_| {}).unwrap()
    };
    let (anchored, raw) = (run(Method::Robust, true), run(Method::Robust, false));
    let (sa, sr) = (
        bases::score(&anchored, &syn.truth, &syn.rotations),
        bases::score(&raw, &syn.truth, &syn.rotations),
    );
    assert!(
        sa.rotation_deg < 0.8 && sa.rotation_deg < 0.5 * sr.rotation_deg,
        "anchored {sa:?} vs raw {sr:?}"
    );
    // The same shapes up to each frame's turn: e3D and the reprojection barely change.
    assert!((sa.e3d - sr.e3d).abs() < 1e-3, "{sa:?} vs {sr:?}");
    let (da, dr) = (&anchored.diagnostics, &raw.diagnostics);
    assert!(
        (da.reprojection_rms_px - dr.reprojection_rms_px).abs() < 0.01,
        "{} vs {} px",
        da.reprojection_rms_px,
        dr.reprojection_rms_px
    );
    assert!(da.notes.iter().any(|n| n.starts_with("skull anchor")));
    assert!(!dr.notes.iter().any(|n| n.starts_with("skull anchor")));
    // The anchored bases do not turn the skull points; the raw ones do.
    for (rec, anchored) in [(&anchored, true), (&raw, false)] {
        let worst = rec
            .model
            .bases
            .iter()
            .map(|b| {
                let (torque, scale) = skull_torque(&rec.model.mean, b);
                torque / scale
            })
            .fold(0.0f32, f32::max);
        assert!(
            (worst < 1e-4) == anchored,
            "anchored {anchored}: relative torque {worst}"
        );
    }
    // The paper's method is never anchored.
    assert_eq!(
        run(Method::Paper, true).model,
        run(Method::Paper, false).model
    );
}

#[test]
fn perspective_correction_recovers_a_face_close_to_the_camera() {
    // A 60° camera 640 px wide, the face at 35–46 cm: its depth is a quarter of its distance,
    // far from weak perspective.
    let camera = facetrace::camera::Camera::from_frame_size(640, 480);
    let model = two_basis_model();
    let syn = synthetic::sequence_seen_by(&model, 200, 2, 0.0, 5, Some(&camera));
    let w = Measurements::from_shapes(&syn.shapes).unwrap();
    let weak = bases::factorize(&w, 2, Method::Robust, &mut |_| {}).unwrap();
    let sw = bases::score(&weak, &syn.truth, &syn.rotations);
    let opts = Options {
        camera: Some(camera),
        ..Options::default()
    };
    let mut stages = Vec::new();
    let corrected =
        bases::factorize_with(&w, 2, Method::Robust, &opts, &mut |p| stages.push(p)).unwrap();
    let sc = bases::score(&corrected, &syn.truth, &syn.rotations);
    // Noise-free, about 0.009 and 0.4° (EM stops at its default tolerance).
    assert!(sc.e3d < 0.02 && sc.rotation_deg < 1.0, "corrected: {sc:?}");
    assert!(
        sw.e3d > 3.0 * sc.e3d && sw.rotation_deg > 2.0 * sc.rotation_deg,
        "weak {sw:?} vs corrected {sc:?}"
    );
    // Later passes go on from the previous pass's fit rather than from a rigid start: the
    // factorisations together took fewer iterations than as many rigid starts like the first
    // (noise-free: 83 against 8 x 15).
    let note = corrected.diagnostics.notes.join(" ");
    let errors = note
        .split("uncorrected first: ")
        .nth(1)
        .and_then(|rest| rest.split(" px").next())
        .unwrap_or_default();
    let factorisations = errors.split(", ").count();
    assert!(factorisations >= 4, "{note}");
    assert!(
        corrected.diagnostics.iterations < factorisations * weak.diagnostics.iterations,
        "{} vs {}: {note}",
        corrected.diagnostics.iterations,
        weak.diagnostics.iterations
    );
    assert_eq!(
        corrected.diagnostics.g_fit_residual,
        weak.diagnostics.g_fit_residual
    );
    // The passes are reported, and progress still runs from 0 to 1 in order.
    assert!(note.contains("perspective reprojection RMS"), "{note}");
    assert!(stages.iter().any(|p| p.stage.starts_with("pass 2 of")));
    for p in stages.windows(2) {
        assert!(p[0].fraction <= p[1].fraction + 1e-9, "{p:?}");
    }
    assert_eq!(stages.last().unwrap().fraction, 1.0);
    // Without a camera nothing changes: the paper's weak perspective.
    let again = bases::factorize_with(&w, 2, Method::Robust, &Options::default(), &mut |_| {});
    assert_eq!(again.unwrap(), weak);
}

#[test]
fn mirror_images_follow_their_shapes_and_keep_the_camera_geometry() {
    let camera = facetrace::camera::Camera::from_frame_size(640, 480);
    let model = two_basis_model();
    let mut syn = synthetic::sequence_seen_by(&model, 120, 2, 0.0, 9, Some(&camera));
    syn.shapes[3] = None;
    let both = bases::with_mirror_images(&syn.shapes, Some(camera.cx));
    assert_eq!(both.len(), 2 * syn.shapes.len());
    assert!(both[6].is_none() && both[7].is_none());
    let (s, m) = (both[0].unwrap(), both[1].unwrap());
    assert_eq!(s, syn.shapes[0].unwrap());
    // Left and right swap about the principal point's column; twice is the identity.
    let nose = 30;
    assert!((m.0[nose].x - (2.0 * camera.cx - s.0[nose].x)).abs() < 1e-4);
    assert_eq!(m.0[36].y, s.0[MIRROR[36]].y);
    let twice = bases::with_mirror_images(&[Some(m)], Some(camera.cx))[1].unwrap();
    assert!(twice.0.iter().zip(&s.0).all(|(a, b)| a.distance(*b) < 1e-3));
    // The mirrored scene is seen by the same camera: the corrected factorisation of the pairs
    // still reconstructs this face, whose model is nearly symmetric.
    let w = Measurements::from_shapes(&both).unwrap();
    let opts = Options {
        camera: Some(camera),
        ..Options::default()
    };
    let rec = bases::factorize_with(&w, 2, Method::Robust, &opts, &mut |_| {}).unwrap();
    let originals: Vec<f32> = (0..rec.frames.len())
        .filter(|&i| rec.frames[i].is_multiple_of(2))
        .map(|i| facetrace::eval::metrics::e3d(&syn.truth[rec.frames[i] / 2], &rec.frame_shape(i)))
        .collect();
    let e = originals.iter().sum::<f32>() / originals.len() as f32;
    assert!(e < 0.03, "e3D of the original frames {e}");
}

#[test]
fn a_raised_cancel_flag_stops_either_method() {
    let camera = facetrace::camera::Camera::from_frame_size(640, 480);
    let syn = synthetic::sequence_seen_by(&two_basis_model(), 200, 2, 0.5, 3, Some(&camera));
    let w = Measurements::from_shapes(&syn.shapes).unwrap();
    for method in [Method::Paper, Method::Robust] {
        // Raised before the start, and raised by the first progress report past the start.
        for raise_at in [0.0, 0.1] {
            let opts = Options {
                camera: Some(camera),
                ..Options::default()
            };
            let flag = opts.cancel.clone();
            if raise_at == 0.0 {
                flag.cancel();
            }
            let mut reports_after = 0;
            let r = bases::factorize_with(&w, 2, method, &opts, &mut |p| {
                if flag.is_cancelled() {
                    reports_after += 1;
                } else if p.fraction > raise_at {
                    flag.cancel();
                }
            });
            assert!(
                matches!(r, Err(Error::Cancelled(_))),
                "{method} raised at {raise_at}: {r:?}"
            );
            assert!(
                reports_after <= 2,
                "{method}: {reports_after} reports after"
            );
        }
    }
}

#[test]
fn g_fit_residual_is_near_zero_on_noise_free_data() {
    let model = two_basis_model();
    let syn = synthetic::sequence(&model, 120, 2, 0.0, 9);
    let w = Measurements::from_shapes(&syn.shapes).unwrap();
    let rec = bases::factorize(&w, 2, Method::Paper, &mut |_| {}).unwrap();
    let d = &rec.diagnostics;
    assert_eq!(d.rank, 9);
    assert!(d.g_fit_residual < 1e-5, "{}", d.g_fit_residual);
    // m + 1 = 3 null directions for the completion of G, then a clear gap.
    assert_eq!(d.completion_eigenvalues.len(), 4);
    assert!(
        d.completion_eigenvalues[..3]
            .iter()
            .all(|&v| v.abs() < 1e-7),
        "{:?}",
        d.completion_eigenvalues
    );
    assert!(
        d.completion_eigenvalues[3] > 1e-5,
        "{:?}",
        d.completion_eigenvalues
    );
    // Rank 9 exactly: singular value 10 is at the level of f32 rounding.
    let sv = &d.singular_values;
    assert!(sv[9] < 1e-5 * sv[0] && sv[8] > 1e-3 * sv[0], "{sv:?}");
    // With noise the residual grows.
    let noisy = synthetic::sequence(&model, 120, 2, 1.0, 9);
    let wn = Measurements::from_shapes(&noisy.shapes).unwrap();
    let rn = bases::factorize(&wn, 2, Method::Paper, &mut |_| {}).unwrap();
    assert!(rn.diagnostics.g_fit_residual > 10.0 * d.g_fit_residual);
}

fn expect_invalid(r: facetrace::Result<bases::Reconstruction>, needle: &str) {
    match r {
        Err(Error::Invalid(msg)) => assert!(msg.contains(needle), "{msg}"),
        Err(e) => panic!("expected Invalid containing {needle:?}, got {e}"),
        Ok(_) => panic!("expected an error containing {needle:?}"),
    }
}

fn expect_numeric(r: facetrace::Result<impl std::fmt::Debug>, needle: &str) {
    match r {
        Err(Error::Numeric { msg, .. }) => assert!(msg.contains(needle), "{msg}"),
        Err(e) => panic!("expected Numeric containing {needle:?}, got {e}"),
        Ok(v) => panic!("expected an error containing {needle:?}, got {v:?}"),
    }
}

#[test]
fn rank_and_input_size_errors_are_clear() {
    let model = two_basis_model();
    let syn = synthetic::sequence(&model, 30, 2, 0.0, 3);
    let w = Measurements::from_shapes(&syn.shapes).unwrap();
    // The paper's cap 3(m + 1) ≤ 67.
    expect_invalid(
        bases::factorize(&w, 22, Method::Paper, &mut |_| {}),
        "at most 21 bases",
    );
    // Fewer frames than the method needs.
    expect_invalid(
        bases::factorize(&w, 10, Method::Paper, &mut |_| {}),
        "needs at least 33 frames, got 30",
    );
    let short = Measurements::from_shapes(&syn.shapes[..3]).unwrap();
    expect_invalid(
        bases::factorize(&short, 0, Method::Robust, &mut |_| {}),
        "needs at least 4 frames, got 3",
    );
    expect_invalid(
        bases::factorize_shapes(&[None, None], 0, Method::Robust, &mut |_| {}),
        "got 0",
    );
    // Rigid data cannot support bases in the paper's factorisation: W has rank 3.
    let rigid = synthetic::sequence(&rigid_model(), 30, 0, 0.0, 3);
    let wr = Measurements::from_shapes(&rigid.shapes).unwrap();
    expect_numeric(
        bases::factorize(&wr, 2, Method::Paper, &mut |_| {}),
        "rank below",
    );
    // One view repeated: depth is unobservable.
    let same = vec![rigid.shapes[0]; 10];
    let ws = Measurements::from_shapes(&same).unwrap();
    expect_numeric(
        bases::factorize(&ws, 0, Method::Robust, &mut |_| {}),
        "different head rotations",
    );
    // All points equal, NaN: named by frame.
    let mut shapes = syn.shapes.clone();
    shapes[4] = Some(Shape([Vec2::new(5.0, 5.0); N_POINTS]));
    expect_numeric(
        Measurements::from_shapes(&shapes),
        "frame 4: all 68 points are at the same place",
    );
    let mut shapes = syn.shapes.clone();
    shapes[7].as_mut().unwrap().0[12].y = f32::NAN;
    expect_numeric(Measurements::from_shapes(&shapes), "frame 7: point 12");
}

#[test]
fn lost_frames_are_skipped_and_indexed() {
    let syn = synthetic::sequence(&rigid_model(), 20, 0, 0.0, 4);
    let mut shapes = syn.shapes.clone();
    shapes[3] = None;
    shapes[10] = None;
    let rec = bases::factorize_shapes(&shapes, 0, Method::Robust, &mut |_| {}).unwrap();
    assert_eq!(rec.frames.len(), 18);
    assert!(!rec.frames.contains(&3) && !rec.frames.contains(&10) && rec.frames[3] == 4);
    let s = bases::score(&rec, &syn.truth, &syn.rotations);
    assert!(s.e3d < 1e-4 && s.rotation_deg < 0.01, "{s:?}");
}

#[test]
fn model_file_round_trips() {
    let model = two_basis_model();
    let bytes = model.to_bytes().unwrap();
    assert_eq!(&bytes[..8], b"FTFACE3D");
    assert_eq!(FaceModel3d::from_bytes(&bytes).unwrap(), model);
    let dir = std::env::temp_dir().join(format!("facetrace-nrsfm-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("m.ftb");
    model.save(&path).unwrap();
    assert_eq!(FaceModel3d::load(&path).unwrap(), model);
    let _ = std::fs::remove_dir_all(&dir);
}

fn expect_model_error(bytes: &[u8], needle: &str) {
    match FaceModel3d::from_bytes(bytes) {
        Err(e @ Error::Model { .. }) => {
            let msg = e.to_string();
            assert!(msg.contains(needle), "{msg}");
        }
        Err(e) => panic!("expected a model error containing {needle:?}, got {e}"),
        Ok(_) => panic!("expected a model error containing {needle:?}"),
    }
}

#[test]
fn corrupt_model_files_are_clear_errors() {
    let model = two_basis_model();
    let bytes = model.to_bytes().unwrap();
    let mut b = bytes.clone();
    b[0] = b'X';
    expect_model_error(&b, "wrong magic");
    let mut b = bytes.clone();
    b[8] = 7; // version 7
    expect_model_error(&b, "version 7");
    expect_model_error(&bytes[..bytes.len() - 10], "truncated");
    expect_model_error(&bytes[..5], "truncated");
    let mut b = bytes.clone();
    b.push(0);
    expect_model_error(&b, "unexpected bytes");
    // A flipped bit inside a number: still finite, caught by the checksum.
    let mut b = bytes.clone();
    let at = bytes.len() - 4 - 8 - 100;
    b[at] ^= 0x01;
    expect_model_error(&b, "checksum");
    // A non-finite number.
    let mut b = bytes.clone();
    let first_float = 8 + 4 + 4 + 4 + 4 + model.provenance.len();
    b[first_float..first_float + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    expect_model_error(&b, "non-finite");
    // Inconsistent counts: a basis count that does not match the data.
    let mut b = bytes.clone();
    b[16] = 3;
    expect_model_error(&b, "truncated");
    // The writer refuses an inconsistent model.
    let mut bad = model.clone();
    bad.variances.pop();
    assert!(matches!(bad.to_bytes(), Err(Error::Model { .. })));
    let mut bad = model;
    bad.variances[0] = f32::NAN;
    assert!(matches!(bad.to_bytes(), Err(Error::Model { .. })));
}

#[test]
fn embedded_default_model_loads() {
    let m = default_model();
    assert_eq!(m.num_bases(), 20);
    assert_eq!(m.variances.len(), 20);
    assert!(m.variances.windows(2).all(|v| v[0] >= v[1]) && m.variances[19] > 0.0);
    assert!(m.provenance.contains("300-W"), "{}", m.provenance);
    // cm, facing the camera, roughly an adult's proportions.
    let eye = m.mean[36].distance(m.mean[45]);
    assert!((eye - 9.0).abs() < 0.5, "{eye}");
    assert!(m.mean[30].z < -2.0, "nose tip z {}", m.mean[30].z);
    assert!(m.mean[8].y > 5.0, "chin y {}", m.mean[8].y);
    for b in &m.bases {
        let norm: f32 = b.iter().map(|p| p.length_squared()).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-3, "{norm}");
    }
    let reopened = FaceModel3d::from_bytes(&m.to_bytes().unwrap()).unwrap();
    assert_eq!(reopened, m);
}

#[test]
fn options_are_checked() {
    let syn = synthetic::sequence(&rigid_model(), 10, 0, 0.0, 1);
    let w = Measurements::from_shapes(&syn.shapes).unwrap();
    let opts = Options {
        eye_distance_cm: -1.0,
        ..Options::default()
    };
    expect_invalid(
        bases::factorize_with(&w, 0, Method::Robust, &opts, &mut |_| {}),
        "eye distance",
    );
}

/// The default model's bases held still on the skull points: the head's turn is then its
/// skull's, as in a face. (The 300-W bases also turn the whole head a little, which no images
/// can tell from the head's own turn.)
fn expression_model() -> FaceModel3d {
    let mut model = default_model();
    for b in model.bases.iter_mut() {
        for &j in &SKULL_POINTS {
            b[j] = Vec3::ZERO;
        }
    }
    model
}

fn paper_with(
    w: &Measurements,
    m: usize,
    paper_completion: PaperCompletion,
) -> facetrace::Result<bases::Reconstruction> {
    let opts = Options {
        paper_completion,
        ..Options::default()
    };
    bases::factorize_with(w, m, Method::Paper, &opts, &mut |_| {})
}

#[test]
fn paper_method_recovers_video_like_sequences() {
    // 300 frames of smooth head motion and expressions, σ = 0.5 px. The rotations-first
    // completion: e3D 0.002 / 0.009 / 0.022 and 0.4° / 0.6° / 0.9° for m = 1 / 5 / 10. The
    // null-space one scales noise up into a basis in depth from m = 5 on (e3D 0.27, 0.25).
    let model = expression_model();
    for m in [1, 5, 10] {
        let syn = synthetic::smooth_sequence(&model, 300, m, 0.5, 1);
        let w = Measurements::from_shapes(&syn.shapes).unwrap();
        let rec = paper_with(&w, m, PaperCompletion::RotationsFirst).unwrap();
        let s = bases::score(&rec, &syn.truth, &syn.rotations);
        assert!(s.e3d <= 0.1 && s.rotation_deg <= 3.0, "m = {m}: {s:?}");
        let d = &rec.diagnostics;
        assert!(d.notes.is_empty(), "m = {m}: {:?}", d.notes);
        assert!(d.reprojection_rms_px < 0.75, "m = {m}: {d:?}");
        let old = paper_with(&w, m, PaperCompletion::NullSpace).unwrap();
        if m >= 5 {
            let so = bases::score(&old, &syn.truth, &syn.rotations);
            assert!(so.e3d > 0.1, "m = {m}, null space: {so:?}");
            let notes = old.diagnostics.notes.join(" ");
            assert!(
                notes.contains("S1's variance") && notes.contains("lies in depth"),
                "{notes}"
            );
        }
    }
}

/// The shapes `truth` seen by weak perspective (14 px/cm, σ = 0.5 px) in the head poses
/// `(yaw, pitch, roll)` in turn.
fn seen_in_poses(truth: &[Shape3], poses: &[(f64, f64, f64)]) -> Vec<Option<Shape>> {
    let mut rng = facetrace::eval::ict::Rng::new(9);
    truth
        .iter()
        .enumerate()
        .map(|(f, t)| {
            let (yaw, pitch, roll) = poses[f % poses.len()];
            let r = facetrace::pose::rotation_deg(pitch, yaw, roll).as_mat3();
            let c = t.iter().copied().sum::<Vec3>() / N_POINTS as f32;
            let mut s = Shape::default();
            for (o, q) in s.0.iter_mut().zip(t) {
                let p = r * (*q - c);
                let noise = Vec2::new(rng.gaussian() as f32, rng.gaussian() as f32);
                *o = Vec2::new(320.0, 240.0) + 14.0 * Vec2::new(p.x, p.y) + 0.5 * noise;
            }
            Some(s)
        })
        .collect()
}

#[test]
fn too_few_head_poses_for_the_rank_is_a_clear_error() {
    // Changing expressions seen in a few head poses only, m = 5 (rank 18).
    let model = expression_model();
    let poses = [(-20.0, 5.0, 0.0), (0.0, -10.0, 3.0), (25.0, 0.0, -5.0)];
    // Smooth expressions in three poses: the rotation triple finds them, within a degree or two.
    let smooth = synthetic::smooth_sequence(&model, 300, 5, 0.0, 2).truth;
    let w = Measurements::from_shapes(&seen_in_poses(&smooth, &poses)).unwrap();
    for completion in [PaperCompletion::RotationsFirst, PaperCompletion::NullSpace] {
        expect_numeric(
            paper_with(&w, 5, completion),
            "different head poses (rotations 1° apart), fewer than the rank 3(m+1) = 18",
        );
    }
    // Random expressions in two poses: no triple makes the frames' rows rotations (G-fit
    // residual near 1; unchecked, such input gave rotations tens of degrees off and no face).
    let random = synthetic::sequence(&model, 300, 5, 0.0, 7).truth;
    let w = Measurements::from_shapes(&seen_in_poses(&random, &poses[..2])).unwrap();
    expect_numeric(
        paper_with(&w, 5, PaperCompletion::RotationsFirst),
        "far from rotations (G-fit residual",
    );
}

#[test]
fn a_flat_face_is_reported() {
    let mut model = rigid_model();
    model.mean = model.mean.map(|p| Vec3::new(p.x, p.y, 0.02 * p.z));
    let syn = synthetic::sequence(&model, 40, 0, 0.0, 11);
    let w = Measurements::from_shapes(&syn.shapes).unwrap();
    for method in [Method::Paper, Method::Robust] {
        let rec = bases::factorize(&w, 0, method, &mut |_| {}).unwrap();
        let notes = rec.diagnostics.notes.join(" ");
        assert!(notes.contains("S₀ is flat"), "{method}: {notes}");
    }
    // A face is not.
    let syn = synthetic::sequence(&rigid_model(), 40, 0, 0.0, 11);
    let w = Measurements::from_shapes(&syn.shapes).unwrap();
    let rec = bases::factorize(&w, 0, Method::Paper, &mut |_| {}).unwrap();
    assert!(
        rec.diagnostics.notes.is_empty(),
        "{:?}",
        rec.diagnostics.notes
    );
}

#[test]
fn completions_are_named() {
    for c in [PaperCompletion::RotationsFirst, PaperCompletion::NullSpace] {
        assert_eq!(c.name().parse::<PaperCompletion>(), Ok(c));
    }
    assert_eq!(PaperCompletion::default(), PaperCompletion::RotationsFirst);
    let e = "nullspace".parse::<PaperCompletion>().unwrap_err();
    assert!(e.contains("rotations-first or null-space"), "{e}");
}
