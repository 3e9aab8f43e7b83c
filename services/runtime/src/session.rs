//! Opening a Zenoh session from [`SessionConfig`].

use crate::{RuntimeError, SessionConfig};

/// Opens a session: the configured mode, explicit listen and connect
/// endpoints, multicast scouting as configured (off by default).
pub async fn open_session(cfg: &SessionConfig) -> Result<zenoh::Session, RuntimeError> {
    if !matches!(cfg.mode.as_str(), "peer" | "client") {
        return Err(RuntimeError::Config(format!(
            "mode {:?}: expected \"peer\" or \"client\"",
            cfg.mode
        )));
    }
    let mut z = zenoh::Config::default();
    set(&mut z, "mode", &cfg.mode)?;
    set(&mut z, "listen/endpoints", &cfg.listen)?;
    set(&mut z, "connect/endpoints", &cfg.connect)?;
    set(
        &mut z,
        "scouting/multicast/enabled",
        &cfg.multicast_scouting,
    )?;
    zenoh::open(z).await.map_err(RuntimeError::zenoh)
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
