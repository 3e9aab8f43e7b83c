//! A COLD-format directory: `floors/floorF/` maps and outlines and
//! `topomaps/floorF_<name>/` sequences.

use std::path::{Path, PathBuf};

use super::floor_map::yaml_of;
use super::{ColdError, FloorMap, RoomOutlines, TopoMap};

/// Where the dataset is when nobody says: `$TOPONET_DATA` if set; else the
/// vendored `data/cold-stockholm` of the first ancestor of the current
/// directory that has one (a checkout, wherever it is); else the one of the
/// source tree this crate was built from.
///
/// The path fixed at compile time comes last because it can name the wrong
/// tree: cargo reuses a workspace member's build across checkouts that share
/// a target directory, so a fresh clone's tests would read (or miss) the
/// data of whichever clone was built first.
pub fn default_data_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("TOPONET_DATA").filter(|d| !d.is_empty()) {
        return PathBuf::from(d);
    }
    let vendored = Path::new("data").join("cold-stockholm");
    if let Ok(cwd) = std::env::current_dir()
        && let Some(d) = cwd
            .ancestors()
            .map(|a| a.join(&vendored))
            .find(|d| d.join("floors").is_dir() && d.join("topomaps").is_dir())
    {
        return d;
    }
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../data/cold-stockholm"
    ))
}

/// One recorded sequence: its topological map on one floor.
#[derive(Debug, Clone)]
pub struct Sequence {
    /// Directory name, e.g. `floor4_cloudy_a1`.
    pub name: String,
    /// The floor number (4 in `floor4_cloudy_a1`).
    pub floor: u8,
    /// The sequence's topological map (largest connected component).
    pub topo: TopoMap,
}

/// A COLD-format dataset: its floors and all sequences, loaded eagerly
/// (floor maps, which are large, load on demand).
#[derive(Debug, Clone)]
pub struct Dataset {
    root: PathBuf,
    floors: Vec<u8>,
    sequences: Vec<Sequence>,
}

impl Dataset {
    /// Opens a directory holding `floors/` and `topomaps/`; loads every
    /// sequence and checks that each floor has `map.yaml` and `labels.json`.
    pub fn open(dir: impl AsRef<Path>) -> Result<Self, ColdError> {
        let root = dir.as_ref().to_path_buf();
        let floors_dir = root.join("floors");
        let mut floors = Vec::new();
        for (name, path) in list_dirs(&floors_dir)? {
            let floor = parse_floor(&name, "")
                .ok_or_else(|| ColdError::invalid(&path, "floor directory is not named floorF"))?;
            for file in ["map.yaml", "labels.json"] {
                if !path.join(file).is_file() {
                    return Err(ColdError::invalid(&path.join(file), "missing"));
                }
            }
            floors.push(floor);
        }
        floors.sort_unstable();
        if floors.is_empty() {
            return Err(ColdError::invalid(&floors_dir, "no floors"));
        }

        let topo_dir = root.join("topomaps");
        let mut sequences = Vec::new();
        for (name, path) in list_dirs(&topo_dir)? {
            let floor = parse_floor(&name, "_").ok_or_else(|| {
                ColdError::invalid(&path, "sequence directory is not named floorF_<name>")
            })?;
            if !floors.contains(&floor) {
                return Err(ColdError::invalid(
                    &path,
                    format!("floor {floor} has no floors/floor{floor} directory"),
                ));
            }
            let topo = TopoMap::load(path.join("nodes.dat"), path.join("rooms.dat"))?;
            sequences.push(Sequence { name, floor, topo });
        }
        if sequences.is_empty() {
            return Err(ColdError::invalid(&topo_dir, "no sequences"));
        }
        sequences.sort_by(|a, b| a.name.cmp(&b.name));
        Ok(Dataset {
            root,
            floors,
            sequences,
        })
    }

    /// Opens [`default_data_dir`].
    pub fn open_default() -> Result<Self, ColdError> {
        Self::open(default_data_dir())
    }

    /// The directory the dataset was opened from.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Floor numbers, ascending.
    pub fn floors(&self) -> &[u8] {
        &self.floors
    }

    /// All sequences, ordered by name.
    pub fn sequences(&self) -> &[Sequence] {
        &self.sequences
    }

    /// The sequence called `name`.
    pub fn sequence(&self, name: &str) -> Option<&Sequence> {
        self.sequences.iter().find(|s| s.name == name)
    }

    /// The sequences recorded on floor `floor`, ordered by name.
    pub fn sequences_of_floor(&self, floor: u8) -> impl Iterator<Item = &Sequence> {
        self.sequences.iter().filter(move |s| s.floor == floor)
    }

    /// Loads the occupancy map of floor `floor` (tens of megapixels: keep it).
    pub fn floor_map(&self, floor: u8) -> Result<FloorMap, ColdError> {
        FloorMap::load(yaml_of(&self.floor_dir(floor)?))
    }

    /// Loads the ground-truth room outlines of floor `floor`.
    pub fn rooms(&self, floor: u8) -> Result<RoomOutlines, ColdError> {
        RoomOutlines::load(self.floor_dir(floor)?.join("labels.json"))
    }

    fn floor_dir(&self, floor: u8) -> Result<PathBuf, ColdError> {
        let dir = self.root.join("floors").join(format!("floor{floor}"));
        if self.floors.contains(&floor) {
            Ok(dir)
        } else {
            Err(ColdError::invalid(&dir, "no such floor in the dataset"))
        }
    }
}

/// Sub-directories of `dir` as (name, path), skipping hidden entries.
fn list_dirs(dir: &Path) -> Result<Vec<(String, PathBuf)>, ColdError> {
    let entries = std::fs::read_dir(dir).map_err(|e| ColdError::io(dir, e))?;
    let mut out = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| ColdError::io(dir, e))?;
        let path = entry.path();
        let name = entry.file_name().to_string_lossy().into_owned();
        if path.is_dir() && !name.starts_with('.') {
            out.push((name, path));
        }
    }
    Ok(out)
}

/// The floor number of `floorF` followed by `sep` and anything (or by
/// nothing when `sep` is empty).
fn parse_floor(name: &str, sep: &str) -> Option<u8> {
    let rest = name.strip_prefix("floor")?;
    let digits = if sep.is_empty() {
        rest
    } else {
        rest.split_once(sep).filter(|(_, t)| !t.is_empty())?.0
    };
    if digits.is_empty() || !digits.chars().all(|c| c.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cold::test_dir;

    #[test]
    fn floor_names() {
        assert_eq!(parse_floor("floor4", ""), Some(4));
        assert_eq!(parse_floor("floor12_cloudy_a1", "_"), Some(12));
        assert_eq!(parse_floor("floor4_", "_"), None);
        assert_eq!(parse_floor("floorx_a", "_"), None);
        assert_eq!(parse_floor("level4", ""), None);
    }

    #[test]
    fn malformed_sequence_in_a_dataset_names_its_file() {
        let dir = test_dir::fresh("dataset");
        std::fs::create_dir_all(dir.join("floors/floor4")).unwrap();
        std::fs::write(dir.join("floors/floor4/map.yaml"), "").unwrap();
        std::fs::write(dir.join("floors/floor4/labels.json"), "").unwrap();
        let seq = dir.join("topomaps/floor4_test");
        std::fs::create_dir_all(&seq).unwrap();
        std::fs::write(seq.join("nodes.dat"), "0 0 1 2\n").unwrap();
        std::fs::write(seq.join("rooms.dat"), "").unwrap();
        let err = Dataset::open(&dir).unwrap_err();
        assert_eq!(err.line(), Some(1));
        assert!(err.path().ends_with("floor4_test/nodes.dat"), "{err}");
        std::fs::create_dir_all(dir.join("topomaps/floor9_x")).unwrap();
        assert!(Dataset::open(&dir).is_err());
        assert!(Dataset::open(dir.join("nope")).is_err());
    }
}
