//! Loaders for directories in the COLD-Stockholm format: floor maps, room
//! outlines, topological maps and the dataset that ties them together.
//!
//! The format is described in `data/cold-stockholm/README.md`. Every
//! malformed file is a [`ColdError`] naming the file and, where the fault
//! sits on one line, the line number.

mod dataset;
mod floor_map;
mod rooms;
mod topo;

use std::path::{Path, PathBuf};

pub use dataset::{Dataset, Sequence, default_data_dir};
pub use floor_map::{FloorMap, MapMetadata};
pub use rooms::{Room, RoomOutlines};
pub use topo::{TopoMap, TopoMapStats, TopoNode};

/// Why a COLD file could not be loaded. Like every error type of the
/// project, it prints its cause in its own message and does not also return
/// it as `source()`, so one `{e}` says everything and a chain printer
/// (`{e:#}` of anyhow) says it once.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ColdError {
    /// The file could not be read.
    #[error("{}: {error}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error (in the message, not a `source()`).
        error: std::io::Error,
    },
    /// A line of the file is malformed.
    #[error("{}:{line}: {message}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// The file as a whole is malformed (a field is missing, an image
    /// cannot be decoded, a directory has no sequences).
    #[error("{}: {message}", path.display())]
    Invalid {
        /// The file or directory.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

impl ColdError {
    pub(crate) fn io(path: &Path, error: std::io::Error) -> Self {
        ColdError::Io {
            path: path.to_path_buf(),
            error,
        }
    }

    pub(crate) fn parse(path: &Path, line: usize, message: impl Into<String>) -> Self {
        ColdError::Parse {
            path: path.to_path_buf(),
            line,
            message: message.into(),
        }
    }

    pub(crate) fn invalid(path: &Path, message: impl Into<String>) -> Self {
        ColdError::Invalid {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }

    /// The file the error is about.
    pub fn path(&self) -> &Path {
        match self {
            ColdError::Io { path, .. }
            | ColdError::Parse { path, .. }
            | ColdError::Invalid { path, .. } => path,
        }
    }

    /// The 1-based line number, when the fault sits on one line.
    pub fn line(&self) -> Option<usize> {
        match self {
            ColdError::Parse { line, .. } => Some(*line),
            _ => None,
        }
    }
}

pub(crate) fn read_text(path: &Path) -> Result<String, ColdError> {
    std::fs::read_to_string(path).map_err(|e| ColdError::io(path, e))
}

/// The class code of a room id `floor-CLASS-n` (`"4-1PO-2"` → `"1PO"`).
pub(crate) fn room_id_class(room_id: &str) -> Option<&str> {
    let mut parts = room_id.split('-');
    let (_floor, class, n) = (parts.next()?, parts.next()?, parts.next()?);
    if parts.next().is_some() || class.is_empty() || n.is_empty() {
        return None;
    }
    Some(class)
}

/// `Err` with what is wrong when `code` is not one of the COLD room class
/// codes of the data README (the one table in [`crate::classes`]). Codes
/// that map to no class of a setup (`EV`, `UN`, ...) are valid: they mark a
/// node of unknown class.
pub(crate) fn check_room_code(code: &str) -> Result<(), String> {
    if crate::classes::is_room_code(code) {
        return Ok(());
    }
    let known: Vec<&str> = crate::classes::room_codes().collect();
    Err(format!(
        "class code {code:?} is not a COLD code (known: {})",
        known.join(", ")
    ))
}

#[cfg(test)]
pub(crate) mod test_dir {
    //! Unique scratch directories for tests that write malformed files.

    use std::path::PathBuf;
    use std::sync::atomic::{AtomicUsize, Ordering};

    static COUNTER: AtomicUsize = AtomicUsize::new(0);

    /// A fresh, empty directory under the system temp dir.
    pub fn fresh(tag: &str) -> PathBuf {
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let dir =
            std::env::temp_dir().join(format!("toponet-mapping-{tag}-{}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn room_ids_split_into_floor_class_and_number() {
        assert_eq!(room_id_class("4-1PO-2"), Some("1PO"));
        assert_eq!(room_id_class("floor-CR-1"), Some("CR"));
        assert_eq!(room_id_class("4-1PO"), None);
        assert_eq!(room_id_class("4-1PO-2-3"), None);
        assert_eq!(room_id_class("4--2"), None);
    }

    #[test]
    fn room_codes_are_checked_against_the_one_table() {
        for code in ["DW", "1PO", "LMR", "EV", "ST", "UN", "KT"] {
            assert_eq!(check_room_code(code), Ok(()), "{code}");
        }
        for code in ["XYZ", "cr", ""] {
            let m = check_room_code(code).unwrap_err();
            assert!(m.contains(&format!("{code:?}")), "{m}");
            assert!(
                m.contains("known: DW, CR, 1PO,") && m.ends_with("ST, UN)"),
                "{m}"
            );
        }
    }
}
