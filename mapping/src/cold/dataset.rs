//! A COLD-format directory: `floors/floorF/` maps and outlines and
//! `topomaps/floorF_<name>/` sequences.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::floor_map::{check_floor_map_files, yaml_of};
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
    let built = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../data/cold-stockholm"
    ));
    // Without the `mapping/..` in messages, where it exists.
    std::fs::canonicalize(&built).unwrap_or(built)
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
    /// Each floor's `labels.json`, loaded at open (a few kB each).
    outlines: BTreeMap<u8, RoomOutlines>,
    sequences: Vec<Sequence>,
}

impl Dataset {
    /// Opens a directory holding `floors/` and `topomaps/`, so that every
    /// malformed file fails here rather than when first used: loads every
    /// sequence (`nodes.dat`, `rooms.dat`) and each floor's `labels.json`,
    /// and checks each floor's `map.yaml` and the header of the image it
    /// names (the pixels are decoded by [`Dataset::floor_map`]).
    pub fn open(dir: impl AsRef<Path>) -> Result<Self, ColdError> {
        let root = dir.as_ref().to_path_buf();
        let floors_dir = root.join("floors");
        let mut outlines = BTreeMap::new();
        for (name, path) in list_dirs(&floors_dir)? {
            // `floor04` would hide from `floor_dir`, which looks for `floor4`.
            let floor = parse_floor(&name, "")
                .filter(|f| name == format!("floor{f}"))
                .ok_or_else(|| ColdError::invalid(&path, "floor directory is not named floorF"))?;
            for file in ["map.yaml", "labels.json"] {
                if !path.join(file).is_file() {
                    return Err(ColdError::invalid(&path.join(file), "missing"));
                }
            }
            check_floor_map_files(&yaml_of(&path))?;
            outlines.insert(floor, RoomOutlines::load(path.join("labels.json"))?);
        }
        let floors: Vec<u8> = outlines.keys().copied().collect();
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
            outlines,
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

    /// The ground-truth room outlines of floor `floor` (its `labels.json`,
    /// loaded when the dataset was opened).
    pub fn rooms(&self, floor: u8) -> Result<RoomOutlines, ColdError> {
        self.floor_dir(floor)?;
        Ok(self.outlines[&floor].clone())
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

    const LABELS: &str = "{\"rooms\": {\n\"4-CR-1\": {\"outline\": [[[0,0,0],[1,0,0]], [[1,0,0],[1,1,0]], [[1,1,0],[0,0,0]]]}}}";

    /// A dataset directory with one valid floor 4 and one valid sequence.
    fn valid_dataset(tag: &str) -> PathBuf {
        let dir = test_dir::fresh(tag);
        let floor = dir.join("floors/floor4");
        std::fs::create_dir_all(&floor).unwrap();
        std::fs::write(
            floor.join("map.yaml"),
            "image: map.pgm\nresolution: 0.5\norigin: [0, 0, 0]\n",
        )
        .unwrap();
        image::GrayImage::from_raw(2, 1, vec![254, 0])
            .unwrap()
            .save(floor.join("map.png"))
            .unwrap();
        std::fs::write(floor.join("labels.json"), LABELS).unwrap();
        let seq = dir.join("topomaps/floor4_test");
        std::fs::create_dir_all(&seq).unwrap();
        let mut node = "1 0 0.25 0.25 0.25 0.25 0.25 0.25 CR 1".to_string();
        for v in 0..8 {
            node += &format!(" -1 0.5 {v}");
        }
        std::fs::write(seq.join("nodes.dat"), node + "\n").unwrap();
        std::fs::write(seq.join("rooms.dat"), "1 4-CR-1\n").unwrap();
        dir
    }

    #[test]
    fn malformed_sequence_in_a_dataset_names_its_file() {
        let dir = valid_dataset("dataset");
        let seq = dir.join("topomaps/floor4_test");
        std::fs::write(seq.join("nodes.dat"), "0 0 1 2\n").unwrap();
        let err = Dataset::open(&dir).unwrap_err();
        assert_eq!(err.line(), Some(1));
        assert!(err.path().ends_with("floor4_test/nodes.dat"), "{err}");
        std::fs::create_dir_all(dir.join("topomaps/floor9_x")).unwrap();
        assert!(Dataset::open(&dir).is_err());
        assert!(Dataset::open(dir.join("nope")).is_err());
    }

    #[test]
    fn malformed_floor_files_fail_when_the_dataset_opens() {
        let dir = valid_dataset("dataset-floor");
        let data = Dataset::open(&dir).unwrap();
        assert_eq!(data.floors(), &[4]);
        assert_eq!(data.rooms(4).unwrap().rooms()[0].id, "4-CR-1");
        assert!(data.rooms(5).is_err());
        assert_eq!(data.floor_map(4).unwrap().width(), 2);
        let floor = dir.join("floors/floor4");

        // labels.json: the same error (file and line) as loading it alone.
        let labels = floor.join("labels.json");
        std::fs::write(&labels, LABELS.replace("[[1,1,0],[0,0,0]]", "[[1,1,0]]")).unwrap();
        let alone = RoomOutlines::load(&labels).unwrap_err().to_string();
        let err = Dataset::open(&dir).unwrap_err();
        assert_eq!(err.line(), Some(2), "{err}");
        assert_eq!(err.to_string(), alone);
        assert!(
            err.to_string().contains("labels.json:2: room 4-CR-1"),
            "{err}"
        );
        std::fs::write(&labels, LABELS).unwrap();

        // map.yaml and the image it names.
        let yaml = floor.join("map.yaml");
        std::fs::write(
            &yaml,
            "image: map.pgm\nresolution: none\norigin: [0, 0, 0]\n",
        )
        .unwrap();
        let err = Dataset::open(&dir).unwrap_err();
        assert_eq!(err.line(), Some(2), "{err}");
        assert!(err.path().ends_with("floor4/map.yaml"), "{err}");
        std::fs::write(
            &yaml,
            "image: map.pgm\nresolution: 0.5\norigin: [0, 0, 0]\n",
        )
        .unwrap();
        std::fs::write(floor.join("map.png"), b"not a png").unwrap();
        let err = Dataset::open(&dir).unwrap_err();
        assert!(err.path().ends_with("floor4/map.png"), "{err}");
        std::fs::remove_file(floor.join("map.png")).unwrap();
        let err = Dataset::open(&dir).unwrap_err();
        assert!(err.to_string().contains("not found"), "{err}");
    }

    #[test]
    fn floor_directories_must_be_named_as_they_are_looked_up() {
        let dir = valid_dataset("dataset-floor04");
        std::fs::rename(dir.join("floors/floor4"), dir.join("floors/floor04")).unwrap();
        let err = Dataset::open(&dir).unwrap_err();
        assert!(err.path().ends_with("floors/floor04"), "{err}");
    }
}
