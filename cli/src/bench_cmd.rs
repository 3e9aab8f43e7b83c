//! `toponet bench`: full-map inference time and memory on real test maps:
//! all marginals, the MPE and log P(x) of the instantiated TopoNet, and the
//! loopy-BP MRF baseline on the same map, with place values cached.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, bail};
use clap::Args;
use serde_json::json;
use toponet_mapping::ClassSetup;
use toponet_model::graph::Adjacency;
use toponet_model::instantiate::InferenceRequest;
use toponet_model::mrf::{BpConfig, CooccurrenceMrf};

use crate::eval_cmd::{TopoNetArgs, cached_toponet, name_seed, semantic_graph};
use crate::place_cmd::{
    CacheArgs, DataArgs, PAPER_SPLITS, PlaceModelArgs, cached_place_model, training_set, write_json,
};
use crate::places::{self, parse_split};

#[derive(Args, Debug)]
pub struct BenchArgs {
    #[command(flatten)]
    pub data: DataArgs,
    #[command(flatten)]
    pub model: PlaceModelArgs,
    #[command(flatten)]
    pub toponet: TopoNetArgs,
    #[command(flatten)]
    pub cache: CacheArgs,
    /// Class setup.
    #[arg(long, default_value_t = 10)]
    pub classes: usize,
    /// Timed repetitions of each query.
    #[arg(long, default_value_t = 30)]
    pub repeats: usize,
    /// Node count of the second map (the sequence closest to it is used).
    #[arg(long, default_value_t = 105)]
    pub near: usize,
    /// Write the figures as JSON.
    #[arg(long, value_name = "PATH")]
    pub json: Option<PathBuf>,
}

fn stats(mut xs: Vec<f64>) -> serde_json::Value {
    xs.sort_by(f64::total_cmp);
    let q = |p: f64| xs[((xs.len() - 1) as f64 * p).round() as usize];
    json!({"median": q(0.5), "p90": q(0.9)})
}

/// Peak resident set size of this process (VmHWM), in bytes.
fn peak_rss() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Resident set size now (`VmRSS`), bytes.
fn current_rss() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Resets the peak RSS counter (Linux `clear_refs` 5), so the peak of the
/// timed inference is measured apart from data loading and training.
fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

fn time<T>(reps: usize, mut f: impl FnMut() -> anyhow::Result<T>) -> anyhow::Result<Vec<f64>> {
    let mut out = Vec::with_capacity(reps);
    f()?; // warm-up
    for _ in 0..reps {
        let t = Instant::now();
        std::hint::black_box(f()?);
        out.push(t.elapsed().as_secs_f64());
    }
    Ok(out)
}

pub fn bench(a: &BenchArgs) -> anyhow::Result<()> {
    let setup = ClassSetup::from_count(a.classes).map_err(|e| anyhow::anyhow!("--classes: {e}"))?;
    let data = a.data.open()?;
    let sizes: Vec<(usize, String, u8)> = data
        .sequences()
        .iter()
        .map(|s| (s.topo.len(), s.name.clone(), s.floor))
        .collect();
    let largest = sizes
        .iter()
        .max_by_key(|s| s.0)
        .context("no sequences")?
        .clone();
    let near = sizes
        .iter()
        .min_by_key(|s| s.0.abs_diff(a.near))
        .context("no sequences")?
        .clone();
    let cfg = a.toponet.config()?;
    let mut maps = Vec::new();
    for (nodes, name, floor) in [largest, near] {
        let split = PAPER_SPLITS
            .iter()
            .map(|s| parse_split(s).map(|(tr, te)| (s.to_string(), tr, te)))
            .collect::<anyhow::Result<Vec<_>>>()?
            .into_iter()
            .find(|(_, _, te)| *te == floor);
        let Some((split, train, _)) = split else {
            bail!("no paper split tests on floor {floor}");
        };
        eprintln!("{name}: {nodes} nodes, split {split}");
        let mut floors = train.clone();
        floors.push(floor);
        let all = places::load(&data, &floors, a.model.nearby(), &train)?;
        let (grids, labels) = training_set(&all, &train, setup);
        let what = format!("{}cls {split} place", a.classes);
        let place = cached_place_model(setup, &a.model, &a.cache, &grids, &labels, &what)?.model;
        let graph_of = |n: &str| -> anyhow::Result<_> {
            let seq = data
                .sequence(n)
                .with_context(|| format!("no sequence {n}"))?;
            semantic_graph(seq, &all[n], &place, setup, a.toponet.place_value_scale)
        };
        let train_graphs = all
            .values()
            .filter(|s| train.contains(&s.floor))
            .map(|s| graph_of(&s.name))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let toponet = cached_toponet(&train_graphs, &cfg, &a.cache)?.model;
        let mrf = CooccurrenceMrf::train(&train_graphs)?;
        let g = graph_of(&name)?;
        // From here on only the models and the map's cached place values
        // are needed: free the grids and the place model first.
        drop(train_graphs);
        drop(all);
        drop(place);
        let seed = a.toponet.seed ^ name_seed(&name);
        let peak_before = peak_rss();
        let reset = reset_peak_rss();
        let rss_start = current_rss();
        let t = Instant::now();
        let inst = toponet.instantiate(&g, cfg.decompositions, seed)?;
        let decompose_s = t.elapsed().as_secs_f64();
        let reps = a.repeats.max(1);
        let marg = time(reps, || {
            Ok(toponet.infer(&g, &inst, InferenceRequest::MARGINALS)?)
        })?;
        let mpe = time(reps, || {
            Ok(toponet.infer(&g, &inst, InferenceRequest::MPE)?)
        })?;
        let ll = time(reps, || {
            Ok(toponet.infer(&g, &inst, InferenceRequest::LOG_LIKELIHOOD)?)
        })?;
        let bp = BpConfig {
            seed,
            ..BpConfig::default()
        };
        let bp_r = mrf.infer(&g, &bp)?;
        let mrf_t = time(reps.min(10), || Ok(mrf.infer(&g, &bp)?))?;
        let peak = peak_rss();
        let m = json!({
            "sequence": name,
            "nodes": g.len(),
            "decompositions": inst.num_decompositions(),
            "distinct_parts": inst.parts().len(),
            "classes": a.classes,
            "decompose_s": decompose_s,
            "marginals_s": stats(marg),
            "mpe_s": stats(mpe),
            "loglik_s": stats(ll),
            "mrf_s": stats(mrf_t),
            "mrf_iterations": bp_r.iterations,
            "mrf_converged": bp_r.converged,
            "peak_rss_bytes": peak,
            "peak_rss_bytes_before_inference": peak_before,
            "peak_rss_reset": reset,
            "rss_bytes_at_start_of_inference": rss_start,
            "peak_rss_growth_during_inference_bytes": peak.zip(rss_start).map(|(p, s)| p.saturating_sub(s)),
        });
        println!("{}", serde_json::to_string_pretty(&m)?);
        maps.push(m);
    }
    if let Some(p) = &a.json {
        write_json(p, &json!({"maps": maps}))?;
        eprintln!("wrote {}", p.display());
    }
    Ok(())
}
