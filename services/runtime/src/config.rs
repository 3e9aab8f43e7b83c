//! Session settings shared by every service, and TOML loading.

use std::path::Path;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::RuntimeError;

/// How a service's Zenoh session connects (DESIGN.md section 7: explicit
/// endpoints, multicast scouting off).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SessionConfig {
    /// `"peer"` (default) or `"client"`.
    pub mode: String,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447`.
    pub listen: Vec<String>,
    /// Endpoints to connect to.
    pub connect: Vec<String>,
    /// Multicast scouting (off unless asked for).
    pub multicast_scouting: bool,
    /// A Zenoh configuration file (json5), e.g. one of `deploy/zenoh/`.
    /// With a file, the file decides mode, scouting, access control and
    /// TLS; `listen` and `connect`, where non-empty, replace its endpoints.
    pub zenoh_config: Option<std::path::PathBuf>,
}

impl Default for SessionConfig {
    fn default() -> Self {
        SessionConfig {
            mode: "peer".into(),
            listen: Vec::new(),
            connect: Vec::new(),
            multicast_scouting: false,
            zenoh_config: None,
        }
    }
}

/// Reads a TOML file into `T`, or `T::default()` without a file.
pub fn load_toml<T: DeserializeOwned + Default>(path: Option<&Path>) -> Result<T, RuntimeError> {
    let Some(path) = path else {
        return Ok(T::default());
    };
    let text = std::fs::read_to_string(path)
        .map_err(|e| RuntimeError::Config(format!("reading {}: {e}", path.display())))?;
    toml::from_str(&text).map_err(|e| RuntimeError::Config(format!("{}: {e}", path.display())))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Default, Deserialize, PartialEq)]
    #[serde(default, deny_unknown_fields)]
    struct Svc {
        robot: String,
        session: SessionConfig,
    }

    #[test]
    fn toml_fills_defaults_and_rejects_unknown_fields() {
        let dir = std::env::temp_dir().join(format!("toponet-runtime-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("a.toml");
        std::fs::write(
            &p,
            "robot = \"r2\"\n[session]\nconnect = [\"tcp/127.0.0.1:7447\"]\n",
        )
        .unwrap();
        let s: Svc = load_toml(Some(&p)).unwrap();
        assert_eq!(s.robot, "r2");
        assert_eq!(s.session.mode, "peer");
        assert_eq!(s.session.connect, vec!["tcp/127.0.0.1:7447".to_string()]);
        assert!(!s.session.multicast_scouting);
        std::fs::write(&p, "robt = \"r2\"\n").unwrap();
        assert!(load_toml::<Svc>(Some(&p)).is_err());
        assert_eq!(load_toml::<Svc>(None).unwrap(), Svc::default());
    }
}
