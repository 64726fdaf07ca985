//! Command-line entry points of the evaluation module: `synth`, `eval`.

use crate::cli::CliResult;

/// `gaussiangraph synth --preset P --seed N --out DIR`
#[derive(Debug, clap::Args)]
pub struct SynthArgs {
    #[arg(long, default_value = "room")]
    pub preset: String,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long)]
    pub out: std::path::PathBuf,
}

pub fn synth(_args: SynthArgs) -> CliResult {
    Err("synth: the scene generator is not built yet".into())
}
