//! Support for the end-to-end tests: the embedded pipeline (re-exported
//! from `toponet-embedded`) and small models trained from a seed.

#![deny(missing_docs)]

use std::path::{Path, PathBuf};

pub use toponet_embedded::*;
use toponet_mapping::{ClassSetup, PolarGrid};

/// Small models trained from `seed` on a few places of `floors`, written
/// to `dir`: a place model and a TopoNet. For CI: seconds, not hours.
pub fn tiny_models(dir: &Path, floors: &[u8], seed: u64) -> anyhow::Result<(PathBuf, PathBuf)> {
    use toponet_model::graph::SemanticGraph;
    use toponet_model::template_spn::TemplateTrainConfig;
    use toponet_model::topo::{TopoNet, TopoNetConfig};
    use toponet_model::{PlaceModel, PlaceModelConfig, TrainConfig};
    use toponet_spn::generate::Dense;
    use toponet_spn::learn::{AdamConfig, EmConfig};

    std::fs::create_dir_all(dir)?;
    let setup = ClassSetup::Six;
    let data = toponet_mapping::Dataset::open_default()?;
    let mut grids = Vec::new();
    let mut labels = Vec::new();
    let mut graphs = Vec::new();
    for &f in floors {
        let map = data.floor_map(f)?;
        let Some(seq) = data.sequences_of_floor(f).next() else {
            continue;
        };
        let mut values = Vec::new();
        for n in seq.topo.nodes() {
            let class = setup.class_of_code(&n.class_code);
            if !n.placeholder
                && let Some(c) = class
            {
                grids.push(PolarGrid::from_floor_map(&map, n.x, n.y));
                labels.push(c);
            }
            values.push(None);
        }
        graphs.push((seq.topo.clone(), values, f));
    }
    let cfg = PlaceModelConfig {
        view: Dense {
            decompositions: 1,
            subsets: 2,
            mixtures: 2,
            input_mixtures: 2,
        },
        view_outputs: 2,
        top: Dense {
            decompositions: 1,
            subsets: 2,
            mixtures: 2,
            input_mixtures: 2,
        },
        seed,
        ..PlaceModelConfig::default()
    };
    let mut place = PlaceModel::new(setup, cfg)?;
    let train = TrainConfig {
        adam: AdamConfig {
            learning_rate: 0.05,
            epochs: 3,
            batch_size: 32,
            seed,
            ..AdamConfig::default()
        },
        augment_rotations: false,
        ..TrainConfig::default()
    };
    let refs: Vec<&PolarGrid> = grids.iter().collect();
    place.train(&refs, &labels, &train, &mut |_| {})?;
    // Template SPNs on the same maps, with the place model's values.
    let mut sgs = Vec::new();
    for (topo, mut values, f) in graphs {
        let map = data.floor_map(f)?;
        let places: Vec<usize> = (0..topo.nodes().len())
            .filter(|&i| !topo.nodes()[i].placeholder)
            .collect();
        let grids: Vec<PolarGrid> = places
            .iter()
            .map(|&i| PolarGrid::from_floor_map(&map, topo.nodes()[i].x, topo.nodes()[i].y))
            .collect();
        let refs: Vec<&PolarGrid> = grids.iter().collect();
        for (&i, lv) in places.iter().zip(place.log_likelihoods(&refs)?) {
            values[i] = Some(lv);
        }
        sgs.push(SemanticGraph::from_topo(&topo, setup, &values)?);
    }
    let tcfg = TopoNetConfig {
        train_decompositions: 2,
        train: TemplateTrainConfig {
            em: EmConfig {
                iterations: 5,
                prior: 0.5,
            },
            seed,
        },
        ..TopoNetConfig::default()
    };
    let topo = TopoNet::train(&sgs, &tcfg)?;
    let (pp, tp) = (dir.join("place.model"), dir.join("toponet.model"));
    place.save(&pp)?;
    topo.save(&tp)?;
    Ok((pp, tp))
}
