//! The command line: one file per subcommand, each with its clap arguments and a `run`.

use clap::{Parser, Subcommand};

mod args;
mod bench_fit;
mod bench_nrsfm;
#[cfg(feature = "gui")]
mod bench_render;
mod build_bases;
mod build_mean_face;
mod demo;
mod eval_fit;
mod eval_landmarks;
mod eval_nrsfm;
mod eval_track;
mod export_mesh;
mod face_input;
#[cfg(feature = "gui")]
mod gui;
mod landmarks;
mod live;
mod plots;
pub mod progress;
#[cfg(feature = "gui")]
mod render;
mod rms_vs_k;
mod synth;
mod track;
mod train_asm;
mod turn_faces;
mod video_info;

#[derive(Parser)]
#[command(
    name = "facetrace",
    version,
    about = "Recover a 3D face from monocular video (Sun & Yao 2009)",
    long_about = "Recover a 3D face from monocular video (Sun & Yao 2009).\n\n`facetrace VIDEO` \
                  opens the desktop app on a video; `facetrace` alone opens it on the embedded demo \
                  clip (the headless demo without a display or without the `gui` feature).",
    args_conflicts_with_subcommands = true
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,
    /// A video to open in the desktop app (`facetrace gui VIDEO` does the same).
    pub video: Option<std::path::PathBuf>,
}

#[derive(Subcommand)]
pub enum Command {
    /// The whole method on a synthetic talking head, scored against its truth (headless; the
    /// default without the `gui` feature or a display).
    Demo(demo::Args),
    /// The desktop app: a video (or the demo clip), its landmarks, the 3D face, the RMS plot.
    #[cfg(feature = "gui")]
    Gui(gui::Args),
    /// Average annotated faces into a statistical mean face (PNG + .pts).
    BuildMeanFace(build_mean_face::Args),
    /// Train the Active Shape Model on folders of annotated faces (.pts + image).
    TrainAsm(train_asm::Args),
    /// Turn annotated faces in 3D to larger yaws (training faces for `train-asm`, as 300W-LP).
    TurnFaces(turn_faces::Args),
    /// Find the 68 landmarks in one image.
    Landmarks(landmarks::Args),
    /// Track the 68 landmarks through a video or a live camera (and fit the 3D face with --k),
    /// writing a CSV.
    Track(track::Args),
    /// The cameras on this machine, with their modes (`track --camera N` tracks one live).
    Cameras(live::CamerasArgs),
    /// Tracking rate, agreement with a reference track, jitter and speed on a video.
    EvalTrack(eval_track::Args),
    /// Landmark accuracy (300-W NME) and speed on folders of annotated faces.
    EvalLandmarks(eval_landmarks::Args),
    /// Format, size, frame rate and frame count of a video; `--decode` measures decode speed.
    VideoInfo(video_info::Args),
    /// Per-frame 3D fit against ICT 3D truth: pose error and e3D per k, λ and noise level.
    EvalFit(eval_fit::Args),
    /// The paper's figure 7: per-frame RMS reprojection error of a 2D track for several k, with
    /// a held-out error.
    RmsVsK(rms_vs_k::Args),
    /// Time of the warm-started per-frame fit, µs per frame, for several k.
    BenchFit(bench_fit::Args),
    /// 3D deformation bases from 2D landmarks (a track CSV or .pts folders) by NRSfM.
    BuildBases(build_bases::Args),
    /// NRSfM against ICT 3D truth: e3D and pose error per method, m, F, noise and projection.
    EvalNrsfm(eval_nrsfm::Args),
    /// Time of NRSfM on synthetic data (default 5000 frames, 20 bases).
    BenchNrsfm(bench_nrsfm::Args),
    /// A synthetic talking head with exact truth: PNG frames or Y4M, and a truth CSV.
    Synth(synth::Args),
    /// One frame's textured 3D face as OBJ + MTL + PNG and a coloured PLY (headless).
    ExportMesh(export_mesh::Args),
    /// One frame's 3D face rendered offscreen (wgpu) to PNG: orbit or camera view, textured,
    /// shaded, wireframe or a basis colour map.
    #[cfg(feature = "gui")]
    Render(render::Args),
    /// Time of an offscreen 3D face render + read-back (wgpu).
    #[cfg(feature = "gui")]
    BenchRender(bench_render::Args),
}

/// Runs the chosen subcommand; errors are printed by `main`.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    // No command: the app (on VIDEO or the demo clip) where there is one and a display, else
    // the headless demo with its defaults, as if `facetrace demo` had been typed.
    let command = match cli.command {
        Some(c) => c,
        #[cfg(feature = "gui")]
        None => return gui::run(gui::Args { video: cli.video }),
        #[cfg(not(feature = "gui"))]
        None => {
            if let Some(v) = cli.video {
                anyhow::bail!(
                    "{}: opening a video needs the desktop app, built with the `gui` feature",
                    v.display()
                );
            }
            Cli::parse_from(["facetrace", "demo"])
                .command
                .expect("`demo` parses as a command")
        }
    };
    match command {
        Command::Demo(a) => demo::run(a),
        #[cfg(feature = "gui")]
        Command::Gui(a) => gui::run(a),
        Command::BuildMeanFace(a) => build_mean_face::run(a),
        Command::TrainAsm(a) => train_asm::run(a),
        Command::TurnFaces(a) => turn_faces::run(a),
        Command::Landmarks(a) => landmarks::run(a),
        Command::EvalLandmarks(a) => eval_landmarks::run(a),
        Command::Track(a) => track::run(a),
        Command::Cameras(a) => live::cameras(a),
        Command::EvalTrack(a) => eval_track::run(a),
        Command::VideoInfo(a) => video_info::run(a),
        Command::EvalFit(a) => eval_fit::run(a),
        Command::RmsVsK(a) => rms_vs_k::run(a),
        Command::BenchFit(a) => bench_fit::run(a),
        Command::BuildBases(a) => build_bases::run(a),
        Command::EvalNrsfm(a) => eval_nrsfm::run(a),
        Command::BenchNrsfm(a) => bench_nrsfm::run(a),
        Command::Synth(a) => synth::run(a),
        Command::ExportMesh(a) => export_mesh::run(a),
        #[cfg(feature = "gui")]
        Command::Render(a) => render::run(a),
        #[cfg(feature = "gui")]
        Command::BenchRender(a) => bench_render::run(a),
    }
}

#[cfg(test)]
mod tests {
    use super::Cli;
    use clap::Parser;

    /// The parse error of a command line, None when it parses.
    fn error(args: &str) -> Option<String> {
        Cli::try_parse_from(std::iter::once("facetrace").chain(args.split_whitespace()))
            .err()
            .map(|e| e.to_string())
    }

    #[test]
    fn every_command_is_well_formed() {
        // clap's own checks (unique ids and flags...), which release builds otherwise skip.
        <Cli as clap::CommandFactory>::command().debug_assert();
    }

    #[test]
    fn shared_groups_parse_the_same_flags_in_every_command() {
        for ok in [
            "track v.mp4 --out t.csv --k 10 --bases m.ftb --lambda 1 --focal 500 --asm-model a.ftasm",
            "demo --k 5 --bases m.ftb --mode paper --asm-model a.ftasm",
            "export-mesh v.mp4 --k 5 --bases m.ftb --asm-model a.ftasm --out o.obj",
            "eval-track v.mp4 --mode paper --no-smooth --asm-model a.ftasm",
            "landmarks i.png --asm-model a.ftasm",
            "bench-fit --bases m.ftb --k 0,5,10",
            "rms-vs-k --track t.csv --k 0,10 --lambda 0,1 --bases m.ftb",
            "eval-fit --k 5,10 --sigma 0.5 --models own,file --bases m.ftb --mirror off",
            "eval-nrsfm --ict i.json --m 5,10 --skull-anchor off,on --correction on",
            "build-bases --track t.csv --m 5 --skull-anchor on --out b.ftb",
            "bench-nrsfm --m 10",
        ] {
            assert_eq!(error(ok), None, "{ok}");
        }
    }

    #[test]
    fn a_count_is_m_and_a_bad_list_or_switch_names_its_flag() {
        // `--bases` is a model file everywhere; the number of bases NRSfM builds is `--m`.
        let e = error("build-bases --track t.csv --bases 5 --out b.ftb").unwrap();
        assert!(e.contains("--bases"), "{e}");
        for (args, flag) in [
            (
                "eval-nrsfm --ict i.json --skull-anchor maybe",
                "--skull-anchor",
            ),
            ("eval-fit --k 5,x", "--k"),
            ("rms-vs-k --track t.csv --lambda 0,,1", "--lambda"),
            ("build-bases --track t.csv --m five --out b.ftb", "--m"),
        ] {
            let e = error(args).unwrap();
            assert!(e.contains(flag), "{args}: {e}");
        }
    }

    #[test]
    fn a_peer_curve_is_read_and_a_bad_line_is_named() {
        let dir = std::env::temp_dir().join(format!("facetrace-ced-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let good = dir.join("good.txt");
        std::fs::write(&good, "0.02\n0.031\n\n0.09\n").unwrap();
        let bad = dir.join("bad.txt");
        std::fs::write(&bad, "0.02\nNaN\n").unwrap();
        let cmd = |f: &std::path::Path| {
            format!(
                "eval-landmarks d --ced-png c.png --ced-with dlib={}",
                f.display()
            )
        };
        assert_eq!(error(&cmd(&good)), None);
        let e = error(&cmd(&bad)).unwrap();
        assert!(e.contains("bad.txt line 2"), "{e}");
        let e = error("eval-landmarks d --ced-with dlib").unwrap();
        assert!(e.contains("NAME=FILE"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
