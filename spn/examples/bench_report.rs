//! Prints the size, the forward flops and the measured rates of the two
//! reference networks (the engine's speed targets).
//!
//! Run with `cargo run --release -p toponet-spn --example bench_report`.

use std::time::{Duration, Instant};

use toponet_spn::learn::{self, Objective};

#[path = "../benches/common/mod.rs"]
mod common;

/// Runs `f` repeatedly for about `budget` and returns calls per second.
fn rate(budget: Duration, mut f: impl FnMut()) -> f64 {
    f();
    let start = Instant::now();
    let mut n = 0u64;
    while start.elapsed() < budget {
        f();
        n += 1;
    }
    n as f64 / start.elapsed().as_secs_f64()
}

fn main() {
    let budget = Duration::from_secs(3);
    let threads = rayon::current_num_threads();
    println!("rayon threads: {threads}");

    let (net, cells) = common::place_network(1);
    let ev = common::place_evidence(&net, &cells, common::PLACE_BATCH, 2);
    let obj = Objective::Discriminative {
        classes: (0..common::CLASSES).collect(),
        labels: common::place_labels(common::PLACE_BATCH, 3),
        smoothing: 0.0,
    };
    let flops = net.forward_flops() as f64;
    println!(
        "place: {} blocks, {} weights, {} forward flops/sample",
        net.blocks().len(),
        net.num_weights(),
        net.forward_flops()
    );
    let batch = common::PLACE_BATCH as f64;
    let r = rate(budget, || {
        std::hint::black_box(net.log_values(&ev).unwrap());
    }) * batch;
    println!(
        "place forward:          {r:>12.0} places/s  {:>6.2} GFLOP/s (target >= 3000)",
        r * flops / 1e9
    );
    let r = rate(budget, || {
        std::hint::black_box(learn::gradient(&net, &ev, &obj).unwrap());
    }) * batch;
    println!(
        "place forward+backward: {r:>12.0} places/s  {:>6.2} GFLOP/s of forward work (target >= 1000)",
        r * flops / 1e9
    );

    let (net, vars) = common::three_network(4);
    let ev = common::three_evidence(&net, &vars, common::PART_BATCH, 5);
    let flops = net.forward_flops() as f64;
    println!(
        "three: {} blocks, {} weights, {} forward flops/sample",
        net.blocks().len(),
        net.num_weights(),
        net.forward_flops()
    );
    let batch = common::PART_BATCH as f64;
    let r = rate(budget, || {
        std::hint::black_box(net.leaf_derivatives(&ev, 0).unwrap());
    }) * batch;
    println!(
        "three value+30 clamped: {r:>12.0} parts/s   {:>6.2} GFLOP/s of forward work (target >= 1000000)",
        r * flops / 1e9
    );
}
