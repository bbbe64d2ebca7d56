use clap::Parser;

mod cli;

fn main() {
    // `facetrace ... | head`: a closed stdout ends the process quietly, as it does for other
    // Unix tools, instead of a panic in println!.
    #[cfg(unix)]
    // SAFETY: restoring the default action of one signal before any thread is started.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    let args = cli::Cli::parse();
    if let Err(e) = cli::run(args) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
