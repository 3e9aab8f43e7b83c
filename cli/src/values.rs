//! Place values kept on disk between runs.
//!
//! A place value is the mean of `log P(x | y)` over the grids a place is
//! seen from, for every member of an ensemble, and `toponet eval` needs
//! those of about 80 sequence maps per split and setup (the training and
//! test floors of the split and of each calibration fold). Computing them
//! was most of a cached run, and with ten classes it was done twice over,
//! because the coarse expert of a 10-class model is the 6-class model of
//! the same floors, whose values the 6-class pass had just made.
//!
//! So the values of one model on one sequence are stored under a key that
//! hashes the name of the model's cache file (itself a hash of everything
//! the model is trained from) and every cell of every grid the places are
//! seen from. A model with a coarse expert keeps its own values and the
//! expert's apart ([`PlaceModel::own_log_likelihoods_of_views`]) and joins
//! them on reading ([`PlaceModel::add_coarse_term`]), so the expert's
//! values are the ones its own setup's evaluation stored. The joined values
//! are the model's to the bit (unit test).
//!
//! File: the payload in `toponet_spn::io::frame` (magic, version, length,
//! checksum). Payload, little-endian: the key as a string, u32 places, u32
//! classes, then the values row by row as f64. A file that does not read
//! back is reported and computed again.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use sha2::{Digest, Sha256};
use toponet_mapping::polar::PolarGrid;
use toponet_model::PlaceModel;
use toponet_spn::io::Reader;

use crate::grid_cache::write_atomically;
use crate::place_cmd::{CacheArgs, Cached, key_of};

const MAGIC: &[u8; 8] = b"TPVALUES";
const FORMAT: u32 = 1;

/// A place model with the cache files it and its coarse expert were read
/// from (or written to).
pub struct Keyed {
    pub model: PlaceModel,
    /// The cache file of the model (without its expert).
    pub own: PathBuf,
    /// The cache file of its coarse expert, if it has one.
    pub coarse: Option<PathBuf>,
    /// Whether the model and its expert were both read from the cache.
    pub hit: bool,
}

impl Keyed {
    /// The model's place values, cached in `cache`'s directory.
    pub fn values<'m>(&'m self, cache: &CacheArgs) -> PlaceValues<'m> {
        PlaceValues::cached(&self.model, &self.own, self.coarse.as_deref(), cache)
    }

    /// The model as one file, for services that load it: its own cache
    /// file where it has no expert; else the whole model (the version 3
    /// file with the expert inside), written to the cache once, named by
    /// the cache files of the two models and the weight. So a service that
    /// loads it gets the place values the model was evaluated with.
    pub fn into_file(self, cache: &CacheArgs) -> anyhow::Result<Cached<PlaceModel>> {
        let (Some(coarse), Some((_, weight))) = (&self.coarse, self.model.coarse()) else {
            return Ok(Cached {
                model: self.model,
                hit: self.hit,
                path: self.own,
            });
        };
        // Each cache file is named by a key of everything its model comes
        // from, so the two names and the weight name the whole model.
        let mut h = Sha256::new();
        h.update(b"place-with-coarse-expert");
        for p in [&self.own, coarse] {
            h.update(
                p.file_name()
                    .map(|n| n.as_encoded_bytes())
                    .unwrap_or_default(),
            );
            h.update([0]);
        }
        h.update(weight.to_le_bytes());
        let path = cache.dir().join(format!("place-{}.tplc", key_of(h)));
        if !path.exists() {
            self.model
                .save(&path)
                .with_context(|| format!("caching the model at {}", path.display()))?;
        }
        Ok(Cached {
            model: self.model,
            hit: self.hit,
            path,
        })
    }
}

/// Where a model's values are stored.
struct Store {
    dir: PathBuf,
    /// Without `coarse`: names the model's whole values. With it: the
    /// model's own values, without its expert's term.
    name: String,
    /// Names the coarse expert's own values.
    coarse: Option<String>,
    /// Compute again and overwrite (`--no-cache`).
    refresh: bool,
}

/// The place values of a model, from the cache where it has them.
pub struct PlaceValues<'m> {
    model: &'m PlaceModel,
    store: Option<Store>,
}

impl<'m> PlaceValues<'m> {
    /// Values computed every time.
    pub fn uncached(model: &'m PlaceModel) -> Self {
        PlaceValues { model, store: None }
    }

    /// Values cached under the name of `file`, the model's cache file. With
    /// `coarse`, its expert's cache file, the model's own values and the
    /// expert's are stored apart; without it, `file` names everything the
    /// values come from (a file holding the model with its expert).
    pub fn cached(
        model: &'m PlaceModel,
        file: &Path,
        coarse: Option<&Path>,
        cache: &CacheArgs,
    ) -> Self {
        let name = |p: &Path| p.file_name().map(|n| n.to_string_lossy().into_owned());
        let Some(own) = name(file) else {
            return Self::uncached(model);
        };
        // A model without an expert has only its own values; without
        // `coarse`, the file holds the expert and names the whole values.
        let coarse = match coarse.filter(|_| model.coarse().is_some()) {
            Some(c) => match name(c) {
                Some(n) => Some(n),
                None => return Self::uncached(model),
            },
            None => None,
        };
        PlaceValues {
            model,
            store: Some(Store {
                dir: cache.dir().join("values"),
                name: own,
                coarse,
                refresh: cache.no_cache,
            }),
        }
    }

    /// [`PlaceModel::log_likelihoods_of_views`] of `places`.
    pub fn of_views(&self, places: &[Vec<&PolarGrid>]) -> anyhow::Result<Vec<Vec<f64>>> {
        let Some(st) = &self.store else {
            return Ok(self.model.log_likelihoods_of_views(places)?);
        };
        let grids = grids_hash(places);
        let nc = self.model.setup().num_classes();
        match (&st.coarse, self.model.coarse()) {
            (Some(cn), Some((coarse, _))) => {
                let mut own = st.get(&st.name, &grids, places.len(), nc, || {
                    Ok(self.model.own_log_likelihoods_of_views(places)?)
                })?;
                let cc = coarse.setup().num_classes();
                let c = st.get(cn, &grids, places.len(), cc, || {
                    Ok(coarse.own_log_likelihoods_of_views(places)?)
                })?;
                self.model.add_coarse_term(&mut own, &c)?;
                Ok(own)
            }
            _ => st.get(&st.name, &grids, places.len(), nc, || {
                Ok(self.model.log_likelihoods_of_views(places)?)
            }),
        }
    }
}

impl Store {
    /// The values stored for model file `name` on grids hashed to `grids`,
    /// or `compute`d and stored.
    fn get(
        &self,
        name: &str,
        grids: &[u8],
        rows: usize,
        cols: usize,
        compute: impl FnOnce() -> anyhow::Result<Vec<Vec<f64>>>,
    ) -> anyhow::Result<Vec<Vec<f64>>> {
        let mut h = Sha256::new();
        h.update(b"place-values-v1|");
        h.update(name.as_bytes());
        h.update([0]);
        h.update(grids);
        let key = key_of(h);
        let path = self.dir.join(format!("{key}.tplv"));
        if !self.refresh && path.exists() {
            match load(&path, &key, rows, cols) {
                Ok(v) => return Ok(v),
                Err(e) => eprintln!(
                    "warning: cached place values {} unreadable ({e:#}); computing them again",
                    path.display()
                ),
            }
        }
        let v = compute()?;
        if let Err(e) = save(&path, &key, &v) {
            // The values are right; only the next run pays for this.
            eprintln!(
                "warning: could not cache place values at {}: {e:#}",
                path.display()
            );
        }
        Ok(v)
    }
}

/// SHA-256 of every cell of every grid, place by place.
fn grids_hash(places: &[Vec<&PolarGrid>]) -> Vec<u8> {
    let mut h = Sha256::new();
    h.update((places.len() as u64).to_le_bytes());
    let mut buf = Vec::new();
    for views in places {
        h.update((views.len() as u64).to_le_bytes());
        for g in views {
            buf.clear();
            buf.extend(g.cells().iter().map(|&c| c as u8));
            h.update(&buf);
        }
    }
    h.finalize().to_vec()
}

fn save(path: &Path, key: &str, values: &[Vec<f64>]) -> anyhow::Result<()> {
    let cols = values.first().map_or(0, Vec::len);
    if values.iter().any(|r| r.len() != cols) {
        bail!("rows of different lengths");
    }
    let mut out = Vec::with_capacity(16 + key.len() + values.len() * cols * 8);
    out.extend_from_slice(&(key.len() as u32).to_le_bytes());
    out.extend_from_slice(key.as_bytes());
    out.extend_from_slice(&(values.len() as u32).to_le_bytes());
    out.extend_from_slice(&(cols as u32).to_le_bytes());
    for x in values.iter().flatten() {
        out.extend_from_slice(&x.to_bits().to_le_bytes());
    }
    write_atomically(path, &toponet_spn::io::frame(MAGIC, FORMAT, &out))
}

fn load(path: &Path, key: &str, rows: usize, cols: usize) -> anyhow::Result<Vec<Vec<f64>>> {
    let b = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let mut r = Reader::new(toponet_spn::io::unframe(
        MAGIC,
        FORMAT,
        &b,
        "a place-value cache file",
    )?);
    let n = r.count(1)?;
    if r.take(n)? != key.as_bytes() {
        bail!("stored under another key");
    }
    let (nr, nc) = (r.u32()? as usize, r.u32()? as usize);
    if (nr, nc) != (rows, cols) {
        bail!("{nr} places of {nc} values, expected {rows} of {cols}");
    }
    if r.remaining() != nr * nc * 8 {
        bail!("{} bytes of values for {nr} x {nc}", r.remaining());
    }
    (0..nr)
        .map(|_| {
            (0..nc)
                .map(|_| Ok(f64::from_bits(r.u64()?)))
                .collect::<anyhow::Result<Vec<f64>>>()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use toponet_mapping::classes::ClassSetup;
    use toponet_mapping::polar::{CellState, NUM_CELLS};
    use toponet_model::PlaceModelConfig;
    use toponet_spn::generate::Dense;

    fn small(seed: u64) -> PlaceModelConfig {
        let dense = Dense {
            decompositions: 1,
            subsets: 2,
            mixtures: 2,
            input_mixtures: 2,
        };
        PlaceModelConfig {
            view: dense,
            view_outputs: 2,
            top: dense,
            seed,
            members: 2,
            ..PlaceModelConfig::default()
        }
    }

    fn grid(k: usize) -> PolarGrid {
        let cells: Vec<CellState> = (0..NUM_CELLS)
            .map(|i| match (i * 7 + k * 3) % 5 {
                0 => CellState::Occupied,
                1 | 2 => CellState::Free,
                _ => CellState::Unknown,
            })
            .collect();
        PolarGrid::try_from(cells).unwrap()
    }

    fn cache_in(tag: &str) -> CacheArgs {
        let dir = std::env::temp_dir().join(format!("toponet-values-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        CacheArgs {
            cache: Some(dir),
            no_cache: false,
        }
    }

    fn files(cache: &CacheArgs) -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(cache.dir().join("values"))
            .map(|d| d.map(|e| e.unwrap().path()).collect())
            .unwrap_or_default();
        v.sort();
        v
    }

    #[test]
    fn cached_values_are_the_models_to_the_bit_and_a_bad_file_is_computed_again() {
        let g: Vec<PolarGrid> = (0..5).map(grid).collect();
        let places = vec![vec![&g[0], &g[1], &g[2]], vec![&g[3]], vec![&g[4], &g[0]]];
        let six = PlaceModel::new(ClassSetup::Six, small(4)).unwrap();
        let ten = PlaceModel::new(ClassSetup::Ten, small(1))
            .unwrap()
            .with_coarse(six.clone(), 1.0)
            .unwrap();
        let want = ten.log_likelihoods_of_views(&places).unwrap();
        let cache = cache_in("bits");
        let (own, coarse) = (Path::new("/x/place-a.tplm"), Path::new("/x/place-b.tplm"));
        let v = PlaceValues::cached(&ten, own, Some(coarse), &cache);
        assert_eq!(v.of_views(&places).unwrap(), want, "computed");
        assert_eq!(files(&cache).len(), 2, "own and coarse values apart");
        assert_eq!(v.of_views(&places).unwrap(), want, "read back");
        // The six-class model's values under its file are the expert's.
        let six_v = PlaceValues::cached(&six, coarse, None, &cache);
        assert_eq!(
            six_v.of_views(&places).unwrap(),
            six.log_likelihoods_of_views(&places).unwrap()
        );
        assert_eq!(files(&cache).len(), 2, "shared with the expert");
        // Other grids, another entry.
        let other = vec![vec![&g[1]], vec![&g[3]], vec![&g[4]]];
        assert_eq!(
            v.of_views(&other).unwrap(),
            ten.log_likelihoods_of_views(&other).unwrap()
        );
        assert_eq!(files(&cache).len(), 4);
        // What is read is the file: plant other values under a key.
        let six_want = six.log_likelihoods_of_views(&places).unwrap();
        let mut planted = false;
        for f in files(&cache) {
            let key = f.file_stem().unwrap().to_str().unwrap().to_string();
            if let Ok(v) = load(&f, &key, places.len(), 6) {
                if v == six_want {
                    let more: Vec<Vec<f64>> = v
                        .iter()
                        .map(|r| r.iter().map(|x| x + 1.0).collect())
                        .collect();
                    save(&f, &key, &more).unwrap();
                    assert_eq!(six_v.of_views(&places).unwrap(), more);
                    save(&f, &key, &v).unwrap();
                    planted = true;
                }
            }
        }
        assert!(planted, "the six-class values are stored");
        // A damaged file is reported and computed again, and mended.
        for f in files(&cache) {
            let mut b = std::fs::read(&f).unwrap();
            let n = b.len();
            b[n - 3] ^= 0x10;
            std::fs::write(&f, &b).unwrap();
        }
        assert_eq!(v.of_views(&places).unwrap(), want, "after damage");
        assert_eq!(v.of_views(&places).unwrap(), want, "mended");
        // A file holding the model with its expert keys the whole values.
        let whole = PlaceValues::cached(&ten, Path::new("/x/place-c.tplc"), None, &cache);
        assert_eq!(whole.of_views(&places).unwrap(), want);
        // Uncached, and bad input, still as the model says.
        assert_eq!(PlaceValues::uncached(&ten).of_views(&places).unwrap(), want);
        assert!(v.of_views(&[vec![]]).is_err(), "a place with no grid");
        let _ = std::fs::remove_dir_all(cache.dir());
    }

    #[test]
    fn a_file_of_another_shape_or_key_is_refused() {
        let cache = cache_in("shape");
        let p = cache.dir().join("values").join("k.tplv");
        save(&p, "k", &[vec![1.0, 2.0], vec![3.0, f64::NEG_INFINITY]]).unwrap();
        assert_eq!(
            load(&p, "k", 2, 2).unwrap(),
            vec![vec![1.0, 2.0], vec![3.0, f64::NEG_INFINITY]]
        );
        assert!(load(&p, "k", 2, 3).is_err());
        assert!(load(&p, "k", 3, 2).is_err());
        assert!(load(&p, "j", 2, 2).is_err());
        let _ = std::fs::remove_dir_all(cache.dir());
    }
}
