//! The command line: one file per subcommand, each with its clap arguments and a `run`.

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "facetrace", version, about = "Recover a 3D face from monocular video (Sun & Yao 2009)")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,
}

#[derive(Subcommand)]
pub enum Command {}

/// Runs the chosen subcommand; errors are printed by `main`.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        None => {
            println!("facetrace: no command given; see `facetrace --help`");
            Ok(())
        }
        Some(c) => match c {},
    }
}
