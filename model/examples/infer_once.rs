//! One warm `TopoNet::infer` call on a saved bench map, for deterministic
//! instruction counts (the map format is `toponet bench`'s, see
//! `cli/src/bench_cmd.rs`):
//!
//! ```text
//! cargo build --release -p toponet-model --example infer_once
//! RAYON_NUM_THREADS=1 valgrind --tool=callgrind --zero-before='*last_call*' \
//!     target/release/examples/infer_once marginals MAP.json MODEL.tpnt
//! ```
//!
//! The query is `marginals`, `mpe`, `ll` (log P(x) only) or `all`; the
//! map is decomposed 40 times with seed 0 (the bench child's defaults), the
//! query runs `reps` times (default 2: one warm-up), `last_call` wrapping
//! the last one. Prints a checksum of every bit of the answers.
//! `job-TEMPLATE-QUERY` (e.g. `job-star4-marginals`) evaluates only that
//! template's part batch, `last_job` wrapping the last evaluation (use
//! `--zero-before='*last_job*'`).

use std::hint::black_box;

use toponet_model::graph::{Adjacency, SemanticGraph};
use toponet_model::instantiate::{InferenceRequest, Instantiation, MapInference};
use toponet_model::topo::TopoNet;

#[inline(never)]
fn last_call(
    model: &TopoNet,
    g: &SemanticGraph,
    inst: &Instantiation,
    req: InferenceRequest,
) -> MapInference {
    model.infer(g, inst, req).unwrap()
}

/// One part evaluation of a `job-TEMPLATE-QUERY` run (the last one).
#[inline(never)]
fn last_job(
    spn: &toponet_model::template_spn::TemplateSpn,
    batch: &toponet_model::template_spn::PartBatch,
) -> toponet_model::template_spn::PartResults {
    toponet_model::template_spn::evaluate_parts(spn, batch).unwrap()
}

/// FNV-1a over 64-bit words.
fn fnv(words: impl IntoIterator<Item = u64>) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for w in words {
        for b in w.to_le_bytes() {
            h ^= b as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    h
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let query = args.first().map_or("marginals", String::as_str);
    let map = args.get(1).expect("MAP.json");
    let model = args.get(2).expect("MODEL.tpnt");
    let reps: usize = args.get(3).map_or(2, |a| a.parse().expect("a count"));
    // `job-TEMPLATE-QUERY`: only that template's part evaluation.
    let (job, query) = match query.strip_prefix("job-").and_then(|q| q.split_once('-')) {
        Some((t, q)) => (Some(t.to_string()), q),
        None => (None, query),
    };
    let req = match query {
        "marginals" => InferenceRequest::MARGINALS,
        "mpe" => InferenceRequest::MPE,
        "ll" => InferenceRequest::LOG_LIKELIHOOD,
        "all" => InferenceRequest::ALL,
        q => panic!("unknown query {q}"),
    };
    let text = std::fs::read_to_string(map).unwrap();
    let g = SemanticGraph::from_json(&serde_json::from_str(&text).unwrap()).unwrap();
    let model = TopoNet::load(std::path::Path::new(model)).unwrap();
    let inst = model.instantiate(&g, 40, 0).unwrap();
    if let Some(t) = job {
        let jobs = inst.jobs(&g, false, req.part_outputs()).unwrap();
        let j = jobs
            .iter()
            .find(|j| j.batch.template.name() == t)
            .expect("no such job");
        let spn = model.spn(j.batch.template).unwrap();
        for _ in 1..reps {
            black_box(toponet_model::template_spn::evaluate_parts(spn, &j.batch).unwrap());
        }
        black_box(last_job(spn, &j.batch));
        return;
    }
    if let Some(n) = std::env::var("INFER_ONCE_TIME")
        .ok()
        .and_then(|n| n.parse::<usize>().ok())
    {
        // Wall-clock median and p90 of `n` warm calls (noisy; for a feel).
        black_box(model.infer(&g, &inst, req).unwrap());
        let mut t: Vec<f64> = (0..n)
            .map(|_| {
                let s = std::time::Instant::now();
                black_box(model.infer(&g, &inst, req).unwrap());
                s.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        t.sort_by(f64::total_cmp);
        let q = |p: f64| t[((t.len() - 1) as f64 * p).round() as usize];
        println!("{query} median {:.3} ms p90 {:.3} ms", q(0.5), q(0.9));
        return;
    }
    for _ in 1..reps {
        black_box(model.infer(&g, &inst, req).unwrap());
    }
    let r = last_call(&model, &g, &inst, req);
    if std::env::var_os("INFER_ONCE_PARTS").is_some() {
        let mut count = std::collections::BTreeMap::new();
        for p in inst.parts() {
            *count.entry(p.template.name()).or_insert(0usize) += 1;
        }
        eprintln!("distinct parts per template: {count:?}");
    }
    let mpe = r.mpe.as_ref();
    println!(
        "{query} nodes={} parts={} logP={:016x} ({}) marg={:016x} dw={:016x} mpe={:016x} assign={:016x} dec={}",
        g.len(),
        inst.parts().len(),
        r.log_likelihood.to_bits(),
        r.log_likelihood,
        fnv(r.marginals.iter().map(|x| x.to_bits())),
        fnv(r.log_decomposition_weights.iter().map(|x| x.to_bits())),
        mpe.map_or(0, |m| m.log_value.to_bits()),
        mpe.map_or(0, |m| fnv(m.assignment.iter().map(|&a| a as u64))),
        mpe.map_or(usize::MAX, |m| m.decomposition),
    );
}
