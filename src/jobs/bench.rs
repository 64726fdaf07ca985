//! `bench ingest`.

use crate::cli::CliResult;

#[derive(Debug, clap::Args)]
pub struct IngestBenchArgs {
    /// Dataset folder to upload.
    #[arg(long)]
    pub dataset: Option<std::path::PathBuf>,
}

pub fn ingest(_a: IngestBenchArgs) -> CliResult {
    Err("not yet".into())
}
