//! Polar grids of a floor's places kept on disk between runs.
//!
//! Raytracing every place, its view ring and its training views takes
//! minutes (over two on this machine for the four COLD floors), and every
//! leave-one-floor-out command needs the same grids. A floor's grids are
//! stored under a key that hashes everything they are made from: the
//! extraction version, the view settings, the floor map's cells and
//! geometry, the room outlines when training views use them, and every
//! node of the floor's sequences. A cached file is also checked against a
//! fresh raytrace of the first place of every sequence before it is used,
//! so a change to the extraction that forgot to bump [`VERSION`] shows up
//! as a miss, not as stale grids.
//!
//! File layout (little-endian): `TPGC`, u32 format, u64 key, u32 sequences;
//! per sequence its name, u32 places and per place its own grid, its
//! training views and its ring's grids (each list a u32 count and grids),
//! then u32 path views, each a grid and a class code; then the FNV-1a
//! checksum of everything before it. Grids are packed four cells a byte.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use toponet_mapping::cold::{FloorMap, RoomOutlines, Sequence};
use toponet_mapping::polar::{NUM_CELLS, PolarGrid};
use toponet_mapping::trajectory::TrajectoryConfig;

use crate::places::{SequencePlaces, Views};

/// Names the extraction in the key: bump it when polar grids, view rings,
/// nearby views or path views are computed differently.
pub const VERSION: &str = "grids-v1";

const MAGIC: &[u8; 4] = b"TPGC";
const FORMAT: u32 = 1;
const PACKED: usize = NUM_CELLS.div_ceil(4);

/// The cache key of floor `floor`'s grids.
pub fn key(
    floor: u8,
    map: &FloorMap,
    rooms: Option<&RoomOutlines>,
    sequences: &[&Sequence],
    views: Views,
) -> u64 {
    let mut b: Vec<u8> = Vec::with_capacity(map.cells().len() + 4096);
    let text = format!(
        "{VERSION}|floor {floor}|{views:?}|{:?}|{} x {} res {:?} origin {:?}",
        TrajectoryConfig::default(),
        map.width(),
        map.height(),
        map.resolution().to_bits(),
        map.origin().map(f64::to_bits),
    );
    b.extend_from_slice(text.as_bytes());
    b.extend_from_slice(map.cells());
    if let Some(r) = rooms {
        b.extend_from_slice(format!("{:?}", r.rooms()).as_bytes());
    }
    for s in sequences {
        b.extend_from_slice(format!("|{}|{:?}", s.name, s.topo.nodes()).as_bytes());
    }
    toponet_spn::io::fnv1a(&b)
}

/// Where the grids of `key` live under `dir`.
pub fn path(dir: &Path, key: u64) -> PathBuf {
    dir.join(format!("grids-{key:016x}.tpgc"))
}

fn put_u32(out: &mut Vec<u8>, n: usize) -> anyhow::Result<()> {
    let n = u32::try_from(n).context("more than 2^32 entries")?;
    out.extend_from_slice(&n.to_le_bytes());
    Ok(())
}

fn put_grid(out: &mut Vec<u8>, g: &PolarGrid) {
    let cells = g.to_u8_vec();
    for chunk in cells.chunks(4) {
        let mut byte = 0u8;
        for (k, &c) in chunk.iter().enumerate() {
            byte |= (c & 3) << (2 * k);
        }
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

/// Writes the grids of one floor's sequences (atomically: a temporary
/// file renamed into place).
pub fn save(path: &Path, key: u64, seqs: &[SequencePlaces]) -> anyhow::Result<()> {
    let mut out = Vec::new();
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&FORMAT.to_le_bytes());
    out.extend_from_slice(&key.to_le_bytes());
    put_u32(&mut out, seqs.len())?;
    for s in seqs {
        put_str(&mut out, &s.name)?;
        put_u32(&mut out, s.grids.len())?;
        for i in 0..s.grids.len() {
            put_grid(&mut out, &s.grids[i]);
            put_grids(&mut out, s.views.get(i).map_or(&[], Vec::as_slice))?;
            put_grids(&mut out, s.ring.get(i).map_or(&[], Vec::as_slice))?;
        }
        put_u32(&mut out, s.path_views.len())?;
        for (g, code) in &s.path_views {
            put_grid(&mut out, g);
            put_str(&mut out, code)?;
        }
    }
    let sum = toponet_spn::io::fnv1a(&out);
    out.extend_from_slice(&sum.to_le_bytes());
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("creating cache directory {}", dir.display()))?;
    }
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    std::fs::write(&tmp, &out).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))?;
    Ok(())
}

/// The grids of one floor as [`save`] wrote them: per sequence its name,
/// per place (own grid, training views, ring grids), and its path views.
pub struct Stored {
    pub sequences: Vec<StoredSequence>,
}

pub struct StoredSequence {
    pub name: String,
    pub places: Vec<(PolarGrid, Vec<PolarGrid>, Vec<PolarGrid>)>,
    pub path_views: Vec<(PolarGrid, String)>,
}

struct Reader<'a> {
    b: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn take(&mut self, n: usize) -> anyhow::Result<&[u8]> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.b.len());
        let Some(end) = end else {
            bail!("truncated at byte {}", self.at);
        };
        let s = &self.b[self.at..end];
        self.at = end;
        Ok(s)
    }

    fn u32(&mut self) -> anyhow::Result<usize> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
    }

    fn u64(&mut self) -> anyhow::Result<u64> {
        let mut a = [0u8; 8];
        a.copy_from_slice(self.take(8)?);
        Ok(u64::from_le_bytes(a))
    }

    fn grid(&mut self) -> anyhow::Result<PolarGrid> {
        let packed = self.take(PACKED)?;
        let mut cells = Vec::with_capacity(NUM_CELLS);
        for i in 0..NUM_CELLS {
            let c = (packed[i / 4] >> (2 * (i % 4))) & 3;
            if c > 2 {
                bail!("cell value {c} at byte {}", self.at);
            }
            cells.push(c);
        }
        PolarGrid::from_u8_slice(&cells).context("grid of the wrong size")
    }

    fn grids(&mut self) -> anyhow::Result<Vec<PolarGrid>> {
        let n = self.u32()?;
        // Every grid takes PACKED bytes: a count the rest cannot hold is corrupt.
        if n > (self.b.len() - self.at) / PACKED {
            bail!(
                "{n} grids announced at byte {} do not fit the file",
                self.at
            );
        }
        (0..n).map(|_| self.grid()).collect()
    }

    fn string(&mut self) -> anyhow::Result<String> {
        let n = self.u32()?;
        String::from_utf8(self.take(n)?.to_vec()).context("a name that is not UTF-8")
    }
}

/// Reads the grids stored under `key`; an error says what is wrong with
/// the file (the caller extracts afresh).
pub fn load(path: &Path, key: u64) -> anyhow::Result<Stored> {
    let b = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    if b.len() < 8 + MAGIC.len() + 4 || &b[..4] != MAGIC {
        bail!("not a grid cache file");
    }
    let (payload, sum) = b.split_at(b.len() - 8);
    let mut s = [0u8; 8];
    s.copy_from_slice(sum);
    if toponet_spn::io::fnv1a(payload) != u64::from_le_bytes(s) {
        bail!("checksum mismatch");
    }
    let mut r = Reader {
        b: payload,
        at: MAGIC.len(),
    };
    let format = r.u32()?;
    if format != FORMAT as usize {
        bail!("format {format}, expected {FORMAT}");
    }
    if r.u64()? != key {
        bail!("stored under another key");
    }
    let n = r.u32()?;
    let mut sequences = Vec::new();
    for _ in 0..n {
        let name = r.string()?;
        let places = r.u32()?;
        let mut ps = Vec::new();
        for _ in 0..places {
            let own = r.grid()?;
            let views = r.grids()?;
            let ring = r.grids()?;
            ps.push((own, views, ring));
        }
        let npath = r.u32()?;
        let mut path_views = Vec::new();
        for _ in 0..npath {
            let g = r.grid()?;
            path_views.push((g, r.string()?));
        }
        sequences.push(StoredSequence {
            name,
            places: ps,
            path_views,
        });
    }
    if r.at != payload.len() {
        bail!("{} bytes after the last sequence", payload.len() - r.at);
    }
    Ok(Stored { sequences })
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
        save(&p, 42, &seqs).unwrap();
        let st = load(&p, 42).unwrap();
        assert_eq!(st.sequences.len(), 2);
        for (s, back) in seqs.iter().zip(&st.sequences) {
            assert_eq!(back.name, s.name);
            assert_eq!(back.places.len(), s.grids.len());
            for (i, (own, views, ring)) in back.places.iter().enumerate() {
                assert_eq!(*own, s.grids[i]);
                assert_eq!(
                    views.as_slice(),
                    s.views.get(i).map_or(&[][..], |v| v.as_slice())
                );
                assert_eq!(*ring, s.ring[i]);
            }
            assert_eq!(back.path_views, s.path_views);
        }
        assert_eq!(
            st.sequences[1].places[0].0.count(CellState::Unknown),
            NUM_CELLS
        );
        let _ = std::fs::remove_dir_all(p.parent().unwrap());
    }

    #[test]
    fn another_key_or_a_damaged_file_is_refused() {
        let p = tmp("damaged");
        save(&p, 7, &floor()).unwrap();
        let e = load(&p, 8).err().unwrap();
        assert!(e.to_string().contains("another key"), "{e}");
        let mut b = std::fs::read(&p).unwrap();
        b[40] ^= 1;
        std::fs::write(&p, &b).unwrap();
        let e = load(&p, 7).err().unwrap();
        assert!(e.to_string().contains("checksum"), "{e}");
        std::fs::write(&p, &b[..20]).unwrap();
        assert!(load(&p, 7).is_err());
        std::fs::write(&p, b"not a cache").unwrap();
        let e = load(&p, 7).err().unwrap();
        assert!(e.to_string().contains("not a grid cache"), "{e}");
        let _ = std::fs::remove_dir_all(p.parent().unwrap());
    }
}
