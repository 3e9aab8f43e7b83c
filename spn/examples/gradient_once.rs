//! One `learn::gradient` of the place network over one benchmark batch
//! (256 places), for deterministic instruction counts:
//!
//! ```text
//! cargo build --release -p toponet-spn --example gradient_once
//! RAYON_NUM_THREADS=1 valgrind --tool=callgrind --toggle-collect='*learn*gradient*' \
//!     target/release/examples/gradient_once
//! ```
//!
//! Prints a checksum of the gradient, so a change of results shows. An
//! optional argument repeats the gradient that many times (for `perf`);
//! `last_call` runs just before the last one, so
//! `--zero-before='*last_call*'` counts a call with warm buffer pools.

use toponet_spn::learn::{self, Objective};

#[path = "../benches/common/mod.rs"]
mod common;

fn main() {
    let (net, cells) = common::place_network(1);
    let ev = common::place_evidence(&net, &cells, common::PLACE_BATCH, 2);
    let obj = Objective::Discriminative {
        classes: (0..common::CLASSES).collect(),
        labels: common::place_labels(common::PLACE_BATCH, 3),
    };
    let reps: usize = std::env::args()
        .nth(1)
        .map_or(1, |a| a.parse().expect("a repeat count"));
    let (mut f, mut g) = learn::gradient(&net, &ev, &obj).unwrap();
    for r in 1..reps {
        if r + 1 == reps {
            last_call();
        }
        (f, g) = learn::gradient(&net, &ev, &obj).unwrap();
    }
    let sum: f64 = g.iter().sum();
    let bits = g.iter().fold(0u64, |h, x| h.rotate_left(7) ^ x.to_bits());
    println!("objective {f:.12e}  gradient sum {sum:.12e}  bits {bits:016x}");
}

/// A marker for callgrind (see the module docs).
#[inline(never)]
fn last_call() {
    std::hint::black_box(());
}
