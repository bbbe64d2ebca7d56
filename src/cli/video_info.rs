use std::path::PathBuf;
use std::time::Instant;

use facetrace::io::video::{self, Backend};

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
    /// Decode through FFmpeg even where a native decoder exists (to compare the two).
    #[cfg(feature = "ffmpeg")]
    #[arg(long)]
    ffmpeg: bool,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let t_open = Instant::now();
    #[cfg(feature = "ffmpeg")]
    let mut src = if a.ffmpeg {
        video::open_ffmpeg(&a.video)?
    } else {
        video::open(&a.video)?
    };
    #[cfg(not(feature = "ffmpeg"))]
    let mut src = video::open(&a.video)?;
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
        let mut n = 0usize;
        let mut result = Ok(());
        loop {
            match src.next_frame() {
                Ok(Some(f)) => {
                    if f.index != n {
                        eprintln!("warning: frame {n} came back as index {}", f.index);
                    }
                    n += 1;
                }
                Ok(None) => break,
                Err(e) => {
                    result = Err(e);
                    break;
                }
            }
        }
        let s = t.elapsed().as_secs_f64();
        println!(
            "decoded:     {n} frames in {s:.2} s = {:.0} frames/s (one thread, incl. RGB conversion)",
            n as f64 / s.max(1e-9)
        );
        result?;
    }
    Ok(())
}
