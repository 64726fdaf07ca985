use clap::Parser;

fn main() -> anyhow::Result<()> {
    let cli = gaussiangraph::cli::Cli::parse();
    gaussiangraph::cli::run(cli).map_err(|e| anyhow::anyhow!(e))
}
