//! `toponet get`: read the semantic map (or any key) from a running system,
//! as any Zenoh client would.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use clap::builder::ArgPredicate;
use toponet_proto::NodeSemantics;
use toponet_runtime::{SessionConfig, open_session};
use zenoh::query::ConsolidationMode;

use crate::place_cmd::write_json;

#[derive(Args, Debug)]
pub struct GetArgs {
    /// Key expression to get.
    #[arg(default_value = "semantic/r1/**")]
    pub key: String,
    /// Endpoint of a TopoNet session or router; with --zenoh-config the
    /// file's own endpoints unless given.
    #[arg(long, value_name = "ENDPOINT", default_value = DEFAULT_ENDPOINT,
          default_value_if("zenoh_config", ArgPredicate::IsPresent, None))]
    pub connect: Option<String>,
    /// Zenoh mode of this session: client (through a router or peer) or
    /// peer. A --zenoh-config file sets its own.
    #[arg(long, default_value = "client", value_parser = ["client", "peer"], conflicts_with = "zenoh_config")]
    pub mode: String,
    /// A Zenoh configuration file (json5) instead of --mode (e.g. with TLS);
    /// --connect, where given, replaces its endpoints.
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Seconds to wait for replies.
    #[arg(long, default_value_t = 10)]
    pub timeout: u64,
    /// Write the nodes' semantics (places and placeholders, sorted by id;
    /// the format of `toponet demo --dump`) to PATH instead of printing.
    #[arg(long, value_name = "PATH")]
    pub nodes_out: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct PutArgs {
    /// Key expression to put on.
    pub key: String,
    /// The payload (e.g. a JSON pose); `@FILE` reads it from a file.
    pub payload: String,
    /// Endpoint of a TopoNet session or router; with --zenoh-config the
    /// file's own endpoints unless given.
    #[arg(long, value_name = "ENDPOINT", default_value = DEFAULT_ENDPOINT,
          default_value_if("zenoh_config", ArgPredicate::IsPresent, None))]
    pub connect: Option<String>,
    /// Zenoh mode of this session: client or peer. A --zenoh-config file
    /// sets its own.
    #[arg(long, default_value = "client", value_parser = ["client", "peer"], conflicts_with = "zenoh_config")]
    pub mode: String,
    /// A Zenoh configuration file (json5) instead of --mode (e.g. with TLS);
    /// --connect, where given, replaces its endpoints.
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Put it this many times.
    #[arg(long, default_value_t = 1)]
    pub repeat: usize,
}

/// Where `get` and `put` connect without --connect or a configuration file.
const DEFAULT_ENDPOINT: &str = "tcp/127.0.0.1:7447";

/// The session of `get` and `put`. `connect` is `None` only beside a
/// configuration file without --connect (clap's `default_value_if`), and
/// then the file's own endpoints stand.
fn session_config(
    mode: &str,
    connect: &Option<String>,
    zenoh_config: &Option<PathBuf>,
) -> SessionConfig {
    SessionConfig {
        mode: mode.into(),
        connect: connect.iter().cloned().collect(),
        zenoh_config: zenoh_config.clone(),
        ..SessionConfig::default()
    }
}

/// Where a session of `get` or `put` goes, for messages.
fn destination(connect: &Option<String>, zenoh_config: &Option<PathBuf>) -> String {
    match (connect, zenoh_config) {
        (Some(c), _) => c.clone(),
        (None, Some(f)) => format!("the endpoints of {}", f.display()),
        (None, None) => "no endpoint".to_string(),
    }
}

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")
}

/// `toponet put`: publishes a payload, as any Zenoh client could (the
/// access-control test uses it as the intruder).
pub fn put(a: &PutArgs) -> anyhow::Result<()> {
    let payload = match a.payload.strip_prefix('@') {
        Some(f) => std::fs::read(f).with_context(|| format!("reading {f}"))?,
        None => a.payload.clone().into_bytes(),
    };
    runtime()?.block_on(async {
        toponet_runtime::cli::init_tracing_or("warn");
        let session = open_session(&session_config(&a.mode, &a.connect, &a.zenoh_config))
            .await
            .with_context(|| {
                format!("connecting to {}", destination(&a.connect, &a.zenoh_config))
            })?;
        for _ in 0..a.repeat {
            session
                .put(&a.key, payload.clone())
                .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
                .await
                .map_err(|e| anyhow::anyhow!("put {}: {e}", a.key))?;
        }
        // Let the puts leave before the session closes.
        tokio::time::sleep(Duration::from_millis(200)).await;
        session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        eprintln!("put {} x{} ({} bytes)", a.key, a.repeat, payload.len());
        anyhow::Ok(())
    })
}

pub fn get(a: &GetArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        toponet_runtime::cli::init_tracing_or("warn");
        let session = open_session(&session_config(&a.mode, &a.connect, &a.zenoh_config))
            .await
            .with_context(|| format!("connecting to {}", destination(&a.connect, &a.zenoh_config)))?;
        let replies = session
            .get(&a.key)
            .consolidation(ConsolidationMode::None)
            .timeout(Duration::from_secs(a.timeout))
            .await
            .map_err(|e| anyhow::anyhow!("get {}: {e}", a.key))?;
        let mut values: BTreeMap<String, Vec<u8>> = BTreeMap::new();
        while let Ok(r) = replies.recv_async().await {
            match r.result() {
                Ok(s) => {
                    values.insert(
                        s.key_expr().as_str().to_string(),
                        s.payload().to_bytes().to_vec(),
                    );
                }
                Err(e) => eprintln!(
                    "error reply: {}",
                    e.payload().try_to_string().unwrap_or_default()
                ),
            }
        }
        session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        match &a.nodes_out {
            None => {
                for (k, v) in &values {
                    println!("{k} {}", String::from_utf8_lossy(v));
                }
                eprintln!("{} values", values.len());
                if values.is_empty() {
                    eprintln!(
                        "nothing answered {} in {} s: is a TopoNet session reachable at {} ({}), and does the key match (e.g. 'semantic/r1/**')?",
                        a.key,
                        a.timeout,
                        destination(&a.connect, &a.zenoh_config),
                        match &a.zenoh_config {
                            Some(_) => "the file's mode".to_string(),
                            None => format!("{} mode", a.mode),
                        }
                    );
                }
            }
            Some(p) => {
                let mut nodes: BTreeMap<u64, NodeSemantics> = BTreeMap::new();
                for (k, v) in &values {
                    if k.contains("/places/") || k.contains("/placeholders/") {
                        let n: NodeSemantics = toponet_proto::decode_json(v)
                            .with_context(|| format!("{k} is not a node's semantics"))?;
                        nodes.insert(n.id, n);
                    }
                }
                let list: Vec<serde_json::Value> = nodes
                    .values()
                    .map(serde_json::to_value)
                    .collect::<Result<_, _>>()?;
                write_json(p, &serde_json::Value::Array(list))?;
                eprintln!(
                    "wrote {} ({} nodes of {} values)",
                    p.display(),
                    nodes.len(),
                    values.len()
                );
            }
        }
        anyhow::Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use toponet_runtime::session::zenoh_config;

    #[derive(clap::Parser)]
    struct Get {
        #[command(flatten)]
        args: GetArgs,
    }

    /// The endpoints a `get` session gets from these command-line options,
    /// and where its messages say it goes.
    fn endpoints(options: &[&str]) -> (String, String) {
        use clap::Parser;
        let a = Get::try_parse_from(std::iter::once("get").chain(options.iter().copied()))
            .expect("valid options")
            .args;
        let cfg = session_config(&a.mode, &a.connect, &a.zenoh_config);
        let z = zenoh_config(&cfg).expect("a valid configuration");
        let endpoints = z
            .get_json("connect/endpoints")
            .expect("connect/endpoints is set");
        (endpoints, destination(&a.connect, &a.zenoh_config))
    }

    #[test]
    fn a_configuration_file_keeps_its_endpoints_unless_connect_is_given() {
        let path = std::env::temp_dir().join(format!("toponet-get-{}.json5", std::process::id()));
        std::fs::write(
            &path,
            r#"{ mode: "client", connect: { endpoints: ["tcp/10.7.7.7:7447"] } }"#,
        )
        .unwrap();
        let file = path.to_str().unwrap();
        let (kept, kept_to) = endpoints(&["--zenoh-config", file]);
        let (replaced, _) = endpoints(&["--zenoh-config", file, "--connect", "tcp/10.8.8.8:7447"]);
        let (plain, plain_to) = endpoints(&[]);
        std::fs::remove_file(&path).unwrap();
        assert!(kept.contains("10.7.7.7"), "{kept}");
        assert!(
            replaced.contains("10.8.8.8") && !replaced.contains("10.7.7.7"),
            "{replaced}"
        );
        assert!(plain.contains("127.0.0.1:7447"), "{plain}");
        assert_eq!(plain_to, DEFAULT_ENDPOINT);
        assert!(kept_to.contains("the endpoints of"), "{kept_to}");
    }
}
