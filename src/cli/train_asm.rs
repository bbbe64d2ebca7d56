use facetrace::landmarks::asm::local::LocalOptions;
use facetrace::landmarks::asm::regression::Descriptor;
use facetrace::landmarks::asm::train::{list_faces, train, TrainOptions};
use facetrace::landmarks::asm::trees::TreeOptions;
use facetrace::landmarks::asm::MAX_MIRROR_SHIFT;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Folders of annotated faces (.pts + .jpg/.png of the same name).
    #[arg(required = true)]
    dirs: Vec<PathBuf>,
    /// Where to write the model.
    #[arg(long)]
    out: PathBuf,
    /// Do not add mirrored copies of the faces.
    #[arg(long)]
    no_mirror: bool,
    /// How far right a mirror image's annotation is put beyond the mirror of the photo's, in
    /// frame pixels (the face's RMS radius 50), so both follow the annotations' convention
    /// (300-W's: 1.16; 0: the plain mirror).
    #[arg(long, default_value_t = TrainOptions::default().mirror_shift,
          value_parser = mirror_shift)]
    mirror_shift: f32,
    /// Fraction of the shape variance the PCA keeps.
    #[arg(long, default_value_t = 0.98)]
    keep_variance: f64,
    /// Profile half-length k (profiles have 2k+1 values).
    #[arg(long, default_value_t = 4)]
    profile_half: usize,
    /// RMS radius of the face in the ASM's working frame, level-0 pixels.
    #[arg(long, default_value_t = 50.0)]
    frame_radius: f32,
    /// Descriptor spacing of each stage of the linear regression cascade, frame pixels.
    #[arg(long, value_delimiter = ',', default_values_t = TrainOptions::default().regression_spacings)]
    cascade_spacings: Vec<f32>,
    /// Training starts per face view for the cascade (the detector's box, then moved copies).
    #[arg(long, default_value_t = TrainOptions::default().regression_starts)]
    cascade_starts: usize,
    /// Ridge penalty of the cascade's regressions, relative to the mean feature energy.
    #[arg(long, default_value_t = TrainOptions::default().regression_ridge)]
    cascade_ridge: f32,
    /// Cells per side of each landmark's descriptor window in the cascade (2 to 4; 2 was the
    /// cascade's layout before issue 18's step to 3).
    #[arg(long, default_value_t = TrainOptions::default().regression_descriptor.cells as u64,
          value_parser = clap::value_parser!(u64)
              .range(*Descriptor::CELLS.start() as u64..=*Descriptor::CELLS.end() as u64))]
    cascade_cells: u64,
    /// Directions each of the cascade's regressions is reduced to (1 to 136; 136: full rank).
    #[arg(long, default_value_t = TrainOptions::default().regression_rank as u64,
          value_parser = clap::value_parser!(u64).range(1..=136))]
    cascade_rank: u64,
    /// Descriptor spacings of the cascade's last step, landmark by landmark (frame pixels).
    #[arg(long, value_delimiter = ',', default_values_t = LocalOptions::default().spacings)]
    local_spacings: Vec<f32>,
    /// Train the cascade without its last step, landmark by landmark.
    #[arg(long)]
    no_local: bool,
    /// Stages of the ensemble of regression trees (0: no trees).
    #[arg(long, default_value_t = TreeOptions::default().stages)]
    tree_stages: usize,
    /// Trees per stage.
    #[arg(long, default_value_t = TreeOptions::default().trees_per_stage)]
    trees: usize,
    /// Learning rate of the trees.
    #[arg(long, default_value_t = TreeOptions::default().shrinkage)]
    tree_shrinkage: f32,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let start = std::time::Instant::now();
    let faces = list_faces(&a.dirs)?;
    let mut opts = TrainOptions {
        mirror: !a.no_mirror,
        mirror_shift: a.mirror_shift,
        keep_variance: a.keep_variance,
        regression_spacings: a.cascade_spacings.clone(),
        regression_starts: a.cascade_starts.max(1),
        regression_ridge: a.cascade_ridge,
        regression_descriptor: Descriptor {
            cells: a.cascade_cells as usize,
        },
        regression_rank: a.cascade_rank as usize,
        regression_local: (!a.no_local).then(|| LocalOptions {
            spacings: a.local_spacings.clone(),
            ..LocalOptions::default()
        }),
        trees: (a.tree_stages > 0).then(|| TreeOptions {
            stages: a.tree_stages,
            trees_per_stage: a.trees,
            shrinkage: a.tree_shrinkage,
            ..TreeOptions::default()
        }),
        ..TrainOptions::default()
    };
    opts.config.profile_half = a.profile_half;
    opts.config.frame_radius = a.frame_radius;
    // The crop holds the face (about ±2.3 radii) plus the coarsest level's search reach.
    opts.config.crop = ((a.frame_radius * 5.2) as usize).next_multiple_of(8);
    let provenance = format!(
        "trained by `facetrace train-asm` on {} faces from {}{}",
        faces.len(),
        a.dirs
            .iter()
            .map(|d| d.display().to_string())
            .collect::<Vec<_>>()
            .join(", "),
        if opts.mirror {
            " (and their mirror images)"
        } else {
            ""
        }
    );
    let mut bar = super::progress::ProgressBar::new("training");
    let (model, report) = train(&faces, &opts, &provenance, &mut |d, t| bar.update(d, t))?;
    model.save(&a.out)?;
    println!(
        "faces {}  shapes {}  detector found {} ({:.1} %)",
        report.faces,
        report.shapes,
        report.detected,
        100.0 * report.detected as f64 / report.faces as f64
    );
    println!(
        "box placement: shape RMS radius = {:.3} x box width, centroid offset = ({:.3}, {:.3}) x box width",
        model.placement.radius, model.placement.offset.x, model.placement.offset.y
    );
    let mut cumulative = 0.0;
    println!(
        "shape modes kept: {} (98 % target {:.0} %)",
        report.mode_shares.len(),
        100.0 * a.keep_variance
    );
    for (j, s) in report.mode_shares.iter().enumerate() {
        cumulative += s;
        println!(
            "  mode {:2}: {:5.2} %  (cumulative {:5.2} %)",
            j + 1,
            100.0 * s,
            100.0 * cumulative
        );
    }
    print_stage_errors("regression cascade", &report.regression_errors);
    print_stage_errors("regression trees", &report.tree_errors);
    println!(
        "time: {:.1} s reading faces (detection, profiles), {:.1} s training the regression, {:.1} s the trees",
        report.seconds_faces, report.seconds_regression, report.seconds_trees
    );
    println!(
        "wrote {} in {:.1} s",
        a.out.display(),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

/// One learner's mean training error before each stage and after the last.
fn print_stage_errors(learner: &str, errors: &[f32]) {
    if errors.is_empty() {
        return;
    }
    let e: Vec<String> = errors.iter().map(|v| format!("{v:.2}")).collect();
    println!(
        "{learner}: mean training error per stage (frame px, radius 50): {}",
        e.join(" -> ")
    );
}

/// A mirror shift a model file can hold ([`MAX_MIRROR_SHIFT`]).
fn mirror_shift(s: &str) -> Result<f32, String> {
    let v: f32 = s.parse().map_err(|e| format!("{s}: {e}"))?;
    if v.abs() <= MAX_MIRROR_SHIFT {
        Ok(v)
    } else {
        Err(format!(
            "{s}: a mirror shift is at most {MAX_MIRROR_SHIFT} frame px either way"
        ))
    }
}
