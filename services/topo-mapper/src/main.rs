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
    /// Points around each new place that it is also raytraced from, on a
    /// circle of --place-view-radius; its place value is the mean over
    /// those grids and its own (default 8; 0: its own grid alone).
    #[arg(long, value_name = "N")]
    place_views: Option<usize>,
    /// Radius (m) of the circle of --place-views (default 0.2).
    #[arg(long, value_name = "M")]
    place_view_radius: Option<f64>,
    /// Places grown at most; past it the graph grows no more (counted as
    /// places_skipped_limit; default 50000).
    #[arg(long, value_name = "N")]
    max_places: Option<usize>,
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
            if let Some(n) = args.place_views {
                config.place_views.count = n;
            }
            if let Some(r) = args.place_view_radius {
                config.place_views.radius = r;
            }
            if let Some(n) = args.max_places {
                config.max_places = n;
            }
        },
        run,
    )
    .await?;
    Ok(())
}
