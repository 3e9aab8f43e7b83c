//! `toponet get`: read the semantic map (or any key) from a running system,
//! as any Zenoh client would.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Args;
use clap::builder::ArgPredicate;
use toponet_proto::{NodeSemantics, keys};
use toponet_runtime::{SessionConfig, open_session};
use zenoh::query::ConsolidationMode;

use crate::check;
use crate::place_cmd::write_json;

/// Log filter of the one-shot client commands when `RUST_LOG` is unset:
/// warnings, except zenoh's own lines about an endpoint it cannot reach,
/// which the command's error says once, with the endpoint.
pub(crate) const CLIENT_LOG: &str = "warn,zenoh::net::runtime::orchestrator=error";

/// Where a client command (`get`, `put`, `status`) connects.
#[derive(Args, Debug, Clone)]
pub struct ClientArgs {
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
}

#[derive(Args, Debug)]
pub struct GetArgs {
    /// Key expression to get.
    #[arg(default_value = "semantic/r1/**")]
    pub key: String,
    #[command(flatten)]
    pub client: ClientArgs,
    /// Seconds to wait for replies at most: the query ends sooner once
    /// every queryable it reached has replied (at once where it reached
    /// none). Nothing answered: exit status 1.
    #[arg(long, default_value_t = 10)]
    pub timeout: u64,
    /// Write the nodes' semantics (places and placeholders, sorted by id;
    /// the format of `toponet demo --dump`) to PATH instead of printing
    /// (not written where nothing answered).
    #[arg(long, value_name = "PATH")]
    pub nodes_out: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct PutArgs {
    /// Key expression to put on.
    pub key: String,
    /// The payload (e.g. a JSON pose); `@FILE` reads it from a file.
    pub payload: String,
    #[command(flatten)]
    pub client: ClientArgs,
    /// Put it this many times (at least 1).
    #[arg(long, default_value_t = 1, value_parser = check::at_least_one)]
    pub repeat: usize,
}

/// Where `get` and `put` connect without --connect or a configuration file.
const DEFAULT_ENDPOINT: &str = "tcp/127.0.0.1:7447";

/// The key expression and the endpoint, checked before connecting: a
/// malformed one is refused with what one looks like, not with Zenoh's
/// internal error after a connection attempt.
pub(crate) fn check_target(key: &str, connect: &Option<String>) -> anyhow::Result<()> {
    // A selector's parameters (`...?from=3`) are not part of the key.
    let expression = key.split_once('?').map_or(key, |(k, _)| k);
    if zenoh::key_expr::KeyExpr::try_from(expression).is_err() {
        bail!(
            "{key:?} is not a Zenoh key expression: chunks separated by '/', none empty, \
             '*' and '**' as whole chunks, no trailing '/' (e.g. 'semantic/r1/**')"
        );
    }
    if let Some(c) = connect {
        check::endpoint("--connect", c)?;
    }
    Ok(())
}

impl ClientArgs {
    /// The session. `connect` is `None` only beside a configuration file
    /// without --connect (clap's `default_value_if`), and then the file's
    /// own endpoints stand.
    pub(crate) fn session_config(&self) -> SessionConfig {
        SessionConfig {
            mode: self.mode.clone(),
            connect: self.connect.iter().cloned().collect(),
            zenoh_config: self.zenoh_config.clone(),
            ..SessionConfig::default()
        }
    }

    /// Opens the session; where nothing accepted the connection, the error
    /// says what to look for.
    pub(crate) async fn open(&self) -> anyhow::Result<zenoh::Session> {
        open_session(&self.session_config())
            .await
            .map_err(|e| anyhow::anyhow!(self.unreachable(&e)))
    }

    fn unreachable(&self, e: &dyn std::fmt::Display) -> String {
        let (destination, mode) = (self.destination(), self.mode_of());
        let e = e.to_string();
        if e.contains("Unable to connect") {
            format!(
                "connecting to {destination} ({mode}): nothing accepted the connection. Is a \
                 TopoNet session or router listening there (e.g. `toponet demo --linger`, \
                 `deploy/run-local.sh`)? (Zenoh: {e})"
            )
        } else {
            format!("opening a Zenoh session to {destination} ({mode}): {e}")
        }
    }

    /// Where the session goes, for messages.
    pub(crate) fn destination(&self) -> String {
        match (&self.connect, &self.zenoh_config) {
            (Some(c), _) => c.clone(),
            (None, Some(f)) => format!("the endpoints of {}", f.display()),
            (None, None) => "no endpoint".to_string(),
        }
    }

    /// The session's mode, for messages.
    pub(crate) fn mode_of(&self) -> String {
        match &self.zenoh_config {
            Some(_) => "the file's mode".to_string(),
            None => format!("{} mode", self.mode),
        }
    }
}

pub(crate) fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")
}

/// Routers and peers the session is connected to.
pub(crate) async fn links(session: &zenoh::Session) -> usize {
    let info = session.info();
    info.routers_zid().await.count() + info.peers_zid().await.count()
}

/// What `put` can say it did: Zenoh confirms no delivery, so it says
/// whether the session reached any router or peer and whether it knew of
/// a subscriber of the key.
fn put_report(what: &str, links: usize, matched: bool, dest: &str, mode: &str) -> String {
    if links == 0 {
        format!(
            "warning: put {what} reached nobody: this session ({mode}) was connected to no \
             router or peer at {dest}"
        )
    } else if !matched {
        format!(
            "warning: put {what}, but no subscriber of it was known to this session: \
             it may have reached nobody"
        )
    } else {
        format!("put {what}; a subscriber of it was known (Zenoh does not confirm delivery)")
    }
}

/// `toponet put`: publishes a payload, as any Zenoh client could (the
/// access-control test uses it as the intruder).
pub fn put(a: &PutArgs) -> anyhow::Result<()> {
    let payload = match a.payload.strip_prefix('@') {
        Some(f) => std::fs::read(f).with_context(|| format!("reading {f}"))?,
        None => a.payload.clone().into_bytes(),
    };
    check_target(&a.key, &a.client.connect)?;
    runtime()?.block_on(async {
        toponet_runtime::cli::init_tracing_or(CLIENT_LOG);
        let session = a.client.open().await?;
        let publisher = session
            .declare_publisher(&a.key)
            .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
            .await
            .map_err(|e| anyhow::anyhow!("put {}: {e}", a.key))?;
        for _ in 0..a.repeat {
            publisher
                .put(payload.clone())
                .await
                .map_err(|e| anyhow::anyhow!("put {}: {e}", a.key))?;
        }
        // Let the puts leave before the session closes.
        tokio::time::sleep(Duration::from_millis(200)).await;
        let matched = publisher
            .matching_status()
            .await
            .map(|m| m.matching())
            .unwrap_or(false);
        let links = links(&session).await;
        drop(publisher);
        session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        let what = format!("{} x{} ({} bytes)", a.key, a.repeat, payload.len());
        eprintln!(
            "{}",
            put_report(
                &what,
                links,
                matched,
                &a.client.destination(),
                &a.client.mode_of()
            )
        );
        anyhow::Ok(())
    })
}

/// What answered one query: values as (key, payload) in arrival order,
/// and the error replies' messages.
pub(crate) struct Replies {
    pub values: Vec<(String, Vec<u8>)>,
    pub errors: Vec<String>,
}

/// Every reply to `key` within `timeout` (Zenoh ends the query sooner once
/// every queryable it reached has replied).
pub(crate) async fn collect_replies(
    session: &zenoh::Session,
    key: &str,
    timeout: Duration,
) -> anyhow::Result<Replies> {
    let replies = session
        .get(key)
        .consolidation(ConsolidationMode::None)
        .timeout(timeout)
        .await
        .map_err(|e| anyhow::anyhow!("get {key}: {e}"))?;
    let mut out = Replies {
        values: Vec::new(),
        errors: Vec::new(),
    };
    while let Ok(r) = replies.recv_async().await {
        match r.result() {
            Ok(s) => out.values.push((
                s.key_expr().as_str().to_string(),
                s.payload().to_bytes().to_vec(),
            )),
            Err(e) => out
                .errors
                .push(e.payload().try_to_string().unwrap_or_default().into_owned()),
        }
    }
    Ok(out)
}

/// Why `get` got no value: how long its query took against the timeout,
/// error replies, and whether the session reached any router or peer.
pub(crate) struct Unanswered<'a> {
    pub key: &'a str,
    pub waited: Duration,
    pub timeout: Duration,
    pub error_replies: usize,
    pub links: usize,
    pub destination: String,
    pub mode: String,
}

impl std::fmt::Display for Unanswered<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (key, secs, timeout) = (self.key, self.waited.as_secs_f64(), self.timeout.as_secs());
        match self.error_replies {
            0 => write!(f, "nothing answered {key}")?,
            n => write!(f, "only {n} error replies answered {key}")?,
        }
        // Zenoh ends a query at its timeout, or sooner once every
        // queryable it reached has replied (at once where it reached none).
        if self.waited + Duration::from_millis(100) >= self.timeout {
            write!(f, ": no value came within the --timeout of {timeout} s")?;
        } else {
            write!(
                f,
                ": the query ended after {secs:.1} s, before the --timeout of {timeout} s \
                 (Zenoh ends it once every queryable it reached has replied, at once where it \
                 reached none)"
            )?;
        }
        if self.links == 0 {
            write!(f, "; this session was connected to no router or peer")?;
        }
        write!(
            f,
            ". Is a TopoNet session reachable at {} ({}), and does the key match (e.g. 'semantic/r1/**')?",
            self.destination, self.mode
        )
    }
}

pub fn get(a: &GetArgs) -> anyhow::Result<()> {
    if let Some(p) = &a.nodes_out {
        check::output_file("--nodes-out", p)?;
    }
    check_target(&a.key, &a.client.connect)?;
    runtime()?.block_on(async {
        toponet_runtime::cli::init_tracing_or(CLIENT_LOG);
        let session = a.client.open().await?;
        let asked = Instant::now();
        let replies = collect_replies(&session, &a.key, Duration::from_secs(a.timeout)).await?;
        for e in &replies.errors {
            eprintln!("error reply: {e}");
        }
        let error_replies = replies.errors.len();
        let values: BTreeMap<String, Vec<u8>> = replies.values.into_iter().collect();
        let waited = asked.elapsed();
        let links = links(&session).await;
        session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        if values.is_empty() {
            bail!(
                "{}",
                Unanswered {
                    key: &a.key,
                    waited,
                    timeout: Duration::from_secs(a.timeout),
                    error_replies,
                    links,
                    destination: a.client.destination(),
                    mode: a.client.mode_of(),
                }
            );
        }
        match &a.nodes_out {
            None => {
                for (k, v) in &values {
                    println!("{k} {}", String::from_utf8_lossy(v));
                }
                eprintln!("{} values", values.len());
            }
            Some(p) => {
                let mut nodes: BTreeMap<u64, NodeSemantics> = BTreeMap::new();
                for (k, v) in &values {
                    if keys::parse_semantic_node(k).is_some() {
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
        let cfg = a.client.session_config();
        let z = zenoh_config(&cfg).expect("a valid configuration");
        let endpoints = z
            .get_json("connect/endpoints")
            .expect("connect/endpoints is set");
        (endpoints, a.client.destination())
    }

    fn get_args(options: &[&str]) -> GetArgs {
        use clap::Parser;
        Get::try_parse_from(std::iter::once("get").chain(options.iter().copied()))
            .expect("valid options")
            .args
    }

    /// Against a session with one queryable: its value is read, and a key
    /// nothing answers fails, saying so.
    #[test]
    fn get_reads_what_answers_and_fails_where_nothing_does() {
        let rt = runtime().unwrap();
        let endpoint = format!("tcp/127.0.0.1:{}", toponet_embedded::free_port());
        let server = rt.block_on(async {
            let s = open_session(&SessionConfig {
                listen: vec![endpoint.clone()],
                ..SessionConfig::default()
            })
            .await
            .unwrap();
            let q = s.declare_queryable("toponet-test/answer").await.unwrap();
            tokio::spawn(async move {
                while let Ok(query) = q.recv_async().await {
                    query.reply("toponet-test/answer", "42").await.unwrap();
                }
            });
            s
        });
        let answered = get(&get_args(&[
            "--connect",
            &endpoint,
            "--timeout",
            "60",
            "toponet-test/**",
        ]));
        assert!(answered.is_ok(), "{answered:?}");
        let e = get(&get_args(&[
            "--connect",
            &endpoint,
            "--timeout",
            "60",
            "toponet-nothing/**",
        ]))
        .unwrap_err()
        .to_string();
        assert!(e.starts_with("nothing answered toponet-nothing/**"), "{e}");
        assert!(e.contains(&endpoint) && e.contains("client mode"), "{e}");
        rt.block_on(async { server.close().await }).unwrap();
    }

    #[test]
    fn an_unanswered_get_says_how_long_it_waited() {
        let u = |waited_ms, error_replies, links| {
            Unanswered {
                key: "semantic/r1/**",
                waited: Duration::from_millis(waited_ms),
                timeout: Duration::from_secs(10),
                error_replies,
                links,
                destination: "tcp/127.0.0.1:1".into(),
                mode: "peer mode".into(),
            }
            .to_string()
        };
        let early = u(20, 0, 0);
        assert!(
            early.starts_with("nothing answered semantic/r1/**: the query ended after 0.0 s, before the --timeout of 10 s"),
            "{early}"
        );
        assert!(early.contains("connected to no router or peer"), "{early}");
        assert!(early.contains("tcp/127.0.0.1:1 (peer mode)"), "{early}");
        let late = u(10_002, 2, 1);
        assert!(
            late.starts_with("only 2 error replies answered semantic/r1/**: no value came within the --timeout of 10 s"),
            "{late}"
        );
        assert!(!late.contains("no router or peer"), "{late}");
    }

    #[test]
    fn put_claims_no_more_than_it_knows() {
        let r =
            |links, matched| put_report("k x1 (2 bytes)", links, matched, "tcp/h:1", "peer mode");
        assert_eq!(
            r(0, false),
            "warning: put k x1 (2 bytes) reached nobody: this session (peer mode) was \
             connected to no router or peer at tcp/h:1"
        );
        assert!(
            r(1, false).starts_with("warning:") && r(1, false).contains("may have reached nobody")
        );
        assert!(
            !r(1, true).starts_with("warning:") && r(1, true).contains("does not confirm delivery")
        );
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
