//! Criterion benchmarks of the two reference networks (see `common`):
//! place-model forward and forward+backward, template-SPN value plus all
//! clamped values.

// `criterion_group!` defines an undocumented public function.
#![allow(missing_docs)]

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use toponet_spn::learn::{self, Objective};

mod common;

fn place(c: &mut Criterion) {
    let (net, cells) = common::place_network(1);
    let ev = common::place_evidence(&net, &cells, common::PLACE_BATCH, 2);
    let obj = Objective::Discriminative {
        classes: (0..common::CLASSES).collect(),
        labels: common::place_labels(common::PLACE_BATCH, 3),
        smoothing: 0.0,
    };
    let mut g = c.benchmark_group("place");
    g.throughput(Throughput::Elements(common::PLACE_BATCH as u64));
    g.sample_size(10);
    g.bench_function("forward", |b| b.iter(|| net.log_values(&ev).unwrap()));
    g.bench_function("forward_backward", |b| {
        b.iter(|| learn::gradient(&net, &ev, &obj).unwrap())
    });
    g.finish();
}

fn three(c: &mut Criterion) {
    let (net, vars) = common::three_network(4);
    let ev = common::three_evidence(&net, &vars, common::PART_BATCH, 5);
    let mut g = c.benchmark_group("three");
    g.throughput(Throughput::Elements(common::PART_BATCH as u64));
    g.bench_function("value_and_clamped", |b| {
        b.iter(|| net.leaf_derivatives(&ev, 0).unwrap())
    });
    g.finish();
}

criterion_group!(benches, place, three);
criterion_main!(benches);
