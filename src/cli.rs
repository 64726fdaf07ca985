//! The command line: `serve`, the client commands (`scene`, `job`), and the offline tools
//! (`train`, `render`, `synth`, `bench`). `main.rs` parses and calls [`run`].

use clap::{Parser, Subcommand};

/// Result type of CLI entry points: errors are printed by `main` and exit non-zero.
pub type CliResult = Result<(), Box<dyn std::error::Error + Send + Sync>>;

#[derive(Debug, Parser)]
#[command(
    name = "gaussiangraph",
    version,
    about = "3D Gaussian scene graphs from posed photos"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the daemon (REST + gRPC + job workers).
    Serve(crate::api::cli::ServeArgs),
    /// Scene commands against a running daemon.
    #[command(subcommand)]
    Scene(crate::api::cli::SceneCommand),
    /// Job commands against a running daemon.
    #[command(subcommand)]
    Job(crate::api::cli::JobCommand),
    /// Train 3D Gaussians on a dataset folder, offline.
    Train(crate::splat::cli::TrainArgs),
    /// Render a Gaussian scene to PNG, offline.
    Render(crate::splat::cli::RenderArgs),
    /// Generate a synthetic room with exact ground truth.
    Synth(crate::eval::cli::SynthArgs),
    /// Cluster a Gaussian .ply with instance features into objects, offline.
    Cluster(crate::cluster::cloud::ClusterArgs),
    /// Evaluations on ground-truth scenes.
    #[command(subcommand)]
    Eval(EvalCommand),
    /// Benchmarks: one JSON object per measurement on stdout.
    #[command(subcommand)]
    Bench(BenchCommand),
}

#[derive(Debug, Subcommand)]
pub enum EvalCommand {
    /// The clustering ablation (paper Table 4) on a synthetic scene: k-means baseline vs
    /// Control-Follow + FPFH / FPS, instance mIoU against the GT objects.
    Clusters(crate::eval::ablation::AblationArgs),
}

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Upload and ingest a dataset through a real daemon: upload MB/s, ingest images/s.
    Ingest(crate::jobs::bench::IngestBenchArgs),
    /// Splat engine: forward/backward ms, training it/s, PSNR.
    Splat(crate::splat::cli::BenchArgs),
    /// 2D perception: images/s for mask generation + CLIP, and the pre/post-processing overhead.
    Perceive(crate::perceive::cli::BenchArgs),
    /// Clustering: Control-Follow and the k-means baseline, seconds per stage, peak memory,
    /// instance mIoU on a synthetic room.
    Cluster(crate::cluster::bench::BenchArgs),
}

pub fn run(cli: Cli) -> CliResult {
    match cli.command {
        Command::Serve(a) => crate::api::cli::serve(a),
        Command::Scene(c) => crate::api::cli::scene(c),
        Command::Job(c) => crate::api::cli::job(c),
        Command::Train(a) => crate::splat::cli::train(a),
        Command::Render(a) => crate::splat::cli::render(a),
        Command::Synth(a) => crate::eval::cli::synth(a),
        Command::Cluster(a) => crate::cluster::cloud::cli(a),
        Command::Eval(EvalCommand::Clusters(a)) => crate::eval::ablation::run(a),
        Command::Bench(BenchCommand::Ingest(a)) => crate::jobs::bench::ingest(a),
        Command::Bench(BenchCommand::Splat(a)) => crate::splat::cli::bench(a),
        Command::Bench(BenchCommand::Perceive(a)) => crate::perceive::cli::bench(a),
        Command::Bench(BenchCommand::Cluster(a)) => crate::cluster::bench::bench(a),
    }
}
