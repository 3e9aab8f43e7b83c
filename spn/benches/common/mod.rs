//! The two reference networks of the engine's speed targets, shared by the
//! criterion benchmarks and `examples/bench_report.rs`.
//!
//! - *place*: the DGSM place-model shape. 1176 ternary cells (8 views of 147),
//!   their indicator leaves shared by all 10 classes; per class one
//!   `Dense{1,2,4,3}` per view (4 roots) and a `Dense{4,4,5,5}` over the
//!   eight views; one output per class.
//! - *three*: a template SPN over 3 soft variables of arity 10,
//!   `Dense{1,3,5,5}` with one root.

#![allow(dead_code)]

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use toponet_spn::generate::Dense;
use toponet_spn::{BlockId, Evidence, MISSING, Network, NetworkBuilder, VarId};

/// Classes of the place model.
pub const CLASSES: usize = 10;
/// Views of a place.
pub const VIEWS: usize = 8;
/// Cells per view.
pub const CELLS_PER_VIEW: usize = 147;
/// Places per benchmark batch.
pub const PLACE_BATCH: usize = 256;
/// Parts per benchmark batch of the template SPN.
pub const PART_BATCH: usize = 4096;

/// The place network and its cell variables.
pub fn place_network(seed: u64) -> (Network, Vec<VarId>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut b = NetworkBuilder::new();
    let cells: Vec<VarId> = (0..VIEWS * CELLS_PER_VIEW).map(|_| b.variable(3)).collect();
    let leaves: Vec<BlockId> = cells.iter().map(|&v| b.indicator(v).unwrap()).collect();
    let view = Dense {
        decompositions: 1,
        subsets: 2,
        mixtures: 4,
        input_mixtures: 3,
    };
    let top = Dense {
        decompositions: 4,
        subsets: 4,
        mixtures: 5,
        input_mixtures: 5,
    };
    for _ in 0..CLASSES {
        let views: Vec<BlockId> = leaves
            .chunks(CELLS_PER_VIEW)
            .map(|l| view.generate(&mut b, l, 4, &mut rng).unwrap())
            .collect();
        let root = top.generate(&mut b, &views, 1, &mut rng).unwrap();
        b.output(root, 0).unwrap();
    }
    let mut net = b.build().unwrap();
    net.randomize(&mut rng);
    (net, cells)
}

/// A batch of random places: uniform cell values, about 10% missing.
pub fn place_evidence(net: &Network, cells: &[VarId], len: usize, seed: u64) -> Evidence {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut ev = Evidence::new(net, len);
    for i in 0..len {
        for &c in cells {
            let x = if rng.random::<f64>() < 0.1 {
                MISSING
            } else {
                rng.random_range(0..3)
            };
            ev.set(i, c, x).unwrap();
        }
    }
    ev
}

/// Random class labels for a batch of places.
pub fn place_labels(len: usize, seed: u64) -> Vec<u32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..len)
        .map(|_| rng.random_range(0..CLASSES as u32))
        .collect()
}

/// The template network over three soft variables of arity 10.
pub fn three_network(seed: u64) -> (Network, Vec<VarId>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut b = NetworkBuilder::new();
    let vars: Vec<VarId> = (0..3).map(|_| b.soft_variable(10)).collect();
    let leaves: Vec<BlockId> = vars.iter().map(|&v| b.soft_evidence(v).unwrap()).collect();
    let g = Dense {
        decompositions: 1,
        subsets: 3,
        mixtures: 5,
        input_mixtures: 5,
    };
    let root = g.generate(&mut b, &leaves, 1, &mut rng).unwrap();
    b.output(root, 0).unwrap();
    let mut net = b.build().unwrap();
    net.randomize(&mut rng);
    (net, vars)
}

/// A batch of parts with random soft log-weights and no hard values.
pub fn three_evidence(net: &Network, vars: &[VarId], len: usize, seed: u64) -> Evidence {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut ev = Evidence::new(net, len);
    let mut w = [0.0; 10];
    for i in 0..len {
        for &v in vars {
            w.iter_mut().for_each(|x| *x = -3.0 * rng.random::<f64>());
            ev.set_soft(i, v, &w).unwrap();
        }
    }
    ev
}
