//! `toponet-topo-mapper`: the online topological graph of one robot as a service.

use clap::Parser;
use toponet_runtime::cli::{CommonArgs, init_tracing, termination};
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
    init_tracing();
    let args = Args::parse();
    let mut config: Config = toponet_runtime::load_toml(args.common.config.as_deref())?;
    args.common.apply(&mut config.session);
    if let Some(r) = &args.common.robot {
        config.robot = r.clone();
    }
    if let Some(s) = args.spacing {
        config.growth.spacing = s;
    }
    let session = toponet_runtime::open_session(&config.session).await?;
    run(session.clone(), config, termination()).await?;
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
    Ok(())
}
