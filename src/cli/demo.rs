//! `facetrace demo`, the headless twin of the app's embedded default (and what `facetrace` runs
//! without the `gui` feature or a display): the whole method on a clip it makes from its
//! embedded mean face, with the truth known, so every number can be checked.

use facetrace::meanface::{demo_frame, embedded, DEMO_ABSENT, DEMO_FPS, DEMO_FRAMES};
use facetrace::metrics::{nme, summarise};
use facetrace::pipeline::Pipeline;
use facetrace::video::Frame;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Frames of the generated clip (25 fps).
    #[arg(long, default_value_t = DEMO_FRAMES)]
    frames: usize,
    /// Basis count of the 3D fit.
    #[arg(long, default_value_t = 10)]
    k: usize,
    /// Write every frame with its landmarks drawn (PNG) into this folder.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let frames = a.frames;
    let (face, shape) = embedded();
    let mut pipeline = Pipeline::with_fit(facetrace::face3d::default_model(), a.k);
    if let Some(d) = &a.out {
        std::fs::create_dir_all(d).map_err(|e| anyhow::anyhow!("{}: {e}", d.display()))?;
    }
    println!("facetrace demo: {frames} frames of the embedded mean face moving over a background (it leaves for frames {}-{}); detect, track, fit with k = {}", DEMO_ABSENT.start, DEMO_ABSENT.end - 1, a.k);
    let mut tally = super::track::Tally::default();
    let (mut errors, mut rms, mut false_tracks, mut reacquired) = (Vec::new(), Vec::new(), 0, None);
    for t in 0..frames {
        let (rgb, truth) = demo_frame(&face, &shape, t);
        let frame = Frame {
            index: t,
            timestamp_s: t as f64 / DEMO_FPS,
            rgb,
        };
        let r = pipeline.process(&frame, 0.0);
        tally.add(&r);
        match (&r.track.shape, &truth) {
            (Some(found), Some(truth)) => {
                errors.push(nme(found, truth));
                if t >= DEMO_ABSENT.end && reacquired.is_none() {
                    reacquired = Some(t - DEMO_ABSENT.end);
                }
            }
            (Some(_), None) => false_tracks += 1,
            _ => {}
        }
        if let Some(f) = &r.fit {
            rms.push(f.rms_px);
        }
        if let Some(d) = &a.out {
            let mut canvas = frame.rgb.clone();
            if let Some(s) = &r.track.shape {
                facetrace::overlay::draw_shape(&mut canvas, s, [0, 255, 0]);
            }
            let p = d.join(format!("{t:04}.png"));
            canvas
                .save(&p)
                .map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
        }
    }
    tally.print();
    let e = summarise(&errors);
    println!(
        "landmarks against the truth: NME mean {:.2} %, median {:.2} %, worst {:.2} %",
        100.0 * e.mean,
        100.0 * e.median,
        100.0 * errors.iter().cloned().fold(0.0, f32::max)
    );
    println!(
        "frames without a face: {} of {} reported lost; re-acquired {} after the face returned",
        DEMO_ABSENT.len() - false_tracks,
        DEMO_ABSENT.len(),
        reacquired.map_or("never".to_string(), |d| format!("{d} frame(s)"))
    );
    let mean_rms = rms.iter().sum::<f32>() / rms.len().max(1) as f32;
    println!(
        "3D fit: mean RMS reprojection error {mean_rms:.2} px over {} frames",
        rms.len()
    );
    Ok(())
}
