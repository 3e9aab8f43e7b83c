//! `toponet-topo-mapper`: the online topological graph of one robot as a service.

use clap::Parser;
use toponet_runtime::cli::{CommonArgs, serve};
use toponet_topo_mapper::{Config, run};

/// Grows the topological graph of a robot from robot/<robot>/pose and the
/// scan-integrator's grid; publishes toponet/<robot>/graph/delta and a snapshot queryable.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    #[command(flatten)]
    common: CommonArgs,
    /// Lattice spacing (m).
    #[arg(long)]
    spacing: Option<f64>,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    serve(
        &args.common,
        |config: &mut Config| {
            if let Some(s) = args.spacing {
                config.growth.spacing = s;
            }
        },
        run,
    )
    .await?;
    Ok(())
}
