//! What every TopoNet service shares: configuration files and flags, the
//! Zenoh session, health reports, and the glue between Zenoh samples and
//! the wire contract of `toponet-proto`.
//!
//! A service is `run(session, config, shutdown)` in its library and a thin
//! binary around it; the session is handed in (as mini-redis hands in its
//! listener) so one process can run every service on one session, or each
//! on its own.
//!
//! # Layout
//!
//! - [`config`]: the session settings every service shares and TOML loading.
//! - [`session`]: opening a peer session on explicit endpoints, multicast off.
//! - [`health`]: counters, rejected-input counts, and the task that
//!   publishes and serves them under `semantic/<robot>/health/<service>`.
//! - [`wire`]: putting and reading proto messages on Zenoh, waiting for
//!   matching subscribers or queryables before the first put.
//! - [`inbox`]: subscriptions whose samples never hold Zenoh's receive
//!   path up, bounded and counted.
//! - [`watch`]: the topo-mapper's liveliness token, declared and watched.
//! - [`cli`]: flags every binary has, and logging set-up.
//! - [`heap`]: the allocator policy every binary sets first: freed memory
//!   is kept for the next evaluation.

#![deny(missing_docs)]

pub mod cli;
pub mod config;
pub mod health;
pub mod heap;
pub mod inbox;
pub mod session;
pub mod watch;
pub mod wire;

pub use config::{SessionConfig, load_toml};
pub use health::{Health, HealthTask, serve_health};
pub use inbox::Inbox;
pub use session::open_session;
pub use wire::shutdown_of;

/// Errors of the runtime.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RuntimeError {
    /// A Zenoh call failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// A configuration file or value is invalid.
    #[error("config: {0}")]
    Config(String),
}

impl RuntimeError {
    /// Wraps a Zenoh error, without the source location zenoh appends to
    /// its messages (` at /.../orchestrator.rs:447.`), which tells an
    /// operator nothing.
    pub fn zenoh(e: impl std::fmt::Display) -> Self {
        RuntimeError::Zenoh(zenoh_message(e))
    }
}

/// A Zenoh error's message without the source location zenoh appends
/// (see [`RuntimeError::zenoh`]), for errors kept as strings.
pub fn zenoh_message(e: impl std::fmt::Display) -> String {
    without_source_location(&e.to_string()).to_string()
}

/// `message` without a trailing ` at <path>.rs:<line>` (and a final dot).
fn without_source_location(message: &str) -> &str {
    let Some(at) = message.rfind(" at ") else {
        return message;
    };
    let tail = message[at + 4..].trim_end().trim_end_matches('.');
    let is_location = tail.rsplit_once(".rs:").is_some_and(|(path, line)| {
        !path.is_empty() && !line.is_empty() && line.bytes().all(|b| b.is_ascii_digit())
    });
    if is_location {
        message[..at].trim_end()
    } else {
        message
    }
}

/// Seconds since the Unix epoch.
pub fn wall_clock() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// A key segment from a configured name (robot, worker), as a config error if invalid.
pub fn config_name(s: impl Into<String>) -> Result<toponet_proto::Name, RuntimeError> {
    toponet_proto::Name::new(s.into()).map_err(|e| RuntimeError::Config(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zenoh_errors_lose_their_source_location_only() {
        let e = RuntimeError::zenoh(
            "Unable to connect to any of [Single(tcp/192.0.2.1:7447)]!  at \
             /root/.cargo/registry/src/index/zenoh-1.10.2/src/net/runtime/orchestrator.rs:447.",
        );
        assert_eq!(
            e.to_string(),
            "zenoh: Unable to connect to any of [Single(tcp/192.0.2.1:7447)]!"
        );
        for kept in [
            "no router at tcp/10.0.0.1:7447",
            "stopped at line 3",
            "look at x.rs:12a",
        ] {
            assert_eq!(without_source_location(kept), kept);
        }
    }
}
