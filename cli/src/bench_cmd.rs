//! `toponet bench`: full-map inference time and memory on real test maps:
//! all marginals, the MPE and log P(x) of the instantiated TopoNet, and the
//! loopy-BP MRF baseline on the same map, with place values cached.
//!
//! The TopoNet queries run in a child process (the same executable with
//! `--inference-map`) that loads only the trained TopoNet and the map with
//! its place values, as a deployed aggregator and its workers hold them; so
//! its peak resident memory is that of inference, not of the dataset, polar
//! grids and place model this process needed to produce the values.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use clap::Args;
use serde_json::json;
use toponet_mapping::ClassSetup;
use toponet_model::graph::{Adjacency, SemanticGraph};
use toponet_model::instantiate::{InferenceRequest, Pooling};
use toponet_model::mrf::{BpConfig, CooccurrenceMrf};
use toponet_model::topo::TopoNet;

use crate::check;
use crate::eval_cmd::{TopoNetArgs, cached_toponet, floor_graphs, name_seed, sequence_graph};
use crate::place_cmd::{
    CacheArgs, DataArgs, PAPER_SPLITS, PlaceModelArgs, ViewRingArgs, cached_place_model,
    training_set, with_coarse_expert, write_json,
};
use crate::places::{self, parse_split};

#[derive(Args, Debug)]
pub struct BenchArgs {
    #[command(flatten)]
    pub data: DataArgs,
    #[command(flatten)]
    pub model: PlaceModelArgs,
    #[command(flatten)]
    pub ring: ViewRingArgs,
    #[command(flatten)]
    pub toponet: TopoNetArgs,
    #[command(flatten)]
    pub cache: CacheArgs,
    /// Class setup: 6 or 10 classes.
    #[arg(long, default_value_t = 10)]
    pub classes: usize,
    /// Timed repetitions of each query.
    #[arg(long, default_value_t = 30, value_parser = check::at_least_one,
          allow_negative_numbers = true)]
    pub repeats: usize,
    /// Besides the largest map, the maps closest to these node counts
    /// (comma-separated; the paper timed 105 and 155 nodes).
    #[arg(long, default_value = "155,105",
          value_parser = check::comma_list(str::parse::<usize>, "node counts"))]
    pub near: check::List<usize>,
    /// Rounds of context propagation timed besides the exact marginals
    /// (`propagated_s`: log-linear pooling, temperature 0, as `toponet
    /// eval` calibrates it; 16 is the largest count of its grid).
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u16).range(1..=64), value_name = "N")]
    pub propagation_rounds: u16,
    /// Write the figures as JSON.
    #[arg(long, value_name = "PATH")]
    pub json: Option<PathBuf>,
    /// Keep the saved maps (with their place values) in DIR, e.g. to
    /// profile the timed inference alone on one of them; by default they go
    /// to a temporary directory removed afterwards.
    #[arg(long, value_name = "DIR")]
    pub maps_dir: Option<PathBuf>,
    /// Internal: time inference on this saved map (written by `toponet
    /// bench` itself) in a fresh process, so its peak memory is that of
    /// inference with cached place values alone, and print the figures.
    #[arg(long, value_name = "FILE", hide = true, requires = "inference_model")]
    pub inference_map: Option<PathBuf>,
    /// Internal: the TopoNet file for --inference-map.
    #[arg(long, value_name = "FILE", hide = true)]
    pub inference_model: Option<PathBuf>,
    /// Internal: the decomposition seed for --inference-map.
    #[arg(long, hide = true, default_value_t = 0)]
    pub inference_seed: u64,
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

/// The timed part, run in a process of its own (`--inference-map`): loads
/// the TopoNet and the map with its cached place values, decomposes, and
/// times every query; prints the figures as one JSON object.
fn inference_only(a: &BenchArgs, map: &Path, model: &Path) -> anyhow::Result<()> {
    let text =
        std::fs::read_to_string(map).with_context(|| format!("reading {}", map.display()))?;
    let g = SemanticGraph::from_json(
        &serde_json::from_str(&text).with_context(|| format!("parsing {}", map.display()))?,
    )?;
    drop(text);
    let toponet = TopoNet::load(model).with_context(|| format!("loading {}", model.display()))?;
    let decompositions = a.toponet.decompositions;
    let t = Instant::now();
    let inst = toponet.instantiate(&g, decompositions, a.inference_seed)?;
    let decompose_s = t.elapsed().as_secs_f64();
    let reps = a.repeats;
    let marg = time(reps, || {
        Ok(toponet.infer(&g, &inst, InferenceRequest::MARGINALS)?)
    })?;
    let mpe = time(reps, || {
        Ok(toponet.infer(&g, &inst, InferenceRequest::MPE)?)
    })?;
    let ll = time(reps, || {
        Ok(toponet.infer(&g, &inst, InferenceRequest::LOG_LIKELIHOOD)?)
    })?;
    let rounds = usize::from(a.propagation_rounds);
    let damping = a.toponet.context_damping;
    let propagated = time(reps, || {
        Ok(toponet.infer_propagated(
            &g,
            &inst,
            InferenceRequest::MARGINALS,
            0.0,
            Pooling::LogLinear,
            rounds,
            damping,
        )?)
    })?;
    let log_likelihood = toponet
        .infer(&g, &inst, InferenceRequest::LOG_LIKELIHOOD)?
        .log_likelihood;
    let m = json!({
        "nodes": g.len(),
        "decompositions": inst.num_decompositions(),
        "distinct_parts": inst.parts().len(),
        "decompose_s": decompose_s,
        "marginals_s": stats(marg),
        "mpe_s": stats(mpe),
        "loglik_s": stats(ll),
        "propagated_s": stats(propagated),
        "propagation_rounds": rounds,
        "log_likelihood": log_likelihood,
        "peak_rss_bytes": peak_rss(),
    });
    println!("{}", serde_json::to_string(&m)?);
    Ok(())
}

pub fn bench(a: &BenchArgs) -> anyhow::Result<()> {
    let t = &a.toponet;
    if t.place_value_scale != 1.0
        || t.decomposition_temperature != 1.0
        || t.decomposition_pooling != Pooling::Linear
        || t.context_rounds != 1
    {
        bail!(
            "bench times the model as trained: --place-value-scale, --decomposition-temperature, \
             --decomposition-pooling and --context-rounds do not apply to it \
             (--propagation-rounds sets the context rounds it times)"
        );
    }
    if let (Some(map), Some(model)) = (&a.inference_map, &a.inference_model) {
        return inference_only(a, map, model);
    }
    let setup = ClassSetup::from_count(a.classes).map_err(|e| anyhow::anyhow!("--classes: {e}"))?;
    // Tried before the benchmark, not found unwritable after it.
    if let Some(p) = &a.json {
        check::output_file("--json", p)?;
    }
    if let Some(d) = &a.maps_dir {
        check::output_dir("--maps-dir", d)?;
    }
    a.cache.check()?;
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
    let mut chosen = vec![largest];
    for &n in &a.near {
        let near = sizes
            .iter()
            .min_by_key(|s| s.0.abs_diff(n))
            .context("no sequences")?
            .clone();
        if !chosen.iter().any(|c| c.1 == near.1) {
            chosen.push(near);
        }
    }
    let cfg = a.toponet.config()?;
    let exe = std::env::current_exe().context("locating the toponet executable")?;
    let tmp = a.maps_dir.clone().unwrap_or_else(|| {
        std::env::temp_dir().join(format!("toponet-bench-{}", std::process::id()))
    });
    std::fs::create_dir_all(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    let mut maps = Vec::new();
    for (nodes, name, floor) in chosen {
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
        let views = a.model.views(a.ring.ring());
        let all = places::load(&data, &floors, views, &train, &a.cache)?;
        let (grids, labels) = training_set(&all, &train, setup);
        let what = format!("{}cls {split} place", a.classes);
        let place = cached_place_model(setup, &a.model, &a.cache, &grids, &labels, &what)?;
        let place = with_coarse_expert(place, &all, &train, &a.model, &a.cache, &what)?;
        let values = place.values(&a.cache);
        let train_graphs = floor_graphs(&data, &all, &train, &values, setup)?;
        let cached = cached_toponet(&train_graphs, &cfg, &a.cache)?;
        let mrf = CooccurrenceMrf::train(&train_graphs)?;
        let sp = all
            .get(&name)
            .with_context(|| format!("no places of {name}"))?;
        let g = sequence_graph(&data, sp, &values, setup)?;
        drop(train_graphs);
        drop(all);
        drop(values);
        drop(place);
        let seed = a.toponet.seed ^ name_seed(&name);

        // TopoNet inference in a fresh process that holds only the model and
        // this map's place values: its peak RSS is inference's footprint.
        let map_file = tmp.join(format!("{name}.json"));
        write_json(&map_file, &g.to_json())?;
        let out = std::process::Command::new(&exe)
            .arg("bench")
            .arg("--inference-map")
            .arg(&map_file)
            .arg("--inference-model")
            .arg(&cached.path)
            .arg("--inference-seed")
            .arg(seed.to_string())
            .arg("--decompositions")
            .arg(cfg.decompositions.to_string())
            .arg("--repeats")
            .arg(a.repeats.to_string())
            .arg("--propagation-rounds")
            .arg(a.propagation_rounds.to_string())
            .arg("--context-damping")
            .arg(a.toponet.context_damping.to_string())
            .stderr(std::process::Stdio::inherit())
            .output()
            .with_context(|| format!("running {}", exe.display()))?;
        if !out.status.success() {
            bail!("the inference process for {name} failed ({})", out.status);
        }
        let mut m: serde_json::Value = serde_json::from_slice(&out.stdout)
            .context("reading the inference process's figures")?;
        // The child must have computed what this process computes.
        let inst = cached.model.instantiate(&g, cfg.decompositions, seed)?;
        let here = cached
            .model
            .infer(&g, &inst, InferenceRequest::LOG_LIKELIHOOD)?
            .log_likelihood;
        let there = m["log_likelihood"].as_f64().unwrap_or(f64::NAN);
        if here.to_bits() != there.to_bits() {
            bail!("{name}: the inference process got log P(x) = {there}, this one {here}");
        }

        let bp = BpConfig {
            seed,
            ..BpConfig::default()
        };
        let bp_r = mrf.infer(&g, &bp)?;
        let mrf_t = time(a.repeats.clamp(1, 10), || Ok(mrf.infer(&g, &bp)?))?;
        if let Some(o) = m.as_object_mut() {
            o.insert("sequence".into(), json!(name));
            o.insert("model".into(), json!(cached.path));
            o.insert("classes".into(), json!(a.classes));
            o.insert("mrf_s".into(), stats(mrf_t));
            o.insert("mrf_iterations".into(), json!(bp_r.iterations));
            o.insert("mrf_converged".into(), json!(bp_r.converged));
            o.insert("bench_process_peak_rss_bytes".into(), json!(peak_rss()));
        }
        println!("{}", serde_json::to_string_pretty(&m)?);
        maps.push(m);
    }
    if a.maps_dir.is_none() {
        let _ = std::fs::remove_dir_all(&tmp);
    } else {
        eprintln!("kept the maps in {}", tmp.display());
    }
    if let Some(p) = &a.json {
        write_json(p, &json!({"maps": maps}))?;
        eprintln!("wrote {}", p.display());
    }
    Ok(())
}
