//! `toponet-scan-integrator`: the rolling occupancy grid of one robot as a service.

use clap::Parser;
use toponet_runtime::cli::{CommonArgs, init_tracing, termination};
use toponet_scan_integrator::{Config, run};

/// Keeps the rolling occupancy grid of a robot from robot/<robot>/scan and
/// robot/<robot>/pose, and answers polar-grid queries on toponet/<robot>/polar.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    #[command(flatten)]
    common: CommonArgs,
    /// Largest |scan stamp - pose stamp| (s) for pairing.
    #[arg(long)]
    pose_tolerance: Option<f64>,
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
    if let Some(t) = args.pose_tolerance {
        config.pose_tolerance_s = t;
    }
    let session = toponet_runtime::open_session(&config.session).await?;
    run(session.clone(), config, termination()).await?;
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
    Ok(())
}
