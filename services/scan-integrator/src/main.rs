//! `toponet-scan-integrator`: the rolling occupancy grid of one robot as a service.

use clap::Parser;
use toponet_runtime::cli::{CommonArgs, serve};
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
    let args = Args::parse();
    serve(
        &args.common,
        |config: &mut Config| {
            if let Some(t) = args.pose_tolerance {
                config.pose_tolerance_s = t;
            }
        },
        run,
    )
    .await?;
    Ok(())
}
