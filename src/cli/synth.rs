//! `facetrace synth`: a synthetic talking head with exact ground truth, written as PNG frames
//! or a Y4M video, and its truth as a track CSV (the `track` columns with every basis).

use facetrace::eval::synth::{Synth, SynthOptions};
use facetrace::io::track_csv::TrackWriter;
use facetrace::io::video::{Mp4Writer, Y4mChroma, Y4mWriter};
use std::path::{Path, PathBuf};

/// How the synthetic clip is made, shared by `synth` and `demo`.
#[derive(clap::Args, Clone)]
pub struct SynthArgs {
    /// Number of frames (25 fps).
    #[arg(long, default_value_t = SynthOptions::default().frames)]
    pub frames: usize,
    /// Frame size, WIDTHxHEIGHT.
    #[arg(long, default_value = "480x360", value_parser = parse_size)]
    pub size: (u32, u32),
    /// Seed of the motion, the background and the noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Head path amplitudes in degrees: YAW,PITCH,ROLL.
    #[arg(long, default_value = "35,20,10", value_parser = parse_angles)]
    pub pose: [f32; 3],
    /// Distance of the head from the camera, cm.
    #[arg(long, default_value_t = SynthOptions::default().distance_cm)]
    pub distance: f32,
    /// Keep the neutral face (no mouth opening, smiles or blinks).
    #[arg(long)]
    pub no_expressions: bool,
    /// Camera noise, standard deviation in grey levels.
    #[arg(long, default_value_t = SynthOptions::default().noise_sigma)]
    pub noise: f32,
    /// Box-blur radius in pixels (applied twice).
    #[arg(long, default_value_t = 0)]
    pub blur: u32,
    /// Keep the light fixed.
    #[arg(long)]
    pub fixed_light: bool,
    /// Frames in which the face is away, FIRST..END (END excluded).
    #[arg(long, default_value = "160..190", value_parser = parse_range)]
    pub absent: std::ops::Range<usize>,
    /// Keep the face in view throughout (no `--absent` frames).
    #[arg(long)]
    pub always_present: bool,
}

impl SynthArgs {
    pub fn options(&self) -> SynthOptions {
        SynthOptions {
            frames: self.frames,
            size: self.size,
            seed: self.seed,
            pose_amplitude_deg: self.pose,
            distance_cm: self.distance,
            expressions: !self.no_expressions,
            noise_sigma: self.noise,
            blur_px: self.blur,
            lighting_change: !self.fixed_light,
            absent: (!self.always_present).then(|| self.absent.clone()),
            ..SynthOptions::default()
        }
    }
}

/// A frame size `WIDTHxHEIGHT`, both positive.
pub fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s
        .split_once('x')
        .ok_or_else(|| format!("{s:?}: expected WIDTHxHEIGHT, e.g. 480x360"))?;
    let n = |v: &str| match v.parse::<u32>() {
        Ok(0) => Err(format!("{s:?}: a side of 0 pixels")),
        Ok(n) => Ok(n),
        Err(e) => Err(format!("{s:?}: {e}")),
    };
    Ok((n(w)?, n(h)?))
}

fn parse_angles(s: &str) -> Result<[f32; 3], String> {
    let v: Vec<f32> = s
        .split(',')
        .map(|x| x.trim().parse::<f32>().map_err(|e| format!("{s:?}: {e}")))
        .collect::<Result<_, _>>()?;
    v.try_into()
        .map_err(|_| format!("{s:?}: expected three angles YAW,PITCH,ROLL"))
}

fn parse_range(s: &str) -> Result<std::ops::Range<usize>, String> {
    let (a, b) = s
        .split_once("..")
        .ok_or_else(|| format!("{s:?}: expected FIRST..END, e.g. 70..100"))?;
    let n = |v: &str| v.parse::<usize>().map_err(|e| format!("{s:?}: {e}"));
    let (a, b) = (n(a)?, n(b)?);
    if b <= a {
        return Err(format!("{s:?}: END must be after FIRST"));
    }
    Ok(a..b)
}

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    clip: SynthArgs,
    /// Where to write: a folder (one PNG per frame), a `.y4m` or an `.mp4` (H.264) file.
    #[arg(long)]
    out: PathBuf,
    /// The truth CSV (default: `truth.csv` in the folder, or beside the video with `.csv`).
    #[arg(long)]
    truth: Option<PathBuf>,
}

enum Output {
    Folder(PathBuf),
    Y4m(Y4mWriter<std::io::BufWriter<std::fs::File>>),
    Mp4(Box<Mp4Writer>),
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let synth = Synth::new(a.clip.options())?;
    let ext = a
        .out
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase());
    let named = |p: &Path| {
        let p = p.to_path_buf();
        move |e: std::io::Error| anyhow::anyhow!("{}: {e}", p.display())
    };
    let o = &synth.options;
    let (mut out, truth_path) = match ext.as_deref() {
        Some("y4m") => (
            Output::Y4m(Y4mWriter::create(
                &a.out,
                o.size.0,
                o.size.1,
                o.fps,
                Y4mChroma::C420,
            )?),
            a.out.with_extension("csv"),
        ),
        Some("mp4") => (
            Output::Mp4(Box::new(Mp4Writer::create(
                &a.out, o.size.0, o.size.1, o.fps,
            )?)),
            a.out.with_extension("csv"),
        ),
        _ => {
            std::fs::create_dir_all(&a.out).map_err(named(&a.out))?;
            (Output::Folder(a.out.clone()), a.out.join("truth.csv"))
        }
    };
    let truth_path = a.truth.clone().unwrap_or(truth_path);
    let file = std::fs::File::create(&truth_path).map_err(named(&truth_path))?;
    let mut truth_csv =
        TrackWriter::new(std::io::BufWriter::new(file), Some(synth.model.num_bases()))
            .map_err(named(&truth_path))?;
    for e in &synth.expressions {
        println!(
            "expression {:>10}: the bases carry {:.0} % of its intended landmark motion",
            e.name,
            100.0 * e.carried
        );
    }
    let mut bar = super::progress::ProgressBar::new("rendering");
    let n = synth.options.frames;
    for t in 0..n {
        let (frame, truth) = synth.frame(t);
        match &mut out {
            Output::Y4m(w) => w.write_frame(&frame.rgb)?,
            Output::Mp4(w) => w.write_frame(&frame.rgb)?,
            Output::Folder(dir) => {
                let p = dir.join(format!("{t:06}.png"));
                frame
                    .rgb
                    .save(&p)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
            }
        }
        let fit = truth.fit_columns();
        truth_csv
            .write(
                t,
                truth.timestamp_s,
                truth.landmarks.as_ref(),
                1.0,
                Some(&fit),
            )
            .map_err(named(&truth_path))?;
        bar.update(t + 1, n);
    }
    match out {
        Output::Y4m(w) => {
            w.finish()?;
        }
        Output::Mp4(w) => {
            w.finish()?;
        }
        Output::Folder(_) => {}
    }
    truth_csv.finish().map_err(named(&truth_path))?;
    println!(
        "wrote {n} frames to {} and their truth to {}",
        a.out.display(),
        truth_path.display()
    );
    Ok(())
}
