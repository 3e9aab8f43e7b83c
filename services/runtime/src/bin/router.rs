//! `toponet-router`: a Zenoh router for multi-host deployments. It is a
//! session in router mode of the very zenoh version the services link (so
//! versions cannot drift); nothing of TopoNet runs in it.

use std::path::PathBuf;

use clap::Parser;
use toponet_runtime::cli::{init_tracing, termination};
use toponet_runtime::{SessionConfig, open_session};

/// Routes between the Zenoh sessions of robots, compute hosts and clients.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// Zenoh configuration (json5) with `mode: "router"`, e.g.
    /// deploy/zenoh/router.json5 (its access control and TLS apply).
    #[arg(long, value_name = "FILE")]
    zenoh_config: Option<PathBuf>,
    /// Endpoint to listen on (repeatable); replaces the file's. Default
    /// without a file: tcp/0.0.0.0:7447.
    #[arg(long, value_name = "ENDPOINT")]
    listen: Vec<String>,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    init_tracing();
    let args = Args::parse();
    let mut cfg = SessionConfig {
        mode: "router".into(),
        listen: args.listen,
        zenoh_config: args.zenoh_config,
        ..SessionConfig::default()
    };
    if cfg.zenoh_config.is_none() && cfg.listen.is_empty() {
        cfg.listen = vec!["tcp/0.0.0.0:7447".into()];
    }
    let z = toponet_runtime::session::zenoh_config(&cfg)?;
    let mode = z.get_json("mode").unwrap_or_default();
    if mode.trim_matches('"') != "router" {
        anyhow::bail!("the Zenoh configuration sets mode {mode}; a router needs \"router\"");
    }
    let session = open_session(&cfg).await?;
    tracing::info!(zid = %session.zid(), "router up");
    termination().await;
    session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(())
}
