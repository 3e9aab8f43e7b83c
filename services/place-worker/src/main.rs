//! `toponet-place-worker`: the local place model as a service.

use clap::Parser;
use toponet_place_worker::{Config, run};
use toponet_runtime::cli::{CommonArgs, init_tracing, termination};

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
    let session = toponet_runtime::open_session(&config.session).await?;
    run(session.clone(), config, termination()).await?;
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
    Ok(())
}
