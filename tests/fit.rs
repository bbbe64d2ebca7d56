//! The per-frame fit (issue 5) on a synthetic face model built here, so the tests need no data
//! outside the repository.

use facetrace::camera::Camera;
use facetrace::face3d::{FaceModel3d, Shape3};
use facetrace::fit::{self, ContourRule, FitOptions, FrameFit};
use facetrace::pose::Pose;
use facetrace::shape::{Shape, N_POINTS};
use facetrace::Error;
use glam::{DMat3, Vec2, Vec3};

/// A small deterministic generator (xorshift64*), with Gaussian draws by Box–Muller.
struct Rng(u64);

impl Rng {
    fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        let x = self.0.wrapping_mul(0x2545_F491_4F6C_DD1D);
        ((x >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    fn gauss(&mut self) -> f64 {
        let (u, v) = (self.uniform(), self.uniform());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
}

/// A face-like S₀ (cm, x right, y down, z away from the camera, nose tip nearest) in the iBUG
/// point order, with `m` random bases and variances falling as 1 / (j + 1)².
fn synthetic_model(m: usize, seed: u64) -> FaceModel3d {
    let mut mean = [Vec3::ZERO; N_POINTS];
    let pi = std::f32::consts::PI;
    for (i, p) in mean.iter_mut().enumerate().take(17) {
        let t = pi * i as f32 / 16.0;
        *p = Vec3::new(-7.0 * t.cos(), -1.0 + 7.5 * t.sin(), 5.0 - 4.0 * t.sin());
    }
    for i in 0..5 {
        let x = -5.5 + i as f32;
        let bump = (pi * i as f32 / 4.0).sin();
        mean[17 + i] = Vec3::new(x, -4.0 - 0.6 * bump, 0.2 - 0.4 * bump);
        mean[26 - i] = Vec3::new(-x, -4.0 - 0.6 * bump, 0.2 - 0.4 * bump);
    }
    for i in 0..4 {
        mean[27 + i] = Vec3::new(0.0, -2.5 + 0.9 * i as f32, -1.0 - 0.6 * i as f32);
    }
    for i in 0..5 {
        let x = -1.5 + 0.75 * i as f32;
        mean[31 + i] = Vec3::new(
            x,
            1.4 - 0.2 * (2.0 - (i as f32 - 2.0).abs()),
            -1.4 - 0.3 * x.abs(),
        );
    }
    let ellipse = |c: Vec3, rx: f32, ry: f32, i: usize, n: usize| {
        let t = 2.0 * pi * i as f32 / n as f32;
        c + Vec3::new(-rx * t.cos(), -ry * t.sin(), 0.2 * t.sin().abs())
    };
    for i in 0..6 {
        mean[36 + i] = ellipse(Vec3::new(-3.0, -2.2, 0.0), 1.3, 0.5, i, 6);
        mean[42 + i] = ellipse(Vec3::new(3.0, -2.2, 0.0), 1.3, 0.5, i, 6);
    }
    for i in 0..12 {
        mean[48 + i] = ellipse(Vec3::new(0.0, 3.5, -0.8), 2.6, 1.0, i, 12);
    }
    for i in 0..8 {
        mean[60 + i] = ellipse(Vec3::new(0.0, 3.5, -0.6), 1.8, 0.4, i, 8);
    }
    let c = mean.iter().copied().sum::<Vec3>() / N_POINTS as f32;
    for p in mean.iter_mut() {
        *p -= c;
    }
    let mut rng = Rng(seed);
    let bases: Vec<Shape3> = (0..m)
        .map(|_| {
            [(); N_POINTS].map(|_| {
                Vec3::new(rng.gauss() as f32, rng.gauss() as f32, rng.gauss() as f32) * 0.3
            })
        })
        .collect();
    let variances = (0..m).map(|j| 1.0 / ((j + 1) * (j + 1)) as f32).collect();
    FaceModel3d {
        mean,
        bases,
        variances,
        provenance: "synthetic test model".into(),
    }
}

fn camera() -> Camera {
    Camera::from_frame_size(640, 480)
}

fn pose(alpha: f32, beta: f32, gamma: f32, t: Vec3) -> Pose {
    Pose {
        angles_deg: [alpha, beta, gamma],
        translation_cm: t,
    }
}

/// Coefficients drawn from the model's prior, none smaller than half its standard deviation.
fn draw_coeffs(model: &FaceModel3d, k: usize, rng: &mut Rng) -> Vec<f32> {
    (0..k)
        .map(|j| {
            let sd = model.variances[j].sqrt() as f64;
            let z = rng.gauss();
            (sd * z.signum() * z.abs().max(0.5)) as f32
        })
        .collect()
}

fn render(model: &FaceModel3d, pose: &Pose, coeffs: &[f32]) -> Shape {
    fit::project_shape(&camera(), pose, &model.shape(coeffs))
}

fn add_noise(shape: &Shape, sigma: f64, rng: &mut Rng) -> Shape {
    let mut s = *shape;
    for p in s.0.iter_mut() {
        *p += Vec2::new((sigma * rng.gauss()) as f32, (sigma * rng.gauss()) as f32);
    }
    s
}

/// The angle of `R_trueᵀ R_est` in degrees (DESIGN.md §3 pose error).
/// The fit for shapes projected from the model itself: their contour points are fixed on the
/// face, not on its silhouette.
fn fixed_contour() -> FitOptions {
    FitOptions {
        contour: ContourRule::Fixed,
        ..FitOptions::default()
    }
}

fn rotation_error_deg(a: &Pose, b: &Pose) -> f64 {
    let d: DMat3 = a.rotation_d().transpose() * b.rotation_d();
    let c = ((d.x_axis.x + d.y_axis.y + d.z_axis.z - 1.0) * 0.5).clamp(-1.0, 1.0);
    c.acos().to_degrees()
}

#[test]
fn analytic_jacobian_matches_finite_differences() {
    let model = synthetic_model(8, 7);
    let k = 8;
    let mut rng = Rng(11);
    let truth = pose(12.0, -30.0, 8.0, Vec3::new(2.0, -1.5, 55.0));
    let coeffs = draw_coeffs(&model, k, &mut rng);
    let shape = add_noise(&render(&model, &truth, &coeffs), 3.0, &mut rng);
    // Evaluate away from the optimum so that every column is exercised with non-zero residuals.
    let theta: Vec<f64> = [0.2, -0.5, 0.1, 1.0, -2.0, 50.0]
        .into_iter()
        .chain((0..k).map(|j| 0.3 * (j as f64 - 3.0)))
        .collect();
    for mask in [None, Some(facetrace::eval::metrics::heldout_fit_mask())] {
        let j = fit::jacobian(&model, &camera(), &shape, mask, &theta).unwrap();
        let rows = if mask.is_some() { 2 * 58 } else { 2 * N_POINTS };
        assert_eq!(j.len(), rows);
        let mut worst = 0.0f64;
        for col in 0..theta.len() {
            let h = 1e-6 * (1.0 + theta[col].abs());
            let (mut plus, mut minus) = (theta.clone(), theta.clone());
            plus[col] += h;
            minus[col] -= h;
            let rp = fit::residuals(&model, &camera(), &shape, mask, &plus).unwrap();
            let rm = fit::residuals(&model, &camera(), &shape, mask, &minus).unwrap();
            for row in 0..rows {
                let fd = (rp[row] - rm[row]) / (2.0 * h);
                let err = (fd - j[row][col]).abs() / (1.0 + fd.abs());
                worst = worst.max(err);
            }
        }
        assert!(worst < 1e-5, "worst relative Jacobian error {worst:.2e}");
    }
}

#[test]
fn noise_free_shape_is_recovered_exactly() {
    let model = synthetic_model(10, 3);
    let mut rng = Rng(5);
    for (case, truth) in [
        pose(0.0, 0.0, 0.0, Vec3::new(0.0, 0.0, 60.0)),
        pose(15.0, -35.0, 10.0, Vec3::new(3.0, -2.0, 45.0)),
        pose(-20.0, 40.0, -12.0, Vec3::new(-4.0, 3.0, 80.0)),
    ]
    .iter()
    .enumerate()
    {
        for k in [0, 4, 10] {
            let coeffs = draw_coeffs(&model, k, &mut rng);
            let shape = render(&model, truth, &coeffs);
            let f =
                fit::pose_and_coeffs(&model, &camera(), &shape, k, &fixed_contour(), None).unwrap();
            assert!(f.converged && !f.warm_started);
            let rot = rotation_error_deg(truth, &f.pose);
            assert!(rot < 0.1, "case {case}, k {k}: rotation error {rot}°");
            for a in 0..3 {
                let d = (f.pose.angles_deg[a] - truth.angles_deg[a]).abs();
                assert!(d < 0.1, "case {case}, k {k}: angle {a} off by {d}°");
            }
            let dt = (f.pose.translation_cm - truth.translation_cm).length();
            assert!(dt < 0.01, "case {case}, k {k}: translation off by {dt} cm");
            for (j, (est, tru)) in f.coeffs.iter().zip(&coeffs).enumerate() {
                let rel = (est - tru).abs() / tru.abs();
                assert!(
                    rel < 0.01,
                    "case {case}, k {k}: p{} = {est}, truth {tru}",
                    j + 1
                );
            }
            assert!(f.rms_px < 1e-3, "case {case}, k {k}: rms {} px", f.rms_px);
        }
    }
}

#[test]
fn error_grows_with_noise_and_stays_bounded() {
    let model = synthetic_model(10, 3);
    let k = 5;
    let sigmas = [0.0, 0.5, 1.0, 2.0, 4.0];
    let mut mean_rot = Vec::new();
    let mut mean_rms = Vec::new();
    for &sigma in &sigmas {
        // The same faces and poses for every σ; only the noise level changes.
        let mut rng = Rng(99);
        let mut noise_rng = Rng(1234);
        let (mut rot, mut rms) = (0.0, 0.0);
        let frames = 40;
        for _ in 0..frames {
            let truth = pose(
                (20.0 * (rng.uniform() - 0.5)) as f32,
                (50.0 * (rng.uniform() - 0.5)) as f32,
                (20.0 * (rng.uniform() - 0.5)) as f32,
                Vec3::new(0.0, 0.0, 55.0),
            );
            let coeffs = draw_coeffs(&model, k, &mut rng);
            let shape = add_noise(&render(&model, &truth, &coeffs), sigma, &mut noise_rng);
            let f =
                fit::pose_and_coeffs(&model, &camera(), &shape, k, &fixed_contour(), None).unwrap();
            rot += rotation_error_deg(&truth, &f.pose) / frames as f64;
            rms += f.rms_px as f64 / frames as f64;
        }
        mean_rot.push(rot);
        mean_rms.push(rms);
    }
    assert!(
        mean_rot[0] < 1e-3,
        "noise-free rotation error {}",
        mean_rot[0]
    );
    for i in 1..sigmas.len() {
        assert!(
            mean_rot[i] > mean_rot[i - 1],
            "rotation error not growing: {mean_rot:?}"
        );
        // σ is per coordinate, so the point residual of a fit with 6 + k unknowns to 136
        // coordinates has RMS about σ·sqrt(2 (136 − 6 − k) / 136).
        let expected = sigmas[i] * (2.0 * (136.0 - 6.0 - k as f64) / 136.0).sqrt();
        assert!(
            (mean_rms[i] / expected - 1.0).abs() < 0.05,
            "rms {mean_rms:?} for σ {sigmas:?}"
        );
    }
    // Graceful: roughly linear in σ, a few degrees at most at 4 px on a 300 px face.
    assert!(
        mean_rot[4] < 3.0,
        "rotation error at σ = 4 px: {}°",
        mean_rot[4]
    );
    assert!(
        mean_rot[4] < 12.0 * mean_rot[1],
        "rotation error grows faster than linearly: {mean_rot:?}"
    );
}

#[test]
fn prior_shrinks_coefficients_under_noise() {
    let model = synthetic_model(10, 3);
    let k = 10;
    let mut rng = Rng(21);
    let truth = pose(5.0, 20.0, -3.0, Vec3::new(1.0, 0.5, 60.0));
    let coeffs = draw_coeffs(&model, k, &mut rng);
    let shape = add_noise(&render(&model, &truth, &coeffs), 2.0, &mut rng);
    let norm = |f: &FrameFit| f.coeffs.iter().map(|p| p * p).sum::<f32>().sqrt();
    let mut last = f32::INFINITY;
    for lambda in [0.0, 4.0, 100.0, 1e5] {
        let opts = FitOptions {
            lambda,
            ..FitOptions::default()
        };
        let f = fit::pose_and_coeffs(&model, &camera(), &shape, k, &opts, None).unwrap();
        assert!(
            norm(&f) < last,
            "λ = {lambda}: |p| = {} not below {last}",
            norm(&f)
        );
        last = norm(&f);
    }
    assert!(last < 0.05, "a huge λ leaves |p| = {last}");
}

#[test]
fn degenerate_and_non_finite_input_is_reported() {
    let model = synthetic_model(4, 1);
    let cam = camera();
    let opts = FitOptions::default();
    let all_equal = Shape([Vec2::new(100.0, 120.0); N_POINTS]);
    let mut with_nan = render(
        &model,
        &pose(0.0, 10.0, 0.0, Vec3::new(0.0, 0.0, 50.0)),
        &[],
    );
    with_nan[33] = Vec2::new(f32::NAN, 10.0);
    let huge = Shape([Vec2::splat(1e30); N_POINTS].map(|p| p * Vec2::new(1.0, -1.0)));
    let mut far = huge;
    far[0] = Vec2::new(-1e30, 1e30);
    for (what, shape) in [
        ("all points equal", all_equal),
        ("a NaN point", with_nan),
        ("huge", far),
    ] {
        for k in [0, 4] {
            match fit::pose_and_coeffs(&model, &cam, &shape, k, &opts, None) {
                Err(Error::Numeric { .. }) => {}
                other => panic!("{what}, k {k}: expected a numeric error, got {other:?}"),
            }
        }
    }
    // A warm start does not hide the problem either.
    let good = render(
        &model,
        &pose(0.0, 10.0, 0.0, Vec3::new(0.0, 0.0, 50.0)),
        &[0.5],
    );
    let warm = fit::pose_and_coeffs(&model, &cam, &good, 1, &opts, None).unwrap();
    assert!(matches!(
        fit::pose_and_coeffs(&model, &cam, &all_equal, 1, &opts, Some(&warm)),
        Err(Error::Numeric { .. })
    ));
    // Requests that cannot be met are invalid, not numeric.
    let few = FitOptions {
        mask: Some(std::array::from_fn(|i| i < 4)),
        ..opts
    };
    assert!(matches!(
        fit::pose_and_coeffs(&model, &cam, &good, 4, &few, None),
        Err(Error::Invalid(_))
    ));
    assert!(matches!(
        fit::pose_and_coeffs(&model, &cam, &good, 5, &opts, None),
        Err(Error::Invalid(_))
    ));
    let negative = FitOptions {
        lambda: -1.0,
        ..opts
    };
    assert!(matches!(
        fit::pose_and_coeffs(&model, &cam, &good, 1, &negative, None),
        Err(Error::Invalid(_))
    ));
}

/// A smooth synthetic head motion with a changing expression.
fn sequence_shapes(
    model: &FaceModel3d,
    k: usize,
    frames: usize,
) -> (Vec<Pose>, Vec<Vec<f32>>, Vec<Shape>) {
    let mut rng = Rng(77);
    let base = draw_coeffs(model, k, &mut rng);
    let mut poses = Vec::new();
    let mut coeffs = Vec::new();
    let mut shapes = Vec::new();
    for f in 0..frames {
        let t = f as f32 / 25.0;
        let p = pose(
            8.0 * (1.3 * t).sin(),
            25.0 * (0.7 * t).sin(),
            5.0 * (0.9 * t).cos(),
            Vec3::new(
                2.0 * (0.5 * t).sin(),
                1.0 * (0.8 * t).cos(),
                55.0 + 5.0 * (0.3 * t).sin(),
            ),
        );
        let c: Vec<f32> = base
            .iter()
            .enumerate()
            .map(|(j, b)| b * (1.0 + 0.5 * (t * (1.0 + 0.2 * j as f32)).sin()))
            .collect();
        shapes.push(render(model, &p, &c));
        poses.push(p);
        coeffs.push(c);
    }
    (poses, coeffs, shapes)
}

#[test]
fn warm_start_converges_in_fewer_iterations_than_cold() {
    let model = synthetic_model(10, 3);
    let k = 10;
    let (poses, _, shapes) = sequence_shapes(&model, k, 60);
    let mut rng = Rng(8);
    let noisy: Vec<Shape> = shapes.iter().map(|s| add_noise(s, 0.5, &mut rng)).collect();
    let opts = FitOptions::default();
    let (mut warm_iters, mut cold_iters) = (0u32, 0u32);
    let mut prev: Option<FrameFit> = None;
    for (f, shape) in noisy.iter().enumerate() {
        let cold = fit::pose_and_coeffs(&model, &camera(), shape, k, &opts, None).unwrap();
        let warm = fit::pose_and_coeffs(&model, &camera(), shape, k, &opts, prev.as_ref()).unwrap();
        assert_eq!(warm.warm_started, f > 0);
        // Both find the same minimum.
        assert!((warm.rms_px - cold.rms_px).abs() < 1e-3, "frame {f}");
        assert!(rotation_error_deg(&poses[f], &warm.pose) < 1.0);
        if f > 0 {
            warm_iters += warm.iterations;
            cold_iters += cold.iterations;
        }
        prev = Some(warm);
    }
    assert!(
        (warm_iters as f64) < 0.85 * cold_iters as f64,
        "warm {warm_iters} vs cold {cold_iters} iterations"
    );
}

#[test]
fn sequence_skips_lost_frames_and_reports_failures() {
    let model = synthetic_model(6, 4);
    let k = 6;
    let (poses, _, shapes) = sequence_shapes(&model, k, 12);
    let mut input: Vec<Option<Shape>> = shapes.iter().copied().map(Some).collect();
    input[4] = None;
    let mut bad = shapes[8];
    bad[10] = Vec2::new(f32::NAN, f32::NAN);
    input[8] = Some(bad);
    let out = fit::sequence(&model, &camera(), &input, k, &FitOptions::default()).unwrap();
    assert_eq!(out.frames.len(), 12);
    assert!(out.frames[4].is_none() && out.frames[8].is_none());
    assert_eq!(out.failures.len(), 1);
    assert_eq!(out.failures[0].0, 8);
    for (f, fit) in out.frames.iter().enumerate() {
        if let Some(fit) = fit {
            // Cold after a loss, warm otherwise (a failed frame keeps the previous fit).
            assert_eq!(fit.warm_started, !(f == 0 || f == 5), "frame {f}");
            assert!(rotation_error_deg(&poses[f], &fit.pose) < 1e-3, "frame {f}");
        }
    }
    assert!(matches!(
        fit::sequence(&model, &camera(), &input, 7, &FitOptions::default()),
        Err(Error::Invalid(_))
    ));
}

#[test]
fn heldout_points_are_predicted_by_a_fit_on_the_rest() {
    let model = synthetic_model(10, 3);
    let k = 10;
    let mut rng = Rng(31);
    let truth = pose(-6.0, 18.0, 4.0, Vec3::new(-1.0, 2.0, 50.0));
    let coeffs = draw_coeffs(&model, k, &mut rng);
    let shape = render(&model, &truth, &coeffs);
    let fit_mask = facetrace::eval::metrics::heldout_fit_mask();
    assert_eq!(fit_mask.iter().filter(|b| **b).count(), 58);
    let opts = FitOptions {
        mask: Some(fit_mask),
        ..FitOptions::default()
    };
    let f = fit::pose_and_coeffs(&model, &camera(), &shape, k, &opts, None).unwrap();
    let heldout = fit::rms_px(
        &f.project(&camera()),
        &shape,
        Some(&facetrace::eval::metrics::heldout_eval_mask()),
    );
    assert!(
        heldout < 1e-3,
        "held-out rms {heldout} px on noise-free data"
    );
    // The points left out really were left out: moving them does not change the fit.
    let mut moved = shape;
    for i in facetrace::eval::metrics::HELDOUT_POINTS {
        moved[i] += Vec2::new(15.0, -9.0);
    }
    let g = fit::pose_and_coeffs(&model, &camera(), &moved, k, &opts, None).unwrap();
    assert_eq!(f.coeffs, g.coeffs);
    let heldout_moved = fit::rms_px(
        &g.project(&camera()),
        &moved,
        Some(&facetrace::eval::metrics::heldout_eval_mask()),
    );
    assert!((heldout_moved - (15.0f32.hypot(9.0))).abs() < 1e-2);
}

#[test]
fn pose_angles_round_trip_through_the_rotation() {
    for angles in [
        [10.0, -20.0, 30.0],
        [-45.0, 60.0, -170.0],
        [0.0, 0.0, 0.0],
        [89.0, 10.0, 5.0],
    ] {
        let p = pose(angles[0], angles[1], angles[2], Vec3::ZERO);
        let q = Pose::from_rotation(p.rotation_d(), glam::DVec3::ZERO);
        for a in 0..3 {
            assert!(
                (p.angles_deg[a] - q.angles_deg[a]).abs() < 1e-3,
                "{angles:?} -> {:?}",
                q.angles_deg
            );
        }
    }
    // R = R_z(γ) R_x(α) R_y(β): a yaw of +30° brings the face's +x side (image right) toward the
    // camera (smaller z).
    let yaw = pose(0.0, 30.0, 0.0, Vec3::ZERO).rotation();
    let x = yaw * Vec3::X;
    assert!((x.z + 0.5).abs() < 1e-6 && (x.x - 0.866_025).abs() < 1e-5);
}

#[test]
fn embedded_default_model_recovers_a_projected_face() {
    let model = facetrace::face3d::default_model();
    let k = model.num_bases().min(20);
    assert!(k >= 10, "the default model has {} bases", model.num_bases());
    let truth = pose(8.0, -25.0, 6.0, Vec3::new(1.0, -2.0, 50.0));
    // One standard deviation on every coefficient, alternating in sign.
    let coeffs: Vec<f32> = (0..k)
        .map(|j| model.variances[j].sqrt() * if j % 2 == 0 { 1.0 } else { -1.0 })
        .collect();
    let shape = render(&model, &truth, &coeffs);
    let f =
        fit::pose_and_coeffs(&model, &camera(), &shape, k, &FitOptions::default(), None).unwrap();
    assert!(rotation_error_deg(&truth, &f.pose) < 0.1);
    for (est, tru) in f.coeffs.iter().zip(&coeffs) {
        assert!(
            (est - tru).abs() < 0.01 * tru.abs(),
            "p = {est}, truth {tru}"
        );
    }
}

#[test]
fn embedded_mean_face_reads_upright_and_frontal_with_the_default_model() {
    // The default model's frame is upright and frontal (x = 0 its mirror plane, the eye and
    // mouth corners in a plane facing the camera). The embedded mean face is a 2D average of
    // frontal-ish photos that leans by a few degrees in the image (a Procrustes mean has no
    // preferred in-plane angle): its fit reads that lean as the roll, and nothing else.
    let model = facetrace::face3d::default_model();
    let (img, shape) = facetrace::eval::meanface::embedded();
    let camera = Camera::from_frame_size(img.width(), img.height());
    let eyes = shape.0[45] - shape.0[36];
    let lean = eyes.y.atan2(eyes.x);
    let c = shape.centroid();
    let upright = shape.transformed(1.0, -lean, c - Vec2::from_angle(-lean).rotate(c));
    let opts = FitOptions::default();
    for (face, roll) in [(upright, 0.0), (shape, lean.to_degrees())] {
        let f = fit::pose_and_coeffs(&model, &camera, &face, 20, &opts, None).unwrap();
        let [pitch, yaw, gamma] = f.pose.angles_deg;
        assert!(
            pitch.abs() < 1.0 && yaw.abs() < 0.5 && (gamma - roll).abs() < 0.5,
            "pitch {pitch}°, yaw {yaw}°, roll {gamma}° (expected {roll}°)"
        );
    }
}
