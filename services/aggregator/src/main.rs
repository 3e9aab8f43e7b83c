//! `toponet-aggregator`: the TopoNet of one robot as a service.

use clap::Parser;
use toponet_aggregator::{Config, run};
use toponet_model::instantiate::Pooling;
use toponet_runtime::cli::{CommonArgs, serve};

/// Decomposes the robot's graph, fans parts out to template workers and
/// publishes semantic/<robot>/** (with a queryable on it).
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    #[command(flatten)]
    common: CommonArgs,
    /// The trained TopoNet model file.
    #[arg(long)]
    model: Option<std::path::PathBuf>,
    /// Number of decompositions.
    #[arg(long)]
    decompositions: Option<usize>,
    /// Place-value scale (what `toponet eval` calibrated; 1 = as trained).
    #[arg(long)]
    place_value_scale: Option<f64>,
    /// Decomposition temperature of the marginals (1 = exact posterior).
    #[arg(long)]
    decomposition_temperature: Option<f64>,
    /// How the decompositions' marginals are combined: linear (their
    /// mixture, exact at temperature 1) or log-linear (their weighted
    /// geometric mean).
    #[arg(long)]
    decomposition_pooling: Option<Pooling>,
    /// Rounds of context propagation between the parts, with log-linear
    /// pooling (1 = none; `toponet eval` calibrates it).
    #[arg(long)]
    context_rounds: Option<usize>,
    /// Share of the previous round's context messages each round keeps.
    #[arg(long)]
    context_damping: Option<f64>,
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
            if let Some(n) = args.decompositions {
                config.decompositions = n;
            }
            if let Some(s) = args.place_value_scale {
                config.place_value_scale = s;
            }
            if let Some(t) = args.decomposition_temperature {
                config.decomposition_temperature = t;
            }
            if let Some(p) = args.decomposition_pooling {
                config.decomposition_pooling = p;
            }
            if let Some(r) = args.context_rounds {
                config.context_rounds = r;
            }
            if let Some(d) = args.context_damping {
                config.context_damping = d;
            }
        },
        run,
    )
    .await?;
    Ok(())
}
