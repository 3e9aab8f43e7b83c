//! Flags every service binary has, and logging set-up.

use std::path::PathBuf;

use crate::{RuntimeError, SessionConfig};

/// Common flags (flatten into a binary's clap arguments).
#[derive(Clone, Debug, Default, clap::Args)]
pub struct CommonArgs {
    /// TOML configuration file; flags override its values.
    #[arg(long, short = 'c', value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Robot name (the `<robot>` in every key).
    #[arg(long)]
    pub robot: Option<String>,
    /// Endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable).
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable).
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Zenoh mode: peer (default) or client.
    #[arg(long)]
    pub mode: Option<String>,
    /// Turn multicast scouting on (off by default).
    #[arg(long)]
    pub multicast_scouting: bool,
    /// A Zenoh configuration file (json5, e.g. deploy/zenoh/*.json5): mode,
    /// scouting, access control and TLS come from it; --listen and
    /// --connect replace its endpoints.
    #[arg(long, value_name = "FILE", conflicts_with_all = ["mode", "multicast_scouting"])]
    pub zenoh_config: Option<PathBuf>,
}

impl CommonArgs {
    /// Applies the session flags over `session`.
    pub fn apply(&self, session: &mut SessionConfig) {
        if !self.listen.is_empty() {
            session.listen = self.listen.clone();
        }
        if !self.connect.is_empty() {
            session.connect = self.connect.clone();
        }
        if let Some(m) = &self.mode {
            session.mode = m.clone();
        }
        if self.multicast_scouting {
            session.multicast_scouting = true;
        }
        if let Some(f) = &self.zenoh_config {
            session.zenoh_config = Some(f.clone());
        }
    }
}

/// Logs to stderr, filtered by `RUST_LOG` (default `info`).
pub fn init_tracing() {
    init_tracing_or("info");
}

/// Logs to stderr, filtered by `RUST_LOG`, else by `default` (e.g. `warn`
/// where a progress display owns the terminal). Colours only on a terminal:
/// a log file, a pipe or journald gets plain text.
pub fn init_tracing_or(default: &str) {
    use std::io::IsTerminal;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .try_init();
}

/// Resolves on Ctrl-C (or SIGTERM on Unix).
pub async fn termination() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// What the configuration of every service has: a robot name and a session.
pub trait ServiceConfig: serde::de::DeserializeOwned + Default {
    /// The robot name (the `<robot>` in every key).
    fn robot_mut(&mut self) -> &mut String;
    /// The Zenoh session settings.
    fn session_mut(&mut self) -> &mut SessionConfig;
}

/// Implements [`ServiceConfig`] for a config struct with `robot` and `session` fields.
#[macro_export]
macro_rules! service_config {
    ($t:ty) => {
        impl $crate::cli::ServiceConfig for $t {
            fn robot_mut(&mut self) -> &mut String {
                &mut self.robot
            }
            fn session_mut(&mut self) -> &mut $crate::SessionConfig {
                &mut self.session
            }
        }
    };
}

/// The whole body of a service binary: the heap policy
/// ([`crate::heap::keep_freed_memory`]), logging, the TOML file, the common
/// flags and then the service's own (`overrides`), the session, `run` until
/// Ctrl-C or SIGTERM, and closing the session.
pub async fn serve<C, F, Fut>(
    common: &CommonArgs,
    overrides: impl FnOnce(&mut C),
    run: F,
) -> Result<(), RuntimeError>
where
    C: ServiceConfig,
    F: FnOnce(zenoh::Session, C, std::pin::Pin<Box<dyn Future<Output = ()> + Send>>) -> Fut,
    Fut: Future<Output = Result<(), RuntimeError>>,
{
    let heap = crate::heap::keep_freed_memory();
    init_tracing();
    tracing::debug!("heap policy: {heap:?}");
    let mut config: C = crate::load_toml(common.config.as_deref())?;
    common.apply(config.session_mut());
    if let Some(r) = &common.robot {
        *config.robot_mut() = r.clone();
    }
    overrides(&mut config);
    let session = crate::open_session(config.session_mut()).await?;
    run(session.clone(), config, Box::pin(termination())).await?;
    session.close().await.map_err(RuntimeError::zenoh)
}
