//! `toponet-topo-mapper`: the online topological graph of one robot as a service.

use clap::Parser;
use toponet_runtime::cli::{CommonArgs, serve};
use toponet_topo_mapper::{Config, run};

/// Grows the topological graph of a robot from robot/<robot>/pose and the
/// scan-integrator's grid; publishes toponet/<robot>/graph/delta, snapshot and history queryables.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    #[command(flatten)]
    common: CommonArgs,
    /// Lattice spacing (m).
    #[arg(long)]
    spacing: Option<f64>,
    /// Append-only graph log: every place is fsynced here before its delta
    /// goes out, and replayed when the mapper starts again (created if
    /// missing). Without it a restart starts a new graph.
    #[arg(long, value_name = "FILE")]
    graph_log: Option<std::path::PathBuf>,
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
            if let Some(p) = args.graph_log {
                config.graph_log = Some(p);
            }
        },
        run,
    )
    .await?;
    Ok(())
}
