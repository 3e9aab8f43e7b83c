//! Opening a Zenoh session from [`SessionConfig`].

use crate::{RuntimeError, SessionConfig};

/// Opens a session. Without a Zenoh configuration file: the configured
/// mode, explicit listen and connect endpoints, multicast scouting as
/// configured (off by default). With one (`zenoh_config`): the file, with
/// its endpoints replaced by `listen` and `connect` where those are given.
pub async fn open_session(cfg: &SessionConfig) -> Result<zenoh::Session, RuntimeError> {
    zenoh::open(zenoh_config(cfg)?)
        .await
        .map_err(RuntimeError::zenoh)
}

/// The Zenoh configuration [`open_session`] opens.
pub fn zenoh_config(cfg: &SessionConfig) -> Result<zenoh::Config, RuntimeError> {
    let mut z = match &cfg.zenoh_config {
        Some(path) => zenoh::Config::from_file(path).map_err(|e| {
            RuntimeError::Config(format!("Zenoh configuration {}: {e}", path.display()))
        })?,
        None => {
            if !matches!(cfg.mode.as_str(), "peer" | "client" | "router") {
                return Err(RuntimeError::Config(format!(
                    "mode {:?}: expected \"peer\", \"client\" or \"router\"",
                    cfg.mode
                )));
            }
            let mut z = zenoh::Config::default();
            set(&mut z, "mode", &cfg.mode)?;
            set(
                &mut z,
                "scouting/multicast/enabled",
                &cfg.multicast_scouting,
            )?;
            z
        }
    };
    if cfg.zenoh_config.is_none() || !cfg.listen.is_empty() {
        set(&mut z, "listen/endpoints", &cfg.listen)?;
    }
    if cfg.zenoh_config.is_none() || !cfg.connect.is_empty() {
        set(&mut z, "connect/endpoints", &cfg.connect)?;
    }
    Ok(z)
}

fn set(
    z: &mut zenoh::Config,
    key: &str,
    value: &impl serde::Serialize,
) -> Result<(), RuntimeError> {
    let value = serde_json::to_string(value).map_err(|e| RuntimeError::Config(e.to_string()))?;
    z.insert_json5(key, &value)
        .map_err(|e| RuntimeError::Config(format!("{key} = {value}: {e}")))
}
