//! Command-line entry points of the splat engine: `train`, `render`, `bench splat`.

use crate::cli::CliResult;

/// `gaussiangraph train DATASET`
#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// Dataset folder (images/ + COLMAP model or transforms.json).
    pub dataset: std::path::PathBuf,
}

/// `gaussiangraph render`
#[derive(Debug, clap::Args)]
pub struct RenderArgs {
    /// Inria .ply file to render.
    pub ply: std::path::PathBuf,
}

/// `gaussiangraph bench splat`
#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// A run under a minute.
    #[arg(long)]
    pub quick: bool,
}

pub fn train(_args: TrainArgs) -> CliResult {
    Err("train: the 3DGS engine is not built yet".into())
}

pub fn render(_args: RenderArgs) -> CliResult {
    Err("render: the 3DGS engine is not built yet".into())
}

pub fn bench(_args: BenchArgs) -> CliResult {
    Err("bench splat: the 3DGS engine is not built yet".into())
}
