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
//! header:  b"TNGRAPH1" | u32 len | JSON {"robot": .., "growth": GrowthConfig,
//!                                          "graph_epoch": "<16 hex digits>"}
//! record:  u32 len | u64 FNV-1a(body) | body
//! body:    i64 lattice i | i64 lattice j | f64 x | f64 y | f64 stamp | PolarReply frame
//! ```
//!
//! All integers little-endian. `graph_epoch` names the graph
//! ([`toponet_proto::GraphDelta::graph_epoch`]): chosen when the log is
//! created ([`crate::new_graph_epoch`]), so a mapper restarted from its log
//! goes on with the same graph and consumers carry on, while a new log (one
//! deleted to begin a new map) is a new graph. It is written as a
//! fixed-width string so that every header of one robot and setting has the
//! same length (see the half-written header below). Whether a log fits the
//! mapper is decided by the robot and the growth settings only.
//!
//! A log written before the epoch existed has no `graph_epoch`. With
//! records, its epoch is derived from its header and first record (a hash
//! of the file's bytes up to the end of that record, `legacy_epoch`):
//! the same at every opening, different for two logs that grew different
//! graphs, and the file is left as it is (rewriting its header would mean
//! rewriting the whole file, a new way to fail on the very path that
//! guards against failing disks). A legacy log without records has
//! published nothing, and is begun again with a fresh epoch.
//!
//! A record cut short or failing its checksum at the end of the file is
//! what a crash mid-append leaves: it is cut off (with a warning) and the
//! mapper goes on from the last whole record. A bad record followed by good
//! ones is corruption and an error. A file that is only the beginning of
//! the header this log would write (with any epoch digits, or without the
//! epoch, as an older version wrote it) is what a crash while creating it
//! leaves, and is begun again.
//!
//! # A failing append
//!
//! An append that fails (a full disk can take part of a record and then
//! refuse the rest; `fdatasync` can fail after the write) is undone: the file
//! is cut back to the length it had before (`set_len` and a seek there), so
//! it holds exactly its previous whole records and the next append, once the
//! disk takes it, lands right after them. Without that, the next successful
//! append would follow the torn bytes and [`GraphLog::open`] would refuse
//! the file ("with records after it"). If even cutting back fails, the
//! log is *poisoned*: it refuses every further append
//! ([`LogError::Poisoned`]) rather than write after bytes it could not
//! remove, so the torn record stays the file's tail, which the next
//! [`GraphLog::open`] cuts off.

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
    /// `None` only in a log written before graph epochs existed.
    #[serde(default, with = "hex_epoch", skip_serializing_if = "Option::is_none")]
    graph_epoch: Option<u64>,
}

impl Header {
    /// The header as this log writes it: magic, length, JSON.
    fn bytes(&self) -> Vec<u8> {
        let json = serde_json::to_vec(self).expect("JSON of plain settings");
        let mut h = MAGIC.to_vec();
        h.extend_from_slice(&(json.len() as u32).to_le_bytes());
        h.extend_from_slice(&json);
        h
    }
}

/// A graph epoch in the header's JSON: exactly 16 lowercase hex digits, not
/// all zero (a fixed width, so headers of one robot and setting have one
/// length whatever their epoch).
mod hex_epoch {
    use serde::{Deserialize, Deserializer, Serializer, de::Error};

    pub(super) const DIGITS: usize = 16;

    pub(super) fn serialize<S: Serializer>(epoch: &Option<u64>, s: S) -> Result<S::Ok, S::Error> {
        match epoch {
            Some(e) => s.serialize_str(&format!("{e:016x}")),
            None => s.serialize_none(),
        }
    }

    pub(super) fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<u64>, D::Error> {
        let text = String::deserialize(d)?;
        let digits = |c: char| c.is_ascii_digit() || ('a'..='f').contains(&c);
        if text.len() != DIGITS || !text.chars().all(digits) {
            return Err(D::Error::custom(format!(
                "graph_epoch {text:?} is not {DIGITS} lowercase hex digits"
            )));
        }
        match u64::from_str_radix(&text, 16) {
            Ok(0) | Err(_) => Err(D::Error::custom("graph_epoch 0 names no graph")),
            Ok(e) => Ok(Some(e)),
        }
    }
}

/// Why a graph log cannot be used.
///
/// The message names the cause; it is not also returned as `source()`
/// (ARCHITECTURE.md, first invariant).
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    /// Reading or writing the file failed (an append that failed was undone:
    /// the file holds its previous records).
    #[error("graph log {path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What failed.
        error: std::io::Error,
    },
    /// An append failed and could not be undone, so the log takes no more.
    #[error(
        "graph log {path}: refusing appends: {why}; restart the mapper \
         (opening the log cuts the torn record off its end)"
    )]
    Poisoned {
        /// The file.
        path: PathBuf,
        /// The failed append and the failed undo.
        why: String,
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
    /// Bytes of whole content (header and records): where the next record
    /// goes, and what a failed append is cut back to.
    len: u64,
    /// Set when a failed append could not be undone: why appends are refused.
    poisoned: Option<String>,
    /// The graph's epoch, from the header (or derived, for a legacy log).
    graph_epoch: u64,
    #[cfg(test)]
    faults: Faults,
}

/// Failures a test makes the next appends meet, until it clears them.
#[cfg(test)]
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct Faults {
    /// Each append writes this many bytes of its record, then fails as a
    /// full disk does.
    pub(crate) torn_write: Option<usize>,
    /// Each append writes its record whole, then `fdatasync` fails.
    pub(crate) failed_sync: bool,
    /// Undoing a failed append fails too.
    pub(crate) failed_undo: bool,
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
    /// `growth`, and returns it with the records it already holds. Its
    /// graph's epoch is [`GraphLog::graph_epoch`].
    pub fn open(
        path: &Path,
        robot: &str,
        growth: GrowthConfig,
    ) -> Result<(GraphLog, Vec<Record>), LogError> {
        let io = |error| LogError::Io {
            path: path.to_path_buf(),
            error,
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
        let fresh = crate::new_graph_epoch();
        let header = Header {
            robot: robot.to_string(),
            growth,
            graph_epoch: Some(fresh),
        };
        let h = header.bytes();
        let legacy = Header {
            graph_epoch: None,
            ..header
        }
        .bytes();
        // Empty, or the start of a header this log would write: a crash
        // while creating it.
        if begun(&bytes, &h, &legacy) {
            begin(&mut file, path, &h).map_err(io)?;
            return Ok((GraphLog::new(path, file, h.len() as u64, fresh), Vec::new()));
        }
        if bytes.len() < 12 || &bytes[..8] != MAGIC {
            return Err(invalid("not a TopoNet graph log".into()));
        }
        let hlen = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes")) as usize;
        let found: Header = bytes
            .get(12..12 + hlen)
            .ok_or_else(|| invalid("header cut short".into()))
            .and_then(|j| serde_json::from_slice(j).map_err(|e| invalid(format!("header: {e}"))))?;
        // The graph's epoch is no reason to refuse a log: robot and settings are.
        if found.robot != robot || found.growth != growth {
            return Err(invalid(format!(
                "written for robot {:?} with {:?}, not robot {robot:?} with {growth:?}; \
                 move it away to start a new graph",
                found.robot, found.growth
            )));
        }
        let mut at = 12 + hlen;
        let mut records = Vec::new();
        let mut good = at;
        // Where the first record ends (a legacy log's epoch is derived from
        // the bytes up to there).
        let mut first_end = None;
        while at < bytes.len() {
            let parsed = parse_record(&bytes[at..]);
            match parsed {
                Ok((record, used)) => {
                    records.push(record);
                    at += used;
                    good = at;
                    first_end.get_or_insert(at);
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
        let graph_epoch = match (found.graph_epoch, first_end) {
            (Some(e), _) => e,
            (None, Some(end)) => {
                let e = legacy_epoch(&bytes[..end]);
                tracing::info!(
                    path = %path.display(),
                    "graph log without a graph_epoch (written by an older version): \
                     its graph is {e:016x}, derived from its header and first record"
                );
                e
            }
            (None, None) => {
                // An older version's log with no whole record: nothing was
                // published from it. Begin it again, with an epoch.
                begin(&mut file, path, &h).map_err(io)?;
                return Ok((GraphLog::new(path, file, h.len() as u64, fresh), Vec::new()));
            }
        };
        if good < bytes.len() {
            file.set_len(good as u64).map_err(io)?;
            file.sync_all().map_err(io)?;
        }
        file.seek(SeekFrom::Start(good as u64)).map_err(io)?;
        Ok((GraphLog::new(path, file, good as u64, graph_epoch), records))
    }

    /// The epoch of the graph this log holds (never 0).
    pub fn graph_epoch(&self) -> u64 {
        self.graph_epoch
    }

    fn new(path: &Path, file: File, len: u64, graph_epoch: u64) -> GraphLog {
        GraphLog {
            path: path.to_path_buf(),
            file,
            len,
            graph_epoch,
            poisoned: None,
            #[cfg(test)]
            faults: Faults::default(),
        }
    }

    /// Appends `record` and waits until it is on disk. On `Err` either the
    /// append was undone and the file holds exactly what it held before the
    /// call ([`LogError::Io`]: a later append may succeed), or it could not
    /// be undone and the log is poisoned ([`LogError::Poisoned`]: it refuses
    /// this and every later append).
    pub fn append(&mut self, record: &Record) -> Result<(), LogError> {
        if let Some(why) = &self.poisoned {
            return Err(LogError::Poisoned {
                path: self.path.clone(),
                why: why.clone(),
            });
        }
        let body = record.body();
        let mut out = Vec::with_capacity(12 + body.len());
        out.extend_from_slice(&(body.len() as u32).to_le_bytes());
        out.extend_from_slice(&fnv1a(&body).to_le_bytes());
        out.extend_from_slice(&body);
        match self.write_synced(&out) {
            Ok(()) => {
                self.len += out.len() as u64;
                Ok(())
            }
            Err(error) => match self.undo() {
                Ok(()) => Err(LogError::Io {
                    path: self.path.clone(),
                    error,
                }),
                Err(undo) => {
                    let why = format!(
                        "an append failed ({error}) and cutting the file back to its \
                         {} bytes of whole records failed too ({undo})",
                        self.len
                    );
                    tracing::error!(path = %self.path.display(), "graph log poisoned: {why}");
                    self.poisoned = Some(why.clone());
                    Err(LogError::Poisoned {
                        path: self.path.clone(),
                        why,
                    })
                }
            },
        }
    }

    /// Writes `out` at the end of the whole records and syncs it.
    fn write_synced(&mut self, out: &[u8]) -> std::io::Result<()> {
        #[cfg(test)]
        if let Some(n) = self.faults.torn_write {
            self.file.write_all(&out[..n.min(out.len())])?;
            return Err(std::io::Error::new(
                std::io::ErrorKind::StorageFull,
                "no space left on device (injected)",
            ));
        }
        self.file.write_all(out)?;
        #[cfg(test)]
        if self.faults.failed_sync {
            return Err(std::io::Error::other("fdatasync failed (injected)"));
        }
        self.file.sync_data()
    }

    /// Cuts the file back to its whole records and puts the cursor at their
    /// end. Not synced: the next append's `fdatasync` makes the length
    /// durable with its record, and a crash before it leaves at most a torn
    /// tail (cut off by [`GraphLog::open`]) or the whole record that failed
    /// to sync, which nobody has heard of and which a restart then replays.
    fn undo(&mut self) -> std::io::Result<()> {
        #[cfg(test)]
        if self.faults.failed_undo {
            return Err(std::io::Error::other("ftruncate failed (injected)"));
        }
        self.file.set_len(self.len)?;
        self.file.seek(SeekFrom::Start(self.len))?;
        Ok(())
    }

    /// Makes the next appends meet `faults` (until called again).
    #[cfg(test)]
    pub(crate) fn inject(&mut self, faults: Faults) {
        self.faults = faults;
    }
}

/// Whether `bytes` is the beginning, short of its end, of a header this log
/// would write: `fresh` with any epoch digits, or a legacy header (`legacy`,
/// no epoch) of an older version. Empty bytes are.
fn begun(bytes: &[u8], fresh: &[u8], legacy: &[u8]) -> bool {
    // `fresh` ends `..."graph_epoch":"<digits>"}`.
    let digits = fresh.len() - 2 - hex_epoch::DIGITS..fresh.len() - 2;
    let hex = |b: u8| b.is_ascii_digit() || (b'a'..=b'f').contains(&b);
    let this = bytes.len() < fresh.len()
        && bytes
            .iter()
            .zip(fresh)
            .enumerate()
            .all(|(i, (&b, &f))| b == f || (digits.contains(&i) && hex(b)));
    let old = bytes.len() < legacy.len() && legacy.starts_with(bytes);
    this || old
}

/// Writes header `h` over whatever `file` held, durably; on failure leaves
/// no half header behind (best effort: the error is the news).
fn begin(file: &mut File, path: &Path, h: &[u8]) -> std::io::Result<()> {
    let begun = (|| {
        file.set_len(0)?;
        file.seek(SeekFrom::Start(0))?;
        file.write_all(h)?;
        file.sync_all()?;
        sync_dir(path)
    })();
    if begun.is_err() {
        let _ = file.set_len(0);
    }
    begun
}

/// The graph epoch of a log written before epochs existed: a hash of its
/// bytes up to the end of its first record (header and first place), so
/// the same log always gets the same epoch and logs of different graphs
/// different ones. Never 0.
fn legacy_epoch(prefix: &[u8]) -> u64 {
    crate::mix64(fnv1a(prefix)).max(1)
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

    /// The length of one framed record.
    fn framed(k: i64) -> usize {
        12 + record(k).body().len()
    }

    #[test]
    fn a_failed_append_is_undone_and_the_log_goes_on() {
        let path = temp("undone");
        let g = GrowthConfig::default();
        let (mut log, _) = GraphLog::open(&path, "r1", g).unwrap();
        for k in 1..=2 {
            log.append(&record(k)).unwrap();
        }
        let before = std::fs::read(&path).unwrap();
        let failures = [
            // A full disk taking part of the frame, all of it but a byte,
            // or all of it with the sync failing.
            Faults {
                torn_write: Some(5),
                ..Faults::default()
            },
            Faults {
                torn_write: Some(100),
                ..Faults::default()
            },
            Faults {
                torn_write: Some(framed(3) - 1),
                ..Faults::default()
            },
            Faults {
                failed_sync: true,
                ..Faults::default()
            },
        ];
        for faults in failures {
            log.inject(faults);
            let e = log.append(&record(3)).unwrap_err();
            assert!(matches!(e, LogError::Io { .. }), "{faults:?}: {e}");
            assert!(e.to_string().contains("(injected)"), "{e}");
            assert_eq!(
                std::fs::read(&path).unwrap(),
                before,
                "{faults:?} left bytes behind"
            );
        }
        // The disk has room again: the next appends follow the whole records.
        log.inject(Faults::default());
        log.append(&record(3)).unwrap();
        log.append(&record(4)).unwrap();
        drop(log);
        let (_, back) = GraphLog::open(&path, "r1", g).unwrap();
        assert_eq!(back, vec![record(1), record(2), record(3), record(4)]);
        let len = std::fs::metadata(&path).unwrap().len() as usize;
        assert_eq!(len, before.len() + framed(3) + framed(4));
    }

    #[test]
    fn an_append_that_cannot_be_undone_poisons_the_log() {
        let path = temp("poisoned");
        let g = GrowthConfig::default();
        let (mut log, _) = GraphLog::open(&path, "r1", g).unwrap();
        log.append(&record(1)).unwrap();
        let before = std::fs::read(&path).unwrap();
        log.inject(Faults {
            torn_write: Some(40),
            failed_undo: true,
            ..Faults::default()
        });
        let e = log.append(&record(2)).unwrap_err();
        assert!(matches!(e, LogError::Poisoned { .. }), "{e}");
        let message = e.to_string();
        assert!(
            message.contains("no space left on device") && message.contains("ftruncate failed"),
            "{message}"
        );
        // The disk is fine again, but the torn bytes are still there: no
        // record may follow them.
        log.inject(Faults::default());
        let e = log.append(&record(3)).unwrap_err();
        assert!(e.to_string().contains("refusing appends"), "{e}");
        let torn = std::fs::read(&path).unwrap();
        assert_eq!(torn.len(), before.len() + 40);
        assert_eq!(torn[..before.len()], before[..]);
        drop(log);
        // Opening it again cuts the torn tail and goes on.
        let (mut log, back) = GraphLog::open(&path, "r1", g).unwrap();
        assert_eq!(back, vec![record(1)]);
        assert_eq!(std::fs::read(&path).unwrap(), before);
        log.append(&record(2)).unwrap();
        drop(log);
        let (_, back) = GraphLog::open(&path, "r1", g).unwrap();
        assert_eq!(back, vec![record(1), record(2)]);
    }

    /// A header with its epoch digits zeroed: what every header of one robot
    /// and setting has in common.
    fn without_epoch(h: &[u8]) -> Vec<u8> {
        let mut h = h.to_vec();
        let n = h.len();
        h[n - 2 - hex_epoch::DIGITS..n - 2].fill(b'0');
        h
    }

    #[test]
    fn a_half_written_header_is_begun_again() {
        let g = GrowthConfig::default();
        let whole = temp("header-whole");
        drop(GraphLog::open(&whole, "r1", g).unwrap());
        let header = std::fs::read(&whole).unwrap();
        let path = temp("header-half");
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        // Cut in the magic, the length, the JSON, the epoch's digits, its end.
        for cut in [1, 8, 11, 12, header.len() - 10, header.len() - 1] {
            std::fs::write(&path, &header[..cut]).unwrap();
            let (mut log, back) = GraphLog::open(&path, "r1", g).unwrap();
            assert!(back.is_empty());
            let begun = std::fs::read(&path).unwrap();
            assert_eq!(
                without_epoch(&begun),
                without_epoch(&header),
                "cut at {cut}"
            );
            let epoch = log.graph_epoch();
            assert!(begun.ends_with(format!("\"{epoch:016x}\"}}").as_bytes()));
            log.append(&record(1)).unwrap();
            drop(log);
            let (log, back) = GraphLog::open(&path, "r1", g).unwrap();
            assert_eq!(back, vec![record(1)]);
            assert_eq!(log.graph_epoch(), epoch);
        }
        // The beginning of another robot's header is not this log's.
        let other = temp("header-other");
        drop(GraphLog::open(&other, "r2", g).unwrap());
        let theirs = std::fs::read(&other).unwrap();
        std::fs::write(&path, &theirs[..theirs.len() - 1]).unwrap();
        assert!(GraphLog::open(&path, "r1", g).is_err());
        // Nor is the beginning of a header of an older version's of another
        // robot; the beginning of this robot's is begun again.
        let legacy = |robot: &str| {
            Header {
                robot: robot.into(),
                growth: g,
                graph_epoch: None,
            }
            .bytes()
        };
        let theirs = legacy("r2");
        std::fs::write(&path, &theirs[..theirs.len() - 1]).unwrap();
        assert!(GraphLog::open(&path, "r1", g).is_err());
        let ours = legacy("r1");
        std::fs::write(&path, &ours[..ours.len() - 1]).unwrap();
        let (log, back) = GraphLog::open(&path, "r1", g).unwrap();
        assert!(back.is_empty());
        assert_eq!(
            without_epoch(&std::fs::read(&path).unwrap()),
            without_epoch(&header)
        );
        assert_ne!(log.graph_epoch(), 0);
    }

    #[test]
    fn the_graph_epoch_is_kept_by_a_reopen_and_a_new_log_is_a_new_graph() {
        let g = GrowthConfig::default();
        let path = temp("epoch");
        let (mut log, _) = GraphLog::open(&path, "r1", g).unwrap();
        let epoch = log.graph_epoch();
        assert_ne!(epoch, 0);
        log.append(&record(1)).unwrap();
        drop(log);
        let text = String::from_utf8_lossy(&std::fs::read(&path).unwrap()).into_owned();
        assert!(
            text.contains(&format!("\"graph_epoch\":\"{epoch:016x}\"")),
            "{text}"
        );
        let (log, back) = GraphLog::open(&path, "r1", g).unwrap();
        assert_eq!((log.graph_epoch(), back), (epoch, vec![record(1)]));
        drop(log);
        // The epoch is no reason to refuse a log; robot and settings still are.
        let other = GrowthConfig { spacing: 1.0, ..g };
        assert!(GraphLog::open(&path, "r1", other).is_err());
        // Deleted to begin a new map: a new graph.
        std::fs::remove_file(&path).unwrap();
        let (log, back) = GraphLog::open(&path, "r1", g).unwrap();
        assert!(back.is_empty());
        assert_ne!(log.graph_epoch(), epoch);
        // Another log beside it is another graph too.
        let (beside, _) = GraphLog::open(&temp("epoch-beside"), "r1", g).unwrap();
        assert_ne!(beside.graph_epoch(), log.graph_epoch());
    }

    #[test]
    fn a_bad_graph_epoch_in_the_header_is_refused() {
        let g = GrowthConfig::default();
        let path = temp("epoch-bad");
        drop(GraphLog::open(&path, "r1", g).unwrap());
        let good = std::fs::read(&path).unwrap();
        let n = good.len();
        for (digits, why) in [
            (b"0000000000000000", "names no graph"),
            (b"00000000000000zz", "hex digits"),
            (b"00000000000000AB", "hex digits"),
        ] {
            let mut bad = good.clone();
            bad[n - 2 - hex_epoch::DIGITS..n - 2].copy_from_slice(digits);
            std::fs::write(&path, &bad).unwrap();
            let e = GraphLog::open(&path, "r1", g).unwrap_err();
            assert!(e.to_string().contains(why), "{e}");
            assert_eq!(std::fs::read(&path).unwrap(), bad, "left as it was");
        }
    }

    /// A log as an older version wrote it: no epoch in the header.
    fn legacy_log(path: &Path, records: &[Record]) -> Vec<u8> {
        let g = GrowthConfig::default();
        let (mut log, _) = GraphLog::open(path, "r1", g).unwrap();
        for r in records {
            log.append(r).unwrap();
        }
        drop(log);
        let bytes = std::fs::read(path).unwrap();
        let hlen = u32::from_le_bytes(bytes[8..12].try_into().unwrap()) as usize;
        let mut old = Header {
            robot: "r1".into(),
            growth: g,
            graph_epoch: None,
        }
        .bytes();
        assert!(!String::from_utf8_lossy(&old).contains("graph_epoch"));
        old.extend_from_slice(&bytes[12 + hlen..]);
        std::fs::write(path, &old).unwrap();
        old
    }

    #[test]
    fn a_legacy_log_opens_with_an_epoch_of_its_header_and_first_record() {
        let g = GrowthConfig::default();
        let path = temp("legacy");
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        let bytes = legacy_log(&path, &[record(1), record(2)]);
        let (mut log, back) = GraphLog::open(&path, "r1", g).unwrap();
        assert_eq!(back, vec![record(1), record(2)]);
        let epoch = log.graph_epoch();
        assert_ne!(epoch, 0);
        assert_eq!(
            std::fs::read(&path).unwrap(),
            bytes,
            "the file is left as it is"
        );
        // It takes appends, and the epoch stays what its first record made it.
        log.append(&record(3)).unwrap();
        drop(log);
        let (log, back) = GraphLog::open(&path, "r1", g).unwrap();
        assert_eq!(back, vec![record(1), record(2), record(3)]);
        assert_eq!(log.graph_epoch(), epoch);
        drop(log);
        // Another legacy log, another first place: another graph.
        let other = temp("legacy-other");
        std::fs::create_dir_all(other.parent().unwrap()).unwrap();
        legacy_log(&other, &[record(4), record(2)]);
        let (log, _) = GraphLog::open(&other, "r1", g).unwrap();
        assert_ne!(log.graph_epoch(), epoch);
        // A legacy log of another robot is still refused.
        assert!(GraphLog::open(&path, "r2", g).is_err());
    }

    #[test]
    fn a_legacy_log_without_records_is_begun_again_with_an_epoch() {
        let g = GrowthConfig::default();
        let path = temp("legacy-empty");
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        let old = legacy_log(&path, &[]);
        // A torn first record is no record either.
        let mut torn = old.clone();
        let mut framed = Vec::new();
        {
            let body = record(1).body();
            framed.extend_from_slice(&(body.len() as u32).to_le_bytes());
            framed.extend_from_slice(&fnv1a(&body).to_le_bytes());
            framed.extend_from_slice(&body);
        }
        torn.extend_from_slice(&framed[..framed.len() / 2]);
        for bytes in [old, torn] {
            std::fs::write(&path, &bytes).unwrap();
            let (log, back) = GraphLog::open(&path, "r1", g).unwrap();
            assert!(back.is_empty());
            let epoch = log.graph_epoch();
            assert_ne!(epoch, 0);
            let now = std::fs::read(&path).unwrap();
            assert!(
                String::from_utf8_lossy(&now).contains(&format!("{epoch:016x}")),
                "the header was written with its epoch"
            );
            drop(log);
            let (log, _) = GraphLog::open(&path, "r1", g).unwrap();
            assert_eq!(log.graph_epoch(), epoch);
        }
    }
}
