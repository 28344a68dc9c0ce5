//! Command-line interface.

use anyhow::Result;
use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(
    name = "gsd",
    version,
    about = "Few-shot 3D Gaussian Splatting with Guidance Score Distillation"
)]
pub struct Cli {
    /// Pick a GPU adapter by (case-insensitive) substring of its name; also GSD_ADAPTER.
    #[arg(long, global = true)]
    pub adapter: Option<String>,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Print the GPU adapter, its features and the limits that matter.
    Info,
}

pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Info => {
            let gpu = crate::gpu::Gpu::new(cli.adapter.as_deref())?;
            println!("{}", gpu.info);
            Ok(())
        }
    }
}
