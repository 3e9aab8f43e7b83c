//! One call of an engine pass on a benchmark batch (see
//! `examples/bench_report.rs`), for deterministic instruction counts:
//!
//! ```text
//! cargo build --release -p toponet-spn --example engine_once
//! RAYON_NUM_THREADS=1 valgrind --tool=callgrind --zero-before='*last_call*' \
//!     target/release/examples/engine_once gradient 2
//! ```
//!
//! The pass is `gradient` (`learn::gradient` over the 256-place batch,
//! discriminative), `forward` (log values of the same batch), `max` (its
//! log max-product values) or `leaf`
//! (leaf derivatives of the template network over 4096 parts); it runs
//! the given number of times (default 1), `last_call` just before the last
//! one, so `--zero-before='*last_call*'` counts a call with warm buffer
//! pools. Prints a checksum of the results, so a change of bits shows.

use toponet_spn::learn::{self, Objective};

#[path = "../benches/common/mod.rs"]
mod common;

fn main() {
    let mut args = std::env::args().skip(1);
    let pass = args.next().unwrap_or_else(|| "gradient".into());
    let reps: usize = args
        .next()
        .map_or(1, |a| a.parse().expect("a repeat count"));
    let mut run: Box<dyn FnMut() -> Vec<f64>> = match pass.as_str() {
        "gradient" | "forward" | "max" => {
            let (net, cells) = common::place_network(1);
            let ev = common::place_evidence(&net, &cells, common::PLACE_BATCH, 2);
            let obj = Objective::Discriminative {
                classes: (0..common::CLASSES).collect(),
                labels: common::place_labels(common::PLACE_BATCH, 3),
                smoothing: 0.0,
            };
            if pass == "gradient" {
                Box::new(move || {
                    let (f, mut g) = learn::gradient(&net, &ev, &obj).unwrap();
                    g.push(f);
                    g
                })
            } else if pass == "forward" {
                Box::new(move || net.log_values(&ev).unwrap().values)
            } else {
                Box::new(move || net.log_max_values(&ev).unwrap().values)
            }
        }
        "leaf" => {
            let (net, vars) = common::three_network(4);
            let ev = common::three_evidence(&net, &vars, common::PART_BATCH, 5);
            Box::new(move || {
                let (_, d) = net.leaf_derivatives(&ev, 0).unwrap();
                d.log_derivs.concat()
            })
        }
        other => panic!("unknown pass {other}: gradient, forward, max or leaf"),
    };
    let mut out = run();
    for r in 1..reps {
        if r + 1 == reps {
            last_call();
        }
        out = run();
    }
    let bits = out.iter().fold(0u64, |h, x| h.rotate_left(7) ^ x.to_bits());
    println!("{pass}: {} values, bits {bits:016x}", out.len());
}

/// A marker for callgrind (see the module docs).
#[inline(never)]
fn last_call() {
    std::hint::black_box(());
}
