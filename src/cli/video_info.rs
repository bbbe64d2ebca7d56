use std::path::PathBuf;
use std::time::Instant;

use facetrace::io::video::Backend;

#[derive(clap::Args)]
pub struct Args {
    /// A video file (MP4/H.264, GIF, Y4M; more with the `ffmpeg` build) or a folder of frames.
    video: PathBuf,
    /// Decode every frame (one thread) and report the decode speed.
    #[arg(long)]
    decode: bool,
    /// Seek to this frame and write it as a PNG (with --png).
    #[arg(long, requires = "png")]
    frame: Option<usize>,
    /// Where --frame writes its picture.
    #[arg(long, requires = "frame")]
    png: Option<PathBuf>,
    #[command(flatten)]
    decoder: super::args::DecoderArgs,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let t_open = Instant::now();
    let mut src = a.decoder.open(&a.video)?;
    let open_s = t_open.elapsed().as_secs_f64();
    let info = src.info().clone();
    println!("file:        {}", info.path.display());
    println!("container:   {}", info.container);
    println!("codec:       {}", info.codec);
    let backend = match info.backend {
        Backend::Native => "native (cargo only)",
        Backend::Ffmpeg => "FFmpeg",
    };
    println!("decoder:     {backend}");
    println!("size:        {}x{}", info.width, info.height);
    println!("fps:         {:.3}", info.fps);
    match info.frame_count {
        Some(n) => {
            let last = n.checked_sub(1).and_then(|i| src.timestamp_s(i));
            match last {
                Some(t) => println!("frames:      {n} (last at {t:.3} s)"),
                None => println!("frames:      {n}"),
            }
        }
        None => println!("frames:      unknown"),
    }
    println!("opened in:   {:.1} ms", open_s * 1e3);

    if let (Some(i), Some(png)) = (a.frame, &a.png) {
        let t = Instant::now();
        let f = src.frame_at(i)?;
        println!(
            "frame {i}:   t = {:.3} s, sought and decoded in {:.1} ms -> {}",
            f.timestamp_s,
            t.elapsed().as_secs_f64() * 1e3,
            png.display()
        );
        f.rgb
            .save(png)
            .map_err(|e| anyhow::anyhow!("{}: {e}", png.display()))?;
    }

    if a.decode {
        src.seek(0)?;
        let t = Instant::now();
        let (mut n, mut lost, mut damage) = (0usize, 0usize, Vec::new());
        loop {
            match src.next_frame() {
                Ok(Some(f)) => {
                    if f.index != n + lost {
                        eprintln!("warning: frame {} came back as index {}", n + lost, f.index);
                    }
                    n += 1;
                }
                Ok(None) => break,
                Err(facetrace::Error::Damaged { damage: d, .. }) => {
                    lost += d.frames.len();
                    damage.push(d);
                }
                Err(e) => return Err(e.into()),
            }
        }
        let s = t.elapsed().as_secs_f64();
        println!(
            "decoded:     {n} frames in {s:.2} s = {:.0} frames/s (one thread, incl. RGB conversion)",
            n as f64 / s.max(1e-9)
        );
        if lost > 0 {
            super::track::warn_damage(&a.video, &damage);
            anyhow::bail!(
                "{}: {lost} of {} frames could not be decoded ({} damaged spans)",
                a.video.display(),
                n + lost,
                damage.len()
            );
        }
    }
    Ok(())
}
