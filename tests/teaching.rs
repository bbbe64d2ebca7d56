//! The teaching views' data (issue 10): the ASM search's own trace.

use facetrace::eval::meanface::embedded;
use facetrace::gray::GrayImage;
use facetrace::landmarks::asm::trace::{shape_of, SearchTrace};
use facetrace::landmarks::asm::{search, search_traced, AsmModel, Mirror, SearchOptions};
use glam::Vec2;

fn face() -> (GrayImage, facetrace::shape::Shape) {
    let (rgb, shape) = embedded();
    (GrayImage::from_rgb(&rgb), shape)
}

#[test]
fn the_trace_records_every_step_and_ends_on_the_search_result() {
    let model = AsmModel::default_model();
    let (img, truth) = face();
    let init = truth.transformed(0.92, 0.05, Vec2::new(3.0, -2.0));
    let single = SearchOptions {
        mirror: Mirror::Off,
        ..SearchOptions::default()
    };
    for opts in [SearchOptions::paper(), SearchOptions::default(), single] {
        let plain = search(&model, &img, &init, &opts);
        let (traced, trace) = search_traced(&model, &img, &init, &opts);
        assert_eq!(plain, traced, "tracing changed the search");
        let last = trace.steps.last().expect("at least one step");
        assert_eq!(shape_of(&last.after), Some(traced.shape));
        assert_eq!(shape_of(&trace.result), Some(traced.shape));
        assert_eq!(trace.steps.len(), traced.iterations);
        // The default averages the cascade's first stage with the mirror image's, and says so.
        assert_eq!(
            trace.first_stage_mirrored,
            opts.mirror == Mirror::FirstStage
        );
        // The cascade's modes end it with its local step, after its seven stages.
        let cascade = model.cascade.as_ref().filter(|_| opts.regression);
        assert_eq!(trace.local_step, cascade.map(|c| c.stages.len()));
        if opts.regression || opts.trees {
            assert_eq!(trace.method, "regression");
            assert!(trace.steps.iter().all(|s| s.landmarks.is_empty()));
            // Each stage starts where the one before it ended, the averaged first included.
            for w in trace.steps.windows(2) {
                assert_eq!(w[0].after, w[1].before);
            }
            continue;
        }
        assert_eq!(trace.method, "paper");
        // Coarse to fine, and each step's start is the previous step's end.
        assert!(trace.steps.windows(2).all(|w| w[0].level >= w[1].level));
        assert_eq!(trace.steps[0].level, opts.levels - 1);
        for w in trace.steps.windows(2) {
            let (a, b) = (
                shape_of(&w[0].after).unwrap(),
                shape_of(&w[1].before).unwrap(),
            );
            assert!(a.mean_distance(&b) < 1e-3);
        }
        for step in &trace.steps {
            assert_eq!(step.landmarks.len(), 68);
            for l in &step.landmarks {
                let n = 2 * opts.search_half + 1;
                assert_eq!(l.offsets.len(), n);
                assert_eq!(l.score.len(), n);
                // The chosen candidate is the best score, and it is the profile kept.
                let best = l.score.iter().cloned().fold(f32::INFINITY, f32::min);
                assert_eq!(l.score[l.chosen], best);
                assert_eq!(l.profile.len(), l.mean_profile.len());
                assert!((Vec2::from(l.normal).length() - 1.0).abs() < 1e-3);
            }
        }
    }
}

#[test]
fn the_trace_json_round_trips() {
    let model = AsmModel::default_model();
    let (img, truth) = face();
    let (_, trace) = search_traced(&model, &img, &truth, &SearchOptions::paper());
    let json = serde_json::to_string(&trace).unwrap();
    let back: SearchTrace = serde_json::from_str(&json).unwrap();
    assert_eq!(back, trace);
}
