//! `toponet-place-worker`: the local place model as a service.

use clap::Parser;
use toponet_place_worker::{Config, run};
use toponet_runtime::cli::{CommonArgs, serve};

/// Evaluates the place model on each new place of toponet/<robot>/graph/delta
/// and publishes toponet/<robot>/likelihood/<place>.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    #[command(flatten)]
    common: CommonArgs,
    /// The trained place model file.
    #[arg(long)]
    model: Option<std::path::PathBuf>,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    serve(
        &args.common,
        |config: &mut Config| {
            if let Some(m) = args.model {
                config.model = m;
            }
        },
        run,
    )
    .await?;
    Ok(())
}
