//! The places of COLD sequences with their polar grids and class codes,
//! extracted from the floor maps once per run (in parallel).

use std::collections::BTreeMap;

use anyhow::{Context, bail};
use rayon::prelude::*;
use toponet_mapping::polar::PolarGrid;
use toponet_mapping::{ClassSetup, Dataset};

/// The places (not placeholders) of one sequence.
pub struct SequencePlaces {
    pub name: String,
    pub floor: u8,
    pub node_ids: Vec<i64>,
    pub codes: Vec<String>,
    pub grids: Vec<PolarGrid>,
}

impl SequencePlaces {
    /// Class index of every place under `setup` (None: unknown class).
    pub fn labels(&self, setup: ClassSetup) -> Vec<Option<usize>> {
        self.codes.iter().map(|c| setup.class_of_code(c)).collect()
    }
}

/// Parses a split such as `456-7` into (training floors, test floor).
pub fn parse_split(s: &str) -> anyhow::Result<(Vec<u8>, u8)> {
    let (train, test) = s
        .split_once('-')
        .with_context(|| format!("split '{s}' is not of the form TRAIN-TEST, e.g. 456-7"))?;
    let digits = |t: &str| -> anyhow::Result<Vec<u8>> {
        t.chars()
            .filter(|c| *c != ',')
            .map(|c| {
                c.to_digit(10)
                    .map(|d| d as u8)
                    .with_context(|| format!("'{c}' in split '{s}' is not a floor digit"))
            })
            .collect()
    };
    let train = digits(train)?;
    let test = digits(test)?;
    if train.is_empty() || test.len() != 1 {
        bail!("split '{s}' needs one or more training floors and exactly one test floor");
    }
    if train.contains(&test[0]) {
        bail!("split '{s}' tests on a training floor");
    }
    Ok((train, test[0]))
}

/// Extracts the places of every sequence on `floors`, keyed by sequence name.
pub fn load(data: &Dataset, floors: &[u8]) -> anyhow::Result<BTreeMap<String, SequencePlaces>> {
    let mut out = BTreeMap::new();
    for &f in floors {
        if !data.floors().contains(&f) {
            bail!(
                "floor {f} is not in the dataset at {} (it has {:?})",
                data.root().display(),
                data.floors()
            );
        }
        let map = data
            .floor_map(f)
            .with_context(|| format!("loading the map of floor {f}"))?;
        let seqs: Vec<_> = data.sequences_of_floor(f).collect();
        let done: Vec<SequencePlaces> = seqs
            .par_iter()
            .map(|s| {
                let mut sp = SequencePlaces {
                    name: s.name.clone(),
                    floor: f,
                    node_ids: Vec::new(),
                    codes: Vec::new(),
                    grids: Vec::new(),
                };
                for (_, n) in s.topo.places() {
                    sp.node_ids.push(n.id);
                    sp.codes.push(n.class_code.clone());
                    sp.grids.push(PolarGrid::from_floor_map(&map, n.x, n.y));
                }
                sp
            })
            .collect();
        for sp in done {
            out.insert(sp.name.clone(), sp);
        }
    }
    Ok(out)
}

/// One leave-one-floor-out split: its name (`456-7`), training floors, test floor.
pub struct Split {
    pub name: String,
    pub train: Vec<u8>,
    pub test: u8,
}

/// What every leave-one-floor-out command starts from: the parsed splits and
/// class setups, and the places of every floor they touch.
pub struct Protocol {
    pub splits: Vec<Split>,
    pub setups: Vec<ClassSetup>,
    pub places: BTreeMap<String, SequencePlaces>,
}

impl Protocol {
    /// Parses `splits` and `classes` and extracts the places of their floors.
    pub fn load(data: &Dataset, splits: &[String], classes: &[usize]) -> anyhow::Result<Protocol> {
        let t0 = std::time::Instant::now();
        let splits: Vec<Split> = splits
            .iter()
            .map(|s| {
                parse_split(s).map(|(train, test)| Split {
                    name: s.clone(),
                    train,
                    test,
                })
            })
            .collect::<anyhow::Result<_>>()?;
        let setups: Vec<ClassSetup> = classes
            .iter()
            .map(|&c| ClassSetup::from_count(c).map_err(|e| anyhow::anyhow!("--classes: {e}")))
            .collect::<anyhow::Result<_>>()?;
        let mut floors: Vec<u8> = splits
            .iter()
            .flat_map(|s| s.train.iter().copied().chain([s.test]))
            .collect();
        floors.sort_unstable();
        floors.dedup();
        eprintln!("extracting polar grids of the places of floors {floors:?} ...");
        let places = load(data, &floors)?;
        eprintln!(
            "{} sequences, {} places, in {:.1} s",
            places.len(),
            places.values().map(|s| s.grids.len()).sum::<usize>(),
            t0.elapsed().as_secs_f64()
        );
        Ok(Protocol {
            splits,
            setups,
            places,
        })
    }
}
