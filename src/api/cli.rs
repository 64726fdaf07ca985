//! `serve` and the client subcommands.

use crate::cli::CliResult;

#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// Optional TOML config file.
    #[arg(long)]
    pub config: Option<std::path::PathBuf>,
}

#[derive(Debug, clap::Subcommand)]
pub enum SceneCommand {
    /// List scenes.
    List,
}

#[derive(Debug, clap::Subcommand)]
pub enum JobCommand {
    /// Watch a job.
    Watch { id: String },
}

pub fn serve(_a: ServeArgs) -> CliResult {
    Err("not yet".into())
}
pub fn scene(_c: SceneCommand) -> CliResult {
    Err("not yet".into())
}
pub fn job(_c: JobCommand) -> CliResult {
    Err("not yet".into())
}
