//! `toponet-aggregator`: the TopoNet of one robot as a service.

use clap::Parser;
use toponet_aggregator::{Config, run};
use toponet_runtime::cli::{CommonArgs, init_tracing, termination};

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
    if let Some(m) = args.model {
        config.model = m;
    }
    if let Some(n) = args.decompositions {
        config.decompositions = n;
    }
    let session = toponet_runtime::open_session(&config.session).await?;
    run(session.clone(), config, termination()).await?;
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
    Ok(())
}
