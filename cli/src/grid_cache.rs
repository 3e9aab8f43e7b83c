//! Polar grids of a floor's places kept on disk between runs.
//!
//! Raytracing every place, its view ring and its training views takes
//! minutes (over two on this machine for the four COLD floors), and every
//! leave-one-floor-out command needs the same grids. A floor's places are
//! stored under a key that hashes everything they are made from, like the
//! keys of cached models: the extraction version, the view settings, the
//! floor map's cells and geometry, the room outlines when training views use
//! them, and every node of the floor's sequences. The caller also checks a
//! loaded file against the data and against a fresh raytrace of the first
//! place of every sequence, so a change to the extraction that forgot to
//! bump [`VERSION`] shows up as a miss, not as stale grids.
//!
//! File: the payload in `toponet_spn::io::frame` (magic, version, length,
//! checksum). Payload, little-endian: the key, u32 sequences, and per
//! sequence the fields of [`SequencePlaces`] in order, each list a u32
//! count; grids are packed four cells a byte.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::{Context, bail};
use sha2::{Digest, Sha256};
use toponet_mapping::cold::{FloorMap, RoomOutlines, Sequence};
use toponet_mapping::polar::{NUM_CELLS, PolarGrid};
use toponet_mapping::trajectory::TrajectoryConfig;
use toponet_spn::io::Reader;

use crate::places::{SequencePlaces, Views};

/// Names the extraction in the key: bump it when polar grids, view rings,
/// nearby views or path views are computed differently.
pub const VERSION: &str = "grids-v1";

const MAGIC: &[u8; 8] = b"TPGRIDS\0";
const FORMAT: u32 = 1;
const PACKED: usize = NUM_CELLS.div_ceil(4);

/// The cache key of floor `floor`'s places.
pub fn key(
    floor: u8,
    map: &FloorMap,
    rooms: Option<&RoomOutlines>,
    sequences: &[&Sequence],
    views: Views,
) -> String {
    let mut h = Sha256::new();
    h.update(
        format!(
            "{VERSION}|floor {floor}|{views:?}|{:?}|{} x {} res {:?} origin {:?}",
            TrajectoryConfig::default(),
            map.width(),
            map.height(),
            map.resolution().to_bits(),
            map.origin().map(f64::to_bits),
        )
        .as_bytes(),
    );
    h.update(map.cells());
    if let Some(r) = rooms {
        h.update(format!("|rooms {:?}", r.rooms()).as_bytes());
    }
    for s in sequences {
        h.update(format!("|{}|{:?}", s.name, s.topo.nodes()).as_bytes());
    }
    crate::place_cmd::key_of(h)
}

/// Where the places of `key` live under `dir`.
pub fn path(dir: &Path, key: &str) -> PathBuf {
    dir.join(format!("grids-{key}.tpgc"))
}

fn put_u32(out: &mut Vec<u8>, n: usize) -> anyhow::Result<()> {
    let n = u32::try_from(n).context("more than 2^32 entries")?;
    out.extend_from_slice(&n.to_le_bytes());
    Ok(())
}

fn put_grid(out: &mut Vec<u8>, g: &PolarGrid) {
    for chunk in g.to_u8_vec().chunks(4) {
        let byte = chunk
            .iter()
            .enumerate()
            .fold(0u8, |b, (k, &c)| b | ((c & 3) << (2 * k)));
        out.push(byte);
    }
}

fn put_grids(out: &mut Vec<u8>, gs: &[PolarGrid]) -> anyhow::Result<()> {
    put_u32(out, gs.len())?;
    gs.iter().for_each(|g| put_grid(out, g));
    Ok(())
}

fn put_str(out: &mut Vec<u8>, s: &str) -> anyhow::Result<()> {
    put_u32(out, s.len())?;
    out.extend_from_slice(s.as_bytes());
    Ok(())
}

/// Writes one floor's places (atomically: a temporary file renamed into
/// place).
pub fn save(path: &Path, key: &str, seqs: &[SequencePlaces]) -> anyhow::Result<()> {
    let mut out = Vec::new();
    put_str(&mut out, key)?;
    put_u32(&mut out, seqs.len())?;
    for s in seqs {
        put_str(&mut out, &s.name)?;
        out.push(s.floor);
        put_u32(&mut out, s.node_ids.len())?;
        s.node_ids
            .iter()
            .for_each(|id| out.extend_from_slice(&id.to_le_bytes()));
        put_u32(&mut out, s.codes.len())?;
        for c in &s.codes {
            put_str(&mut out, c)?;
        }
        put_grids(&mut out, &s.grids)?;
        put_u32(&mut out, s.views.len())?;
        for v in &s.views {
            put_grids(&mut out, v)?;
        }
        put_u32(&mut out, s.path_views.len())?;
        for (g, code) in &s.path_views {
            put_grid(&mut out, g);
            put_str(&mut out, code)?;
        }
        put_u32(&mut out, s.ring.len())?;
        for r in &s.ring {
            put_grids(&mut out, r)?;
        }
    }
    write_atomically(path, &toponet_spn::io::frame(MAGIC, FORMAT, &out))
}

/// Writes a cache file whole or not at all: into a temporary file of this
/// process and call (so no two writers share one), then renamed into
/// place; makes the directory first.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    static WRITES: AtomicU64 = AtomicU64::new(0);
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("creating cache directory {}", dir.display()))?;
    }
    let n = WRITES.fetch_add(1, Ordering::Relaxed);
    let tmp = path.with_extension(format!("tmp{}-{n}", std::process::id()));
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))?;
    Ok(())
}

fn grid(r: &mut Reader<'_>) -> anyhow::Result<PolarGrid> {
    let packed = r.take(PACKED)?;
    let cells: Vec<u8> = (0..NUM_CELLS)
        .map(|i| (packed[i / 4] >> (2 * (i % 4))) & 3)
        .collect();
    if cells.contains(&3) {
        bail!("a cell of value 3");
    }
    PolarGrid::from_u8_slice(&cells).context("grid of the wrong size")
}

fn grids(r: &mut Reader<'_>) -> anyhow::Result<Vec<PolarGrid>> {
    let n = r.count(PACKED)?;
    (0..n).map(|_| grid(r)).collect()
}

fn string(r: &mut Reader<'_>) -> anyhow::Result<String> {
    let n = r.count(1)?;
    String::from_utf8(r.take(n)?.to_vec()).context("a name that is not UTF-8")
}

/// Reads the places [`save`] wrote under `key`; an error says what is wrong
/// with the file (the caller extracts afresh).
pub fn load(path: &Path, key: &str) -> anyhow::Result<Vec<SequencePlaces>> {
    let b = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let mut r = Reader::new(toponet_spn::io::unframe(
        MAGIC,
        FORMAT,
        &b,
        "a grid cache file",
    )?);
    if string(&mut r)? != key {
        bail!("stored under another key");
    }
    let n = r.count(1)?;
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let name = string(&mut r)?;
        let floor = r.u8()?;
        let ids = r.count(8)?;
        let node_ids = (0..ids)
            .map(|_| r.u64().map(|x| x as i64))
            .collect::<Result<_, _>>()?;
        let nc = r.count(4)?;
        let codes = (0..nc).map(|_| string(&mut r)).collect::<Result<_, _>>()?;
        let grids_ = grids(&mut r)?;
        let nv = r.count(4)?;
        let views = (0..nv).map(|_| grids(&mut r)).collect::<Result<_, _>>()?;
        let np = r.count(PACKED + 4)?;
        let path_views = (0..np)
            .map(|_| Ok((grid(&mut r)?, string(&mut r)?)))
            .collect::<anyhow::Result<_>>()?;
        let nr = r.count(4)?;
        let ring = (0..nr).map(|_| grids(&mut r)).collect::<Result<_, _>>()?;
        out.push(SequencePlaces {
            name,
            floor,
            node_ids,
            codes,
            grids: grids_,
            views,
            path_views,
            ring,
        });
    }
    if r.remaining() != 0 {
        bail!("{} bytes after the last sequence", r.remaining());
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use toponet_mapping::CellState;

    /// A grid whose cells cycle through the three states from `offset`.
    fn grid(offset: usize) -> PolarGrid {
        let cells: Vec<u8> = (0..NUM_CELLS).map(|i| ((i + offset) % 3) as u8).collect();
        PolarGrid::from_u8_slice(&cells).unwrap()
    }

    fn floor() -> Vec<SequencePlaces> {
        vec![
            SequencePlaces {
                name: "floor9_test_a".into(),
                floor: 9,
                node_ids: vec![3, 5],
                codes: vec!["CR".into(), "1PO".into()],
                grids: vec![grid(0), grid(1)],
                views: vec![vec![grid(0), grid(2)], vec![grid(1)]],
                path_views: vec![(grid(2), "CR".into())],
                ring: vec![vec![grid(1), grid(2), grid(0)], vec![]],
            },
            SequencePlaces {
                name: "floor9_test_b".into(),
                floor: 9,
                node_ids: vec![1],
                codes: vec!["DW".into()],
                grids: vec![PolarGrid::unknown()],
                views: vec![],
                path_views: vec![],
                ring: vec![vec![]],
            },
        ]
    }

    fn tmp(tag: &str) -> PathBuf {
        let d =
            std::env::temp_dir().join(format!("toponet-gridcache-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d.join("grids.tpgc")
    }

    #[test]
    fn grids_come_back_cell_for_cell() {
        let p = tmp("roundtrip");
        let seqs = floor();
        save(&p, "k42", &seqs).unwrap();
        let back = load(&p, "k42").unwrap();
        assert_eq!(back.len(), 2);
        for (s, b) in seqs.iter().zip(&back) {
            assert_eq!(
                (&b.name, b.floor, &b.node_ids, &b.codes),
                (&s.name, s.floor, &s.node_ids, &s.codes)
            );
            assert_eq!(b.grids, s.grids);
            assert_eq!(b.views, s.views);
            assert_eq!(b.ring, s.ring);
            assert_eq!(b.path_views, s.path_views);
        }
        assert_eq!(back[1].grids[0].count(CellState::Unknown), NUM_CELLS);
        let _ = std::fs::remove_dir_all(p.parent().unwrap());
    }

    #[test]
    fn another_key_or_a_damaged_file_is_refused() {
        let p = tmp("damaged");
        save(&p, "k7", &floor()).unwrap();
        let e = load(&p, "k8").err().unwrap();
        assert!(e.to_string().contains("another key"), "{e}");
        let mut b = std::fs::read(&p).unwrap();
        b[40] ^= 1;
        std::fs::write(&p, &b).unwrap();
        let e = load(&p, "k7").err().unwrap();
        assert!(e.to_string().contains("checksum"), "{e}");
        std::fs::write(&p, &b[..20]).unwrap();
        assert!(load(&p, "k7").is_err());
        std::fs::write(&p, b"not a cache").unwrap();
        let e = load(&p, "k7").err().unwrap();
        assert!(e.to_string().contains("not a grid cache"), "{e}");
        let _ = std::fs::remove_dir_all(p.parent().unwrap());
    }
}
