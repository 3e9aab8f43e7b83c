//! The topo-mapper's graph log: an append-only file of the inputs of every
//! place it grew (the lattice point, the robot's pose and the
//! scan-integrator's reply), each record fsynced before its delta is
//! published. Growth is a pure function of these inputs, so replaying the
//! log rebuilds the very graph, ids, polar grids and numbered deltas the
//! mapper had before it stopped; a restarted mapper goes on from there.
//!
//! # Format
//!
//! ```text
//! header:  b"TNGRAPH1" | u32 len | JSON {"robot": .., "growth": GrowthConfig}
//! record:  u32 len | u64 FNV-1a(body) | body
//! body:    i64 lattice i | i64 lattice j | f64 x | f64 y | f64 stamp | PolarReply frame
//! ```
//!
//! All integers little-endian. A record cut short or failing its checksum
//! at the end of the file is what a crash mid-append leaves: it is cut off
//! (with a warning) and the mapper goes on from the last whole record. A bad
//! record followed by good ones is corruption and an error.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use toponet_mapping::topo_growth::{GrowthConfig, LatticePoint};
use toponet_proto::PolarReply;

const MAGIC: &[u8; 8] = b"TNGRAPH1";
/// Largest record accepted (a polar grid and an occupancy patch are a few KiB).
const MAX_RECORD: usize = 16 << 20;

/// One place's inputs.
#[derive(Clone, Debug, PartialEq)]
pub struct Record {
    /// The lattice point reached.
    pub point: LatticePoint,
    /// The robot's position (m) and stamp (s).
    pub x: f64,
    /// The robot's position (m), y.
    pub y: f64,
    /// The pose's stamp (s).
    pub stamp: f64,
    /// The scan-integrator's reply.
    pub reply: PolarReply,
}

#[derive(Serialize, Deserialize, PartialEq, Debug)]
struct Header {
    robot: String,
    growth: GrowthConfig,
}

/// Why a graph log cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    /// Reading or writing the file failed.
    #[error("graph log {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What failed.
        source: std::io::Error,
    },
    /// The file is not a graph log of this robot and settings, or is damaged.
    #[error("graph log {path}: {why}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        why: String,
    },
}

/// An open graph log, positioned for appending.
#[derive(Debug)]
pub struct GraphLog {
    path: PathBuf,
    file: File,
}

fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

impl Record {
    fn body(&self) -> Vec<u8> {
        let mut b = Vec::with_capacity(40 + 8192);
        b.extend_from_slice(&self.point.0.to_le_bytes());
        b.extend_from_slice(&self.point.1.to_le_bytes());
        for v in [self.x, self.y, self.stamp] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b.extend_from_slice(&toponet_proto::encode(&self.reply));
        b
    }

    fn from_body(b: &[u8]) -> Result<Record, String> {
        if b.len() < 40 {
            return Err(format!("record of {} bytes", b.len()));
        }
        let word = |k: usize| -> [u8; 8] { b[8 * k..8 * k + 8].try_into().expect("8 bytes") };
        let reply = toponet_proto::decode::<PolarReply>(&b[40..]).map_err(|e| e.to_string())?;
        Ok(Record {
            point: (i64::from_le_bytes(word(0)), i64::from_le_bytes(word(1))),
            x: f64::from_le_bytes(word(2)),
            y: f64::from_le_bytes(word(3)),
            stamp: f64::from_le_bytes(word(4)),
            reply,
        })
    }
}

impl GraphLog {
    /// Opens (or creates) the log at `path` for `robot` grown with
    /// `growth`, and returns it with the records it already holds.
    pub fn open(
        path: &Path,
        robot: &str,
        growth: GrowthConfig,
    ) -> Result<(GraphLog, Vec<Record>), LogError> {
        let io = |source| LogError::Io {
            path: path.to_path_buf(),
            source,
        };
        let invalid = |why: String| LogError::Invalid {
            path: path.to_path_buf(),
            why,
        };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(path)
            .map_err(io)?;
        let mut bytes = Vec::new();
        file.read_to_end(&mut bytes).map_err(io)?;
        let header = Header {
            robot: robot.to_string(),
            growth,
        };
        if bytes.is_empty() {
            let json = serde_json::to_vec(&header).expect("JSON of plain settings");
            let mut h = MAGIC.to_vec();
            h.extend_from_slice(&(json.len() as u32).to_le_bytes());
            h.extend_from_slice(&json);
            file.write_all(&h).map_err(io)?;
            file.sync_all().map_err(io)?;
            sync_dir(path).map_err(io)?;
            return Ok((
                GraphLog {
                    path: path.to_path_buf(),
                    file,
                },
                Vec::new(),
            ));
        }
        if bytes.len() < 12 || &bytes[..8] != MAGIC {
            return Err(invalid("not a TopoNet graph log".into()));
        }
        let hlen = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes")) as usize;
        let found: Header = bytes
            .get(12..12 + hlen)
            .ok_or_else(|| invalid("header cut short".into()))
            .and_then(|j| serde_json::from_slice(j).map_err(|e| invalid(format!("header: {e}"))))?;
        if found != header {
            return Err(invalid(format!(
                "written for robot {:?} with {:?}, not robot {robot:?} with {growth:?}; \
                 move it away to start a new graph",
                found.robot, found.growth
            )));
        }
        let mut at = 12 + hlen;
        let mut records = Vec::new();
        let mut good = at;
        while at < bytes.len() {
            let parsed = parse_record(&bytes[at..]);
            match parsed {
                Ok((record, used)) => {
                    records.push(record);
                    at += used;
                    good = at;
                }
                Err(why) => {
                    // A damaged record is a torn append only if nothing
                    // after it could be a record.
                    if scan_for_record(&bytes[at + 1..]) {
                        return Err(invalid(format!(
                            "record {} at byte {at}: {why}, with records after it",
                            records.len() + 1
                        )));
                    }
                    tracing::warn!(
                        path = %path.display(),
                        "cutting off a torn record at byte {at} ({why}); {} places kept",
                        records.len()
                    );
                    break;
                }
            }
        }
        if good < bytes.len() {
            file.set_len(good as u64).map_err(io)?;
            file.sync_all().map_err(io)?;
        }
        file.seek(SeekFrom::Start(good as u64)).map_err(io)?;
        Ok((
            GraphLog {
                path: path.to_path_buf(),
                file,
            },
            records,
        ))
    }

    /// Appends `record` and waits until it is on disk.
    pub fn append(&mut self, record: &Record) -> Result<(), LogError> {
        let body = record.body();
        let mut out = Vec::with_capacity(12 + body.len());
        out.extend_from_slice(&(body.len() as u32).to_le_bytes());
        out.extend_from_slice(&fnv1a(&body).to_le_bytes());
        out.extend_from_slice(&body);
        let io = |source| LogError::Io {
            path: self.path.clone(),
            source,
        };
        self.file.write_all(&out).map_err(io)?;
        self.file.sync_data().map_err(io)
    }
}

/// One record at the start of `b` and the bytes it took.
fn parse_record(b: &[u8]) -> Result<(Record, usize), String> {
    if b.len() < 12 {
        return Err("cut short".into());
    }
    let len = u32::from_le_bytes(b[..4].try_into().expect("4 bytes")) as usize;
    let sum = u64::from_le_bytes(b[4..12].try_into().expect("8 bytes"));
    if len > MAX_RECORD {
        return Err(format!("length {len}"));
    }
    let body = b.get(12..12 + len).ok_or("cut short")?;
    if fnv1a(body) != sum {
        return Err("checksum mismatch".into());
    }
    Ok((Record::from_body(body)?, 12 + len))
}

/// Whether a whole, checksummed record starts anywhere in `b`.
fn scan_for_record(b: &[u8]) -> bool {
    (0..b.len()).any(|i| parse_record(&b[i..]).is_ok())
}

/// Makes a new file's directory entry durable.
fn sync_dir(path: &Path) -> std::io::Result<()> {
    match path.parent().filter(|d| !d.as_os_str().is_empty()) {
        Some(dir) => File::open(dir)?.sync_all(),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use toponet_proto::OccupancyPatch;

    fn record(k: i64) -> Record {
        Record {
            point: (k, -k),
            x: k as f64 * 0.8,
            y: -(k as f64) * 0.8,
            stamp: k as f64,
            reply: PolarReply::new(
                k as f64 * 0.8,
                -(k as f64) * 0.8,
                k as f64,
                vec![(k % 3) as u8; toponet_proto::POLAR_CELLS],
                OccupancyPatch::new(0.0, 0.0, 0.05, 2, vec![0, 1, 2, 0]),
            ),
        }
    }

    fn temp(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("toponet-log-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir.join("graph.log")
    }

    #[test]
    fn records_survive_a_reopen_and_a_torn_tail_is_cut() {
        let path = temp("torn");
        let g = GrowthConfig::default();
        let (mut log, old) = GraphLog::open(&path, "r1", g).unwrap();
        assert!(old.is_empty());
        for k in 1..=3 {
            log.append(&record(k)).unwrap();
        }
        drop(log);
        let (_, back) = GraphLog::open(&path, "r1", g).unwrap();
        assert_eq!(back, vec![record(1), record(2), record(3)]);

        // A crash half-way through the fourth append.
        let whole = std::fs::metadata(&path).unwrap().len();
        let (mut log, _) = GraphLog::open(&path, "r1", g).unwrap();
        log.append(&record(4)).unwrap();
        drop(log);
        let f = OpenOptions::new().write(true).open(&path).unwrap();
        f.set_len(whole + 30).unwrap();
        drop(f);
        let (mut log, back) = GraphLog::open(&path, "r1", g).unwrap();
        assert_eq!(back.len(), 3);
        assert_eq!(std::fs::metadata(&path).unwrap().len(), whole);
        log.append(&record(5)).unwrap();
        drop(log);
        let (_, back) = GraphLog::open(&path, "r1", g).unwrap();
        assert_eq!(back, vec![record(1), record(2), record(3), record(5)]);
    }

    #[test]
    fn a_damaged_middle_record_or_other_settings_are_refused() {
        let path = temp("damaged");
        let g = GrowthConfig::default();
        let (mut log, _) = GraphLog::open(&path, "r1", g).unwrap();
        for k in 1..=3 {
            log.append(&record(k)).unwrap();
        }
        drop(log);
        let other = GrowthConfig { spacing: 1.0, ..g };
        let e = GraphLog::open(&path, "r1", other).unwrap_err();
        assert!(e.to_string().contains("move it away"), "{e}");
        assert!(GraphLog::open(&path, "r2", g).is_err());

        let mut bytes = std::fs::read(&path).unwrap();
        let hlen = u32::from_le_bytes(bytes[8..12].try_into().unwrap()) as usize;
        bytes[12 + hlen + 20] ^= 0xff; // inside the first record's body
        std::fs::write(&path, &bytes).unwrap();
        let e = GraphLog::open(&path, "r1", g).unwrap_err();
        assert!(e.to_string().contains("records after it"), "{e}");

        std::fs::write(&path, b"not a log at all").unwrap();
        assert!(GraphLog::open(&path, "r1", g).is_err());
    }
}
