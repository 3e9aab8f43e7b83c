//! `toponet eval`: the paper's evaluation of TopoNet against local SPNs and
//! SPNs + MRF, leave one floor out: place classification (Table A),
//! placeholder classification (Table B) and novelty detection (AUC), with
//! pictures like the paper's Fig. 6 and Fig. 7.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, bail};
use clap::Args;
use rayon::prelude::*;
use serde_json::json;
use sha2::{Digest, Sha256};
use toponet_mapping::polar::PolarGrid;
use toponet_mapping::{ClassSetup, Dataset, Sequence};
use toponet_model::PlaceModel;
use toponet_model::graph::{Adjacency, NodeKind, SemanticGraph};
use toponet_model::instantiate::InferenceRequest;
use toponet_model::metrics::{MeanStd, argmax};
use toponet_model::mrf::{BpConfig, CooccurrenceMrf};
use toponet_model::novelty::{paper_swap_count, per_node_score, roc, swap_pairs};
use toponet_model::template::Template;
use toponet_model::template_spn::TemplateTrainConfig;
use toponet_model::topo::{TopoNet, TopoNetConfig};
use toponet_spn::learn::EmConfig;

use crate::place_cmd::{
    CacheArgs, Cached, DataArgs, PAPER_SPLITS, PlaceModelArgs, cached_place_model, training_set,
    write_json,
};
use crate::places::{Protocol, SequencePlaces, Split};
use crate::render_map::{self, DrawNode};

/// The paper's figures (DESIGN.md section 6), as fractions.
struct Paper {
    local: f64,
    mrf: f64,
    toponet: f64,
    ph_mrf: f64,
    ph_toponet: f64,
    auc_mrf: Option<f64>,
    auc_toponet: Option<f64>,
}

fn paper(classes: usize) -> Option<Paper> {
    match classes {
        6 => Some(Paper {
            local: 0.9596,
            mrf: 0.9547,
            toponet: 0.9691,
            ph_mrf: 0.9116,
            ph_toponet: 0.9446,
            auc_mrf: Some(0.99),
            auc_toponet: Some(0.96),
        }),
        10 => Some(Paper {
            local: 0.7906,
            mrf: 0.7515,
            toponet: 0.8014,
            ph_mrf: 0.6045,
            ph_toponet: 0.6449,
            auc_mrf: None,
            auc_toponet: None,
        }),
        _ => None,
    }
}

/// How the TopoNet is shaped and trained.
#[derive(Args, Clone, Debug)]
pub struct TopoNetArgs {
    /// Decompositions of each test map.
    #[arg(long, default_value_t = 40)]
    pub decompositions: usize,
    /// Decompositions of each training map.
    #[arg(long, default_value_t = 10)]
    pub train_decompositions: usize,
    /// EM rounds of the template SPNs.
    #[arg(long, default_value_t = 40)]
    pub em_iterations: usize,
    /// Dirichlet smoothing of the EM counts.
    #[arg(long, default_value_t = 0.5)]
    pub em_prior: f64,
    /// Templates, comma-separated, matched largest first (singletons always added):
    /// singleton, pair, three, star3, star4.
    #[arg(long, value_delimiter = ',', default_values_t = ["star4".to_string(), "star3".to_string(), "three".to_string(), "pair".to_string()])]
    pub templates: Vec<String>,
    /// Multiplies every place value log P(x | y) (a temperature calibration of
    /// the discriminatively trained place model, shared by every method; 1 = as trained).
    #[arg(long, default_value_t = 1.0)]
    pub place_value_scale: f64,
    /// Mixes the node marginals over decompositions by P(x | d)^T: 1 is the
    /// exact posterior of the mixture, 0 averages the decompositions equally.
    #[arg(long, default_value_t = 1.0, value_name = "T")]
    pub decomposition_temperature: f64,
    /// Seed of template structures, weights, decompositions, swaps and BP schedules.
    #[arg(long = "toponet-seed", id = "toponet_seed", default_value_t = 0)]
    pub seed: u64,
}

impl TopoNetArgs {
    pub fn config(&self) -> anyhow::Result<TopoNetConfig> {
        let templates = self
            .templates
            .iter()
            .map(|t| Template::from_name(t).with_context(|| format!("unknown template '{t}'")))
            .collect::<anyhow::Result<Vec<_>>>()?;
        Ok(TopoNetConfig {
            templates,
            train_decompositions: self.train_decompositions,
            decompositions: self.decompositions,
            train: TemplateTrainConfig {
                em: EmConfig {
                    iterations: self.em_iterations,
                    prior: self.em_prior,
                },
                seed: self.seed,
            },
        })
    }
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    #[command(flatten)]
    pub data: DataArgs,
    #[command(flatten)]
    pub model: PlaceModelArgs,
    #[command(flatten)]
    pub toponet: TopoNetArgs,
    #[command(flatten)]
    pub cache: CacheArgs,
    /// Class setups to evaluate (comma-separated).
    #[arg(long, value_delimiter = ',', default_values_t = [6usize, 10])]
    pub classes: Vec<usize>,
    /// Leave-one-floor-out splits TRAIN-TEST (comma-separated).
    #[arg(long, value_delimiter = ',', default_values_t = PAPER_SPLITS.map(String::from))]
    pub splits: Vec<String>,
    /// Also write every figure as JSON (accuracies as fractions).
    #[arg(long, value_name = "PATH")]
    pub json: Option<PathBuf>,
    /// Directory for pictures (semantic maps, ROC curves).
    #[arg(long, value_name = "DIR", default_value = "out/eval")]
    pub out: PathBuf,
}

/// Stable 64-bit hash of a name (FNV-1a), for per-sequence seeds.
pub fn name_seed(name: &str) -> u64 {
    toponet_spn::io::fnv1a(name.as_bytes())
}

/// The semantic graph of `seq` with place values from `model`.
pub fn semantic_graph(
    seq: &Sequence,
    sp: &SequencePlaces,
    model: &PlaceModel,
    setup: ClassSetup,
    scale: f64,
) -> anyhow::Result<SemanticGraph> {
    let refs: Vec<&PolarGrid> = sp.grids.iter().collect();
    let mut ll = model.log_likelihoods(&refs)?;
    if scale != 1.0 {
        ll.iter_mut().flatten().for_each(|v| *v *= scale);
    }
    let mut lv: Vec<Option<Vec<f64>>> = vec![None; seq.topo.len()];
    for (n, ((idx, node), v)) in seq.topo.places().zip(ll).enumerate() {
        if sp.node_ids.get(n) != Some(&node.id) {
            bail!("{}: places out of order", seq.name);
        }
        lv[idx] = Some(v);
    }
    Ok(SemanticGraph::from_topo(&seq.topo, setup, &lv)?)
}

fn graph_hash(h: &mut Sha256, g: &SemanticGraph) {
    h.update((g.len() as u64).to_le_bytes());
    for n in g.nodes() {
        h.update(n.class.unwrap_or(u32::MAX).to_le_bytes());
        h.update([n.kind as u8]);
        if let Some(lv) = &n.log_values {
            for v in lv {
                h.update(v.to_bits().to_le_bytes());
            }
        }
    }
    for (a, b) in g.edges() {
        h.update((a as u64).to_le_bytes());
        h.update((b as u64).to_le_bytes());
    }
}

/// Loads the cached TopoNet for these training maps and settings, or trains and caches it.
pub fn cached_toponet(
    graphs: &[SemanticGraph],
    cfg: &TopoNetConfig,
    cache: &CacheArgs,
) -> anyhow::Result<Cached<TopoNet>> {
    let mut h = Sha256::new();
    h.update(b"toponet-v1");
    h.update(format!("{cfg:?}").as_bytes());
    let structures: Vec<_> = cfg
        .template_set()
        .iter()
        .map(|&t| cfg.structure(t))
        .collect();
    h.update(format!("{structures:?}").as_bytes());
    for g in graphs {
        graph_hash(&mut h, g);
    }
    let key: String = h
        .finalize()
        .iter()
        .take(10)
        .map(|b| format!("{b:02x}"))
        .collect();
    let dir = cache.dir();
    let path = dir.join(format!("toponet-{key}.tpnt"));
    if !cache.no_cache && path.exists() {
        match TopoNet::load(&path) {
            Ok(m) => {
                return Ok(Cached {
                    model: m,
                    hit: true,
                    path,
                });
            }
            Err(e) => eprintln!(
                "warning: cached TopoNet {} unreadable ({e}); retraining",
                path.display()
            ),
        }
    }
    let m = TopoNet::train(graphs, cfg)?;
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    m.save(&path)
        .with_context(|| format!("caching the TopoNet at {}", path.display()))?;
    Ok(Cached {
        model: m,
        hit: false,
        path,
    })
}

/// Accuracy over the nodes of `kind` with a known class, if there are any.
pub fn node_accuracy(g: &SemanticGraph, pred: &[usize], kind: NodeKind) -> Option<f64> {
    let (mut right, mut total) = (0usize, 0usize);
    for (n, p) in g.nodes().iter().zip(pred) {
        if n.kind == kind
            && let Some(c) = n.class
        {
            total += 1;
            right += (c as usize == *p) as usize;
        }
    }
    (total > 0).then(|| right as f64 / total as f64)
}

/// The local model's answer: the argmax of each node's place values.
fn local_argmax(g: &SemanticGraph) -> Vec<usize> {
    (0..g.len()).map(|i| argmax(g.log_values(i))).collect()
}

/// Everything measured on one test sequence.
struct SeqResult {
    name: String,
    local: Option<f64>,
    mrf: Option<f64>,
    toponet: Option<f64>,
    ph_mrf: Option<f64>,
    ph_toponet: Option<f64>,
    bp_iterations: usize,
    bp_converged: bool,
    /// Novelty scores (per-node log-likelihoods): original, then swapped maps.
    nov_toponet: (f64, Vec<f64>),
    nov_mrf: (f64, Vec<f64>),
    toponet_pred: Vec<usize>,
}

fn ms(xs: impl Iterator<Item = Option<f64>>) -> MeanStd {
    let v: Vec<f64> = xs.flatten().collect();
    MeanStd::of(&v)
}

fn msj(m: MeanStd) -> serde_json::Value {
    json!({"mean": m.mean, "std": m.std})
}

fn auc_of(
    results: &[&SeqResult],
    f: impl Fn(&SeqResult) -> &(f64, Vec<f64>),
) -> Option<toponet_model::novelty::Roc> {
    let familiar: Vec<f64> = results.iter().map(|r| -f(r).0).collect();
    let novel: Vec<f64> = results
        .iter()
        .flat_map(|r| f(r).1.iter().map(|x| -x))
        .collect();
    roc(&familiar, &novel).ok()
}

fn pct(m: &MeanStd) -> String {
    format!("{:6.2}% ± {:5.2}%", 100.0 * m.mean, 100.0 * m.std)
}

pub fn eval(a: &EvalArgs) -> anyhow::Result<()> {
    let t0 = Instant::now();
    let data: Dataset = a.data.open()?;
    let Protocol {
        splits,
        setups,
        places: all,
    } = Protocol::load(&data, &a.splits, &a.classes, a.model.nearby())?;
    let cfg = a.toponet.config()?;
    let bp = BpConfig {
        seed: a.toponet.seed,
        ..BpConfig::default()
    };
    let mut json_setups = Vec::new();
    let mut summary = Vec::new();
    for &setup in &setups {
        let nc = setup.num_classes();
        let pairs = swap_pairs(nc, paper_swap_count(nc), a.toponet.seed ^ nc as u64)?;
        let mut split_results: Vec<(String, Vec<u8>, u8, Vec<SeqResult>)> = Vec::new();
        for Split { name, train, test } in &splits {
            let (grids, labels) = training_set(&all, train, setup);
            if grids.is_empty() {
                bail!("split {name}: no labelled training places");
            }
            let what = format!("{nc}cls {name} place");
            let Cached {
                model: place,
                hit: cached,
                ..
            } = cached_place_model(setup, &a.model, &a.cache, &grids, &labels, &what)?;
            if cached {
                eprintln!("{what}: using the cached place model");
            }
            let graph_of = |sp: &SequencePlaces| -> anyhow::Result<SemanticGraph> {
                let seq = data
                    .sequence(&sp.name)
                    .with_context(|| format!("no sequence {}", sp.name))?;
                semantic_graph(seq, sp, &place, setup, a.toponet.place_value_scale)
            };
            let train_graphs: Vec<SemanticGraph> = all
                .values()
                .filter(|s| train.contains(&s.floor))
                .map(graph_of)
                .collect::<anyhow::Result<_>>()?;
            let t_train = Instant::now();
            let Cached {
                model: toponet,
                hit: cached,
                ..
            } = cached_toponet(&train_graphs, &cfg, &a.cache)?;
            eprintln!(
                "{nc}cls {name}: TopoNet {} in {:.1} s",
                if cached { "from the cache" } else { "trained" },
                t_train.elapsed().as_secs_f64()
            );
            let mrf = CooccurrenceMrf::train(&train_graphs)?;
            let test_seqs: Vec<&SequencePlaces> =
                all.values().filter(|s| s.floor == *test).collect();
            let results: Vec<SeqResult> = test_seqs
                .par_iter()
                .map(|sp| -> anyhow::Result<SeqResult> {
                    let g = graph_of(sp)?;
                    let seed = a.toponet.seed ^ name_seed(&sp.name);
                    let local = local_argmax(&g);
                    let bp_r = mrf.infer(&g, &BpConfig { seed, ..bp })?;
                    let mrf_pred = bp_r.argmax(nc);
                    let inst = toponet.instantiate(&g, cfg.decompositions, seed)?;
                    let r = toponet.infer_tempered(
                        &g,
                        &inst,
                        InferenceRequest::MARGINALS,
                        a.toponet.decomposition_temperature,
                    )?;
                    let pred = r.argmax();
                    if std::env::var_os("TOPONET_DIAG").is_some() {
                        diagnose(&sp.name, &g, &inst, &r, &pred);
                    }
                    let nobs = g.num_observed();
                    let mut nov_t = Vec::new();
                    let mut nov_m = Vec::new();
                    for &(x, y) in &pairs {
                        let s = g.with_swapped_classes(x, y)?;
                        let l = toponet.infer(&s, &inst, InferenceRequest::LOG_LIKELIHOOD)?;
                        nov_t.push(per_node_score(l.log_likelihood, nobs));
                        let b = mrf.infer(&s, &BpConfig { seed, ..bp })?;
                        nov_m.push(per_node_score(b.log_partition, nobs));
                    }
                    Ok(SeqResult {
                        name: sp.name.clone(),
                        local: node_accuracy(&g, &local, NodeKind::Place),
                        mrf: node_accuracy(&g, &mrf_pred, NodeKind::Place),
                        toponet: node_accuracy(&g, &pred, NodeKind::Place),
                        ph_mrf: node_accuracy(&g, &mrf_pred, NodeKind::Placeholder),
                        ph_toponet: node_accuracy(&g, &pred, NodeKind::Placeholder),
                        bp_iterations: bp_r.iterations,
                        bp_converged: bp_r.converged,
                        nov_toponet: (per_node_score(r.log_likelihood, nobs), nov_t),
                        nov_mrf: (per_node_score(bp_r.log_partition, nobs), nov_m),
                        toponet_pred: pred,
                    })
                })
                .collect::<anyhow::Result<_>>()?;
            // Fig. 6: the first test sequence of the floor.
            if let Some(r0) = results.first() {
                let seq = data.sequence(&r0.name).context("sequence vanished")?;
                let map = data.floor_map(seq.floor)?;
                let nodes = |pred: Option<&[usize]>| -> Vec<DrawNode> {
                    seq.topo
                        .nodes()
                        .iter()
                        .enumerate()
                        .map(|(i, n)| DrawNode {
                            x: n.x,
                            y: n.y,
                            placeholder: n.placeholder,
                            class: match pred {
                                Some(p) => Some(p[i]),
                                None => setup.class_of_code(&n.class_code),
                            },
                        })
                        .collect()
                };
                let png = a.out.join(format!("map-{nc}cls-{}.png", r0.name));
                render_map::semantic_map_png(
                    &png,
                    &format!("{} {nc} CLASSES (SPLIT {name})", r0.name),
                    &map,
                    seq.topo.edges(),
                    &[
                        ("GROUND TRUTH", nodes(None)),
                        ("TOPONET", nodes(Some(&r0.toponet_pred))),
                    ],
                    setup.classes(),
                )?;
                eprintln!("wrote {}", png.display());
            }
            split_results.push((name.clone(), train.clone(), *test, results));
        }

        // Tables.
        let p = paper(nc);
        println!();
        println!("Table A: place classification, {nc} classes (mean ± std over test sequences)");
        println!(
            "{:>8}  {:>18}  {:>18}  {:>18}  {:>6}",
            "split", "local SPNs", "SPNs + MRF", "TopoNet", ">= both"
        );
        let mut wins_a = 0;
        let mut wins_b = 0;
        let mut json_splits = Vec::new();
        for (name, train, test, rs) in &split_results {
            let (l, m, t) = (
                ms(rs.iter().map(|r| r.local)),
                ms(rs.iter().map(|r| r.mrf)),
                ms(rs.iter().map(|r| r.toponet)),
            );
            let win = t.mean >= l.mean && t.mean >= m.mean;
            wins_a += win as usize;
            println!(
                "{:>8}  {}  {}  {}  {:>6}",
                name,
                pct(&l),
                pct(&m),
                pct(&t),
                if win { "yes" } else { "no" }
            );
            let (pm, pt) = (
                ms(rs.iter().map(|r| r.ph_mrf)),
                ms(rs.iter().map(|r| r.ph_toponet)),
            );
            wins_b += (pt.mean > pm.mean) as usize;
            let refs: Vec<&SeqResult> = rs.iter().collect();
            let (at, am) = (
                auc_of(&refs, |r| &r.nov_toponet).map(|r| r.auc),
                auc_of(&refs, |r| &r.nov_mrf).map(|r| r.auc),
            );
            let seqs: serde_json::Map<String, serde_json::Value> = rs
                .iter()
                .map(|r| {
                    (
                        r.name.clone(),
                        json!({
                            "places": {"local": r.local, "mrf": r.mrf, "toponet": r.toponet},
                            "placeholders": {"mrf": r.ph_mrf, "toponet": r.ph_toponet},
                            "novelty_score": {"toponet": r.nov_toponet.0, "mrf": r.nov_mrf.0,
                                              "toponet_swapped": r.nov_toponet.1, "mrf_swapped": r.nov_mrf.1},
                            "bp_iterations": r.bp_iterations,
                            "bp_converged": r.bp_converged,
                        }),
                    )
                })
                .collect();
            json_splits.push(json!({
                "split": name, "train": train, "test": test,
                "places": {"local": msj(l), "mrf": msj(m), "toponet": msj(t)},
                "placeholders": {"mrf": msj(pm), "toponet": msj(pt)},
                "novelty_auc": {"mrf": am, "toponet": at},
                "sequences": seqs,
            }));
        }
        let every: Vec<&SeqResult> = split_results.iter().flat_map(|s| s.3.iter()).collect();
        let (l, m, t) = (
            ms(every.iter().map(|r| r.local)),
            ms(every.iter().map(|r| r.mrf)),
            ms(every.iter().map(|r| r.toponet)),
        );
        println!(
            "{:>8}  {}  {}  {}  {:>6}",
            "overall",
            pct(&l),
            pct(&m),
            pct(&t),
            format!("{wins_a}/{}", split_results.len())
        );
        if let Some(p) = &p {
            println!(
                "{:>8}  {:>18}  {:>18}  {:>18}",
                "paper",
                format!("{:.2}%", 100.0 * p.local),
                format!("{:.2}%", 100.0 * p.mrf),
                format!("{:.2}%", 100.0 * p.toponet)
            );
        }
        println!();
        println!("Table B: placeholder classification, {nc} classes");
        println!(
            "{:>8}  {:>18}  {:>18}  {:>6}",
            "split", "SPNs + MRF", "TopoNet", "> MRF"
        );
        for (name, _, _, rs) in &split_results {
            let (pm, pt) = (
                ms(rs.iter().map(|r| r.ph_mrf)),
                ms(rs.iter().map(|r| r.ph_toponet)),
            );
            println!(
                "{:>8}  {}  {}  {:>6}",
                name,
                pct(&pm),
                pct(&pt),
                if pt.mean > pm.mean { "yes" } else { "no" }
            );
        }
        let (pm, pt) = (
            ms(every.iter().map(|r| r.ph_mrf)),
            ms(every.iter().map(|r| r.ph_toponet)),
        );
        println!(
            "{:>8}  {}  {}  {:>6}",
            "overall",
            pct(&pm),
            pct(&pt),
            format!("{wins_b}/{}", split_results.len())
        );
        if let Some(p) = &p {
            println!(
                "{:>8}  {:>18}  {:>18}",
                "paper",
                format!("{:.2}%", 100.0 * p.ph_mrf),
                format!("{:.2}%", 100.0 * p.ph_toponet)
            );
        }
        let roc_t = auc_of(&every, |r| &r.nov_toponet);
        let roc_m = auc_of(&every, |r| &r.nov_mrf);
        let (at, am) = (roc_t.as_ref().map(|r| r.auc), roc_m.as_ref().map(|r| r.auc));
        let fmt = |x: Option<f64>| x.map_or("n/a".to_string(), |v| format!("{v:.3}"));
        println!();
        println!(
            "Novelty AUC, {nc} classes ({} swapped class pairs per map): SPNs + MRF {}  TopoNet {}   (paper: {} / {})",
            pairs.len(),
            fmt(am),
            fmt(at),
            fmt(p.as_ref().and_then(|p| p.auc_mrf)),
            fmt(p.as_ref().and_then(|p| p.auc_toponet))
        );
        let iters: Vec<usize> = every.iter().map(|r| r.bp_iterations).collect();
        println!(
            "loopy BP: {} of {} maps converged to 1e-9; iterations median {} max {} (cap {})",
            every.iter().filter(|r| r.bp_converged).count(),
            every.len(),
            median_usize(&iters),
            iters.iter().max().copied().unwrap_or(0),
            bp.max_iterations
        );
        if let (Some(rt), Some(rm)) = (&roc_t, &roc_m) {
            let png = a.out.join(format!("roc-{nc}cls.png"));
            render_map::roc_png(
                &png,
                &format!("NOVELTY {nc} CLASSES"),
                &[
                    ("TOPONET", &rt.points, rt.auc),
                    ("SPNS + MRF", &rm.points, rm.auc),
                ],
            )?;
            eprintln!("wrote {}", png.display());
        }
        summary.push((nc, wins_a, wins_b, split_results.len()));
        json_setups.push(json!({
            "classes": nc,
            "overall": {
                "places": {"local": msj(l), "mrf": msj(m), "toponet": msj(t)},
                "placeholders": {"mrf": msj(pm), "toponet": msj(pt)},
                "novelty_auc": {"mrf": am, "toponet": at},
            },
            "paper": p.as_ref().map(|p| json!({
                "places": {"local": p.local, "mrf": p.mrf, "toponet": p.toponet},
                "placeholders": {"mrf": p.ph_mrf, "toponet": p.ph_toponet},
                "novelty_auc": {"mrf": p.auc_mrf, "toponet": p.auc_toponet},
            })),
            "cells": {"places_toponet_ge_both": wins_a, "placeholders_toponet_gt_mrf": wins_b},
            "swap_pairs": pairs,
            "bp": {"tolerance": bp.tolerance, "max_iterations": bp.max_iterations,
                   "iterations_median": median_usize(&iters), "iterations_max": iters.iter().max()},
            "splits": json_splits,
        }));
    }
    let secs = t0.elapsed().as_secs_f64();
    println!();
    for (nc, wa, wb, n) in &summary {
        println!(
            "{nc} classes: TopoNet >= both baselines in {wa}/{n} cells of Table A, > MRF in {wb}/{n} of Table B"
        );
    }
    println!("total time {secs:.1} s");
    if let Some(p) = &a.json {
        let (m, t) = a.model.configs();
        let doc = json!({
            "setups": json_setups,
            "settings": {"place_model": format!("{m:?}"), "place_training": format!("{t:?}"),
                         "toponet": format!("{cfg:?}"), "bp": format!("{bp:?}")},
            "seconds": secs,
        });
        write_json(p, &doc)?;
        eprintln!("wrote {}", p.display());
    }
    Ok(())
}

fn median_usize(xs: &[usize]) -> usize {
    let mut v = xs.to_vec();
    v.sort_unstable();
    v.get(v.len() / 2).copied().unwrap_or(0)
}

/// Development diagnostics (TOPONET_DIAG=1): how the decomposition posterior
/// and the parts of placeholders relate to their accuracy.
fn diagnose(
    name: &str,
    g: &SemanticGraph,
    inst: &toponet_model::instantiate::Instantiation,
    r: &toponet_model::instantiate::MapInference,
    pred: &[usize],
) {
    let w = &r.log_decomposition_weights;
    let best = (0..w.len())
        .max_by(|&a, &b| w[a].total_cmp(&w[b]))
        .unwrap_or(0);
    let mut sorted: Vec<f64> = w.iter().map(|x| x.exp()).collect();
    sorted.sort_by(|a, b| b.total_cmp(a));
    let mut single = (0, 0);
    let mut multi = (0, 0);
    for &k in inst.decomposition(best) {
        let p = &inst.parts()[k as usize];
        for &n in &p.nodes {
            let node = g.node(n);
            if node.kind != NodeKind::Placeholder {
                continue;
            }
            let Some(c) = node.class else { continue };
            let ok = (pred[n] == c as usize) as usize;
            if p.nodes.len() == 1 {
                single = (single.0 + ok, single.1 + 1);
            } else {
                multi = (multi.0 + ok, multi.1 + 1);
            }
        }
    }
    eprintln!(
        "{name}: top w {:.3} {:.3} {:.3}; placeholders in singletons {}/{} right, in larger parts {}/{} right",
        sorted.first().unwrap_or(&0.0),
        sorted.get(1).unwrap_or(&0.0),
        sorted.get(2).unwrap_or(&0.0),
        single.0,
        single.1,
        multi.0,
        multi.1
    );
}
