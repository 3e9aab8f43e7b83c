//! `toponet eval`: the paper's evaluation of TopoNet against local SPNs and
//! SPNs + MRF, leave one floor out: place classification (Table A),
//! placeholder classification (Table B) and novelty detection (AUC), with
//! pictures like the paper's Fig. 6 and Fig. 7.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, bail};
use clap::Args;
use rayon::prelude::*;
use serde_json::json;
use sha2::{Digest, Sha256};
use toponet_mapping::{ClassSetup, Dataset, RoomOutlines, Sequence};
use toponet_model::decompose;
use toponet_model::graph::{Adjacency, NodeKind, SemanticGraph};
use toponet_model::instantiate::{InferenceRequest, Pooling};
use toponet_model::metrics::{Confusion, MeanStd, accuracy, argmax};
use toponet_model::mrf::{BpConfig, CooccurrenceMrf};
use toponet_model::novelty::{
    Roc, paper_swap_count, per_node_score, roc, structure_score, swap_pairs,
};
use toponet_model::template::Template;
use toponet_model::template_spn::TemplateTrainConfig;
use toponet_model::topo::{TopoNet, TopoNetConfig};
use toponet_spn::learn::EmConfig;

use crate::check;
use crate::place_cmd::{
    CacheArgs, Cached, DataArgs, PlaceModelArgs, ViewRingArgs, cached_place_model, classes_list,
    print_confusion, splits_list, training_set, with_coarse_expert, write_json,
};
use crate::places::{Protocol, SequencePlaces, Split};
use crate::render;
use crate::render_map::{self, DrawNode};
use crate::spots::{self, PlaceAnswer};
use crate::values::PlaceValues;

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
    /// Decompositions of each test map (and of the calibration's held-out
    /// maps). Training does not read it, so a cached TopoNet serves any value.
    /// Measured in `toponet eval` (mean over TopoNet seeds 0, 1, 2; 6 / 10
    /// classes): TopoNet places 97.36% / 78.61% with 40, 97.52% / 78.46% with
    /// 80, 97.41% / 78.34% with 160, within the seed noise.
    #[arg(long, default_value_t = decompose::DEFAULT_DECOMPOSITIONS,
          value_parser = check::at_least_one, allow_negative_numbers = true)]
    pub decompositions: usize,
    /// Decompositions of each training map. The paper used 10; every one
    /// adds parts to learn from, and on COLD (with the place model of the
    /// time, one DGSM) 10 -> 40 raised the calibrated TopoNet from 93.53% to
    /// 94.99% (6 classes) and its placeholders from 91.27% to 94.71%, while
    /// 40 -> 80 added 0.1-0.3 points for twice the training time. With
    /// every present default, the calibration's held-out objective (6 / 10
    /// classes) is 95.49% / 67.47% at 40 and 95.34% / 67.48% at 80.
    #[arg(long, default_value_t = 40, value_parser = check::at_least_one,
          allow_negative_numbers = true)]
    pub train_decompositions: usize,
    /// Sums per region of the SPNs of the stars and of the long paths (four,
    /// five). The calibration's held-out objective (6 / 10 classes, every
    /// other default): 95.30% / 67.24% at 8, 95.49% / 67.47% at 12, 95.44% /
    /// 67.31% at 16, 95.40% / 67.10% at 24.
    #[arg(long, default_value_t = toponet_model::topo::STAR_MIXTURES,
          value_parser = check::at_least_one, allow_negative_numbers = true)]
    pub star_mixtures: usize,
    /// EM rounds of the template SPNs. Measured on the calibration's
    /// held-out floors (training floors only; mean of place and placeholder
    /// accuracy over the splits and TopoNet seeds 0, 1, 2; 6 / 10 classes):
    /// 94.82% / 66.95% at 40, 95.40% / 67.28% at 100, 95.50% / 67.32% at
    /// 200, 95.55% / 67.24% at 1000 (see ARCHITECTURE.md).
    #[arg(long, default_value_t = toponet_model::template_spn::EM_ROUNDS,
          value_parser = check::at_least_one, allow_negative_numbers = true)]
    pub em_iterations: usize,
    /// Dirichlet smoothing of the EM counts: a pseudo-count added to every
    /// weight of a sum that some training part reached. Small, so the
    /// templates keep the class combinations they never saw unlikely.
    /// Measured (`toponet eval --em-iterations 40`, TopoNet seed 0; 6 / 10
    /// classes): TopoNet places 97.36% / 77.99% with a prior of 0.5, 97.55%
    /// / 78.76% with 0.1, 97.55% / 78.33% with 0.05, 97.45% / 78.85% with
    /// 0.01, 97.51% / 78.81% with 0.001, 95.27% / 74.09% with 40; the
    /// default is chosen by the held-out floors of the calibration, never
    /// the test floor (see ARCHITECTURE.md).
    #[arg(long, default_value_t = toponet_model::template_spn::EM_PRIOR,
          value_parser = check::non_negative, allow_negative_numbers = true)]
    pub em_prior: f64,
    /// Templates, comma-separated, matched largest first and stars before paths
    /// of one size (singletons always added): singleton, pair, three, four
    /// (a path of four), five (a path of five), star3, star4.
    #[arg(long, default_value = "star4,star3,three,pair",
          value_parser = check::comma_list(clap::builder::StringValueParser::new(), "templates"))]
    pub templates: check::List<String>,
    /// Multiplies every place value log P(x | y) of a test map (a tempering of
    /// the discriminatively trained place model's evidence; 1 = as trained).
    /// Models are always trained on the values as the place model gives them.
    /// `toponet eval` chooses it per method on held-out floors unless
    /// --calibration-folds is 0 (`demo`, `models` and `load` with
    /// --calibrate; `bench` times the model as trained).
    #[arg(long, default_value_t = 1.0, value_parser = check::positive,
          allow_negative_numbers = true)]
    pub place_value_scale: f64,
    /// Mixes the node marginals over decompositions by P(x | d)^T: 1 is the
    /// exact posterior of the mixture, 0 averages the decompositions equally
    /// (calibrated like --place-value-scale).
    #[arg(long, default_value_t = 1.0, value_name = "T", value_parser = check::non_negative,
          allow_negative_numbers = true)]
    pub decomposition_temperature: f64,
    /// How a node's marginals in the decompositions are combined, under the
    /// weights P(x | d)^T: linear (their mixture, the exact marginal when T
    /// is 1) or log-linear (their weighted geometric mean, so the contexts of
    /// all the node's parts bear on it). Calibrated like
    /// --place-value-scale.
    #[arg(long, default_value_t = Pooling::Linear, value_name = "POOLING")]
    pub decomposition_pooling: Pooling,
    /// Rounds of context propagation between the parts with log-linear
    /// pooling: 1 is the pooling itself (a node hears the nodes of its
    /// parts); each further round evaluates every part once more on what
    /// the rest of the map says about its nodes, so evidence travels one
    /// part further (calibrated like --place-value-scale, `toponet eval`
    /// over --rounds-grid).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=32), value_name = "N",
          allow_negative_numbers = true)]
    pub context_rounds: u16,
    /// Damping of the context messages between rounds: each round keeps this
    /// share of the previous round's message (in log space), against the
    /// oscillations of loopy message passing. The calibration's held-out
    /// objective (6 / 10 classes, every other default): 95.49% / 67.41% at
    /// 0.3, 95.49% / 67.47% at 0.5, 95.44% / 67.40% at 0.7.
    #[arg(long, default_value_t = 0.5, value_name = "D", value_parser = damping,
          allow_negative_numbers = true)]
    pub context_damping: f64,
    /// Seed of template structures, weights, decompositions, swaps and BP
    /// schedules (in `demo` and `load`, the aggregator's decompositions too).
    #[arg(
        long = "toponet-seed",
        id = "toponet_seed",
        default_value_t = 0,
        value_name = "SEED"
    )]
    pub seed: u64,
}

/// A context damping in [0, 1) (`--context-damping`).
fn damping(s: &str) -> Result<f64, String> {
    let d: f64 = s.parse().map_err(|e| format!("{e}"))?;
    if (0.0..1.0).contains(&d) {
        Ok(d)
    } else {
        Err(format!(
            "{d} is outside [0, 1): a message keeps a share of the last one below all of it"
        ))
    }
}

impl TopoNetArgs {
    pub fn config(&self) -> anyhow::Result<TopoNetConfig> {
        // Commas separate them; spaces are taken as well, as a shell user
        // who quotes "star4 star3" means the same.
        let templates = self
            .templates
            .iter()
            .flat_map(|t| t.split_whitespace())
            .map(|t| {
                Template::from_name(t).with_context(|| {
                    let known: Vec<&str> = Template::ALL.iter().map(|t| t.name()).collect();
                    format!(
                        "--templates: unknown template '{t}' (known: {})",
                        known.join(", ")
                    )
                })
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        if templates.is_empty() {
            let known: Vec<&str> = Template::ALL.iter().map(|t| t.name()).collect();
            bail!("--templates: none given (known: {})", known.join(", "));
        }
        Ok(TopoNetConfig {
            templates,
            train_decompositions: self.train_decompositions,
            decompositions: self.decompositions,
            star_mixtures: self.star_mixtures,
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
    pub ring: ViewRingArgs,
    #[command(flatten)]
    pub toponet: TopoNetArgs,
    #[command(flatten)]
    pub cache: CacheArgs,
    /// Class setups to evaluate (comma-separated).
    #[arg(long, default_value = "6,10", value_parser = classes_list())]
    pub classes: check::List<usize>,
    /// Leave-one-floor-out splits TRAIN-TEST (comma-separated).
    #[arg(long, default_value = "456-7,457-6,467-5,567-4", value_parser = splits_list())]
    pub splits: check::List<String>,
    /// Also write every figure as JSON (accuracies as fractions).
    #[arg(long, value_name = "PATH")]
    pub json: Option<PathBuf>,
    /// Directory for pictures (semantic maps, ROC curves, TopoNet confusion matrices, and per floor
    /// where each method's wrong place answers are, `spots-{classes}cls-floor{F}.png`).
    #[arg(long, value_name = "DIR", default_value = "out/eval")]
    pub out: PathBuf,
    /// Also write every test map's answers node by node, one JSON file per
    /// setup and sequence (DIR/{classes}cls-{sequence}.json): each node's
    /// id, kind, true class and room, its place values (log P(x | y) as the
    /// place model gives them, before any scale) and the MRF's and
    /// TopoNet's marginals, with the split and its calibrated knobs.
    #[arg(long, value_name = "DIR")]
    pub nodes: Option<PathBuf>,
    #[command(flatten)]
    pub calibration: CalibrationArgs,
}

/// Held-out calibration of the test-time knobs (place-value scale per
/// method, decomposition temperature), chosen on the training floors only.
#[derive(Args, Clone, Debug)]
pub struct CalibrationArgs {
    /// Inner folds per split: each holds out one training floor (the last
    /// ones of the split's list first), trains the place model, TopoNet and
    /// MRF on the other training floors, and scores every grid point on the
    /// held-out floor; the scores add up over the folds. 0 turns calibration
    /// off and uses --place-value-scale, --decomposition-temperature,
    /// --decomposition-pooling and --context-rounds as given. Measured over
    /// the four splits on the same models, before the coarse expert, the
    /// EM prior 0.01 and 200 EM rounds, with --calibration-smoothing 0 (6 /
    /// 10 classes): 1 fold gives TopoNet places 97.29% / 77.42%,
    /// placeholders 96.68% / 72.73%, Table A 4/8, Table B 5/8 (Table A: the
    /// split-setup cells where TopoNet is at least as good as both
    /// baselines on places; Table B: where it beats the MRF on
    /// placeholders); 2 folds (the default) 97.42% / 77.37%, 96.80% /
    /// 72.92%, Table A 6/8, Table B 5/8, for two more place models per
    /// split to train.
    #[arg(long, default_value_t = CALIBRATION_FOLDS, value_name = "N")]
    pub calibration_folds: usize,
    /// Place-value scales tried by the calibration (each method gets its own),
    /// comma-separated: `--scale-grid 0.1,0.2,0.5`.
    #[arg(long, default_value = "0.05,0.1,0.15,0.2,0.3,0.5,0.75,1",
          value_parser = check::comma_list(check::positive, "scales"), allow_negative_numbers = true)]
    pub scale_grid: check::List<f64>,
    /// Decomposition temperatures tried by the calibration (TopoNet only),
    /// comma-separated.
    #[arg(long, default_value = "0,0.1,0.3,1",
          value_parser = check::comma_list(check::non_negative, "temperatures"),
          allow_negative_numbers = true)]
    pub temperature_grid: check::List<f64>,
    /// Poolings of the decompositions' marginals tried by the calibration
    /// (TopoNet only; see --decomposition-pooling), comma-separated.
    #[arg(long, default_value = "linear,log-linear",
          value_parser = check::comma_list(str::parse::<Pooling>, "poolings"))]
    pub pooling_grid: check::List<Pooling>,
    /// Rounds of context propagation tried with log-linear pooling (see
    /// --context-rounds), comma-separated. Measured over the four splits on the same models
    /// with one calibration fold, before the coarse expert, the EM prior
    /// 0.01 and 200 EM rounds, with --calibration-smoothing 0 (6 / 10
    /// classes): 1 alone gives places 96.95% / 76.99% and placeholders
    /// 96.28% / 70.98%, the default grid 97.29% / 77.42% and 96.68% /
    /// 72.73%. With two folds the default grid gives 97.42% / 77.37% and
    /// 96.80% / 72.92%; adding 32 rounds, chosen in two cells, gives 97.42%
    /// / 77.33% and the same placeholders, so the messages have settled by
    /// 16.
    #[arg(long, default_value = "1,2,4,8,16",
          value_parser = check::comma_list(clap::value_parser!(u16).range(1..), "round counts"),
          allow_negative_numbers = true)]
    pub rounds_grid: check::List<u16>,
    /// How far the calibration looks around each grid point: a point's
    /// score is the mean of the scores of the points at most this many grid
    /// steps away in scale and in round count (same temperature and
    /// pooling), so the choice falls on a broad optimum rather than on a
    /// lucky spike of two held-out floors (0: each point's own score).
    /// Measured over TopoNet seeds 0, 1 and 2 on the same place models,
    /// before the coarse expert, the EM prior 0.01 and 200 EM rounds (6 /
    /// 10 classes): 0 gives TopoNet places 97.21% / 76.99% in the mean
    /// (range 97.02-97.42% / 75.80-77.81%) and placeholders 96.71% /
    /// 70.54%; 1 (the default) 97.23% / 77.40% (range 97.14-97.36% /
    /// 77.26-77.48%) and 96.65% / 72.30%. With every present default, on
    /// the training floors alone (the calibration crossed between its folds,
    /// which `toponet eval` prints; mean over TopoNet seeds 0, 1, 2): 0 gives
    /// 94.45% / 66.64%, 1 94.60% / 66.24%, 2 94.22% / 65.34%.
    #[arg(long, default_value_t = CALIBRATION_SMOOTHING, value_name = "STEPS")]
    pub calibration_smoothing: usize,
}

/// Inner folds of the calibration by default.
pub const CALIBRATION_FOLDS: usize = 2;

/// Grid steps the calibration averages over by default.
pub const CALIBRATION_SMOOTHING: usize = 1;

/// The calibration's default grids.
pub const SCALE_GRID: [f64; 8] = [0.05, 0.1, 0.15, 0.2, 0.3, 0.5, 0.75, 1.0];
pub const TEMPERATURE_GRID: [f64; 4] = [0.0, 0.1, 0.3, 1.0];
pub const ROUNDS_GRID: [u16; 5] = [1, 2, 4, 8, 16];

impl CalibrationArgs {
    /// `folds` inner folds over the default grids.
    pub fn with_folds(folds: usize) -> Self {
        CalibrationArgs {
            calibration_folds: folds,
            scale_grid: SCALE_GRID.to_vec(),
            temperature_grid: TEMPERATURE_GRID.to_vec(),
            pooling_grid: Pooling::ALL.to_vec(),
            rounds_grid: ROUNDS_GRID.to_vec(),
            calibration_smoothing: CALIBRATION_SMOOTHING,
        }
    }
}

/// Stable 64-bit hash of a name (FNV-1a), for per-sequence seeds.
pub fn name_seed(name: &str) -> u64 {
    toponet_spn::io::fnv1a(name.as_bytes())
}

/// The semantic graph of `seq` with place values from `model`, as the model
/// gives them (scale with [`SemanticGraph::scaled`]), each the mean over
/// the grids its place is seen from ([`SequencePlaces::seen`]).
pub fn semantic_graph(
    seq: &Sequence,
    sp: &SequencePlaces,
    values: &PlaceValues<'_>,
    setup: ClassSetup,
) -> anyhow::Result<SemanticGraph> {
    let ll = values.of_views(&sp.seen())?;
    let mut lv: Vec<Option<Vec<f64>>> = vec![None; seq.topo.len()];
    for (n, ((idx, node), v)) in seq.topo.places().zip(ll).enumerate() {
        if sp.node_ids.get(n) != Some(&node.id) {
            bail!("{}: places out of order", seq.name);
        }
        lv[idx] = Some(v);
    }
    Ok(SemanticGraph::from_topo(&seq.topo, setup, &lv)?)
}

/// [`semantic_graph`] of the sequence whose places `sp` holds.
pub fn sequence_graph(
    data: &Dataset,
    sp: &SequencePlaces,
    values: &PlaceValues<'_>,
    setup: ClassSetup,
) -> anyhow::Result<SemanticGraph> {
    let seq = data
        .sequence(&sp.name)
        .with_context(|| format!("no sequence {}", sp.name))?;
    semantic_graph(seq, sp, values, setup)
}

/// The semantic graphs of every sequence of `all` on `floors` (the training
/// maps of a split), in the order of `all`.
pub fn floor_graphs(
    data: &Dataset,
    all: &BTreeMap<String, SequencePlaces>,
    floors: &[u8],
    values: &PlaceValues<'_>,
    setup: ClassSetup,
) -> anyhow::Result<Vec<SemanticGraph>> {
    all.values()
        .filter(|s| floors.contains(&s.floor))
        .map(|sp| sequence_graph(data, sp, values, setup))
        .collect()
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

/// The cache key of the TopoNet trained on these maps with these settings.
///
/// Only what training reads enters it: the number of decompositions of a
/// test map (`cfg.decompositions`) is hashed as the default whatever it is,
/// so `--decompositions 80` evaluates the model cached by a default run
/// instead of training an identical one again, and the keys of models
/// cached before this rule stay valid.
fn toponet_key(graphs: &[SemanticGraph], cfg: &TopoNetConfig) -> String {
    let trained = TopoNetConfig {
        decompositions: decompose::DEFAULT_DECOMPOSITIONS,
        ..cfg.clone()
    };
    let mut h = Sha256::new();
    h.update(b"toponet-v1");
    // Version 1 of the decompositions predates this line: leaving it out
    // keeps the models trained then.
    if decompose::ALGORITHM_VERSION != 1 {
        h.update(format!("decompositions-v{}", decompose::ALGORITHM_VERSION).as_bytes());
    }
    h.update(format!("{trained:?}").as_bytes());
    let structures: Vec<_> = trained
        .template_set()
        .iter()
        .map(|&t| trained.structure(t))
        .collect();
    h.update(format!("{structures:?}").as_bytes());
    for g in graphs {
        graph_hash(&mut h, g);
    }
    crate::place_cmd::key_of(h)
}

/// Loads the cached TopoNet for these training maps and settings, or trains and caches it.
pub fn cached_toponet(
    graphs: &[SemanticGraph],
    cfg: &TopoNetConfig,
    cache: &CacheArgs,
) -> anyhow::Result<Cached<TopoNet>> {
    let key = toponet_key(graphs, cfg);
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
    // Training skips a template no training map has a part of; say so,
    // since its workers and its share of the decompositions go with it.
    let missing: Vec<&str> = cfg
        .templates
        .iter()
        .filter(|t| !m.templates().contains(t))
        .map(|t| t.name())
        .collect();
    if !missing.is_empty() {
        eprintln!(
            "warning: no training map has a part of template(s) {}: the TopoNet is trained without them",
            missing.join(", ")
        );
    }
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
    accuracy(pred, &truth_of(g, kind))
}

/// The known classes of the nodes of `kind` (`None` elsewhere).
fn truth_of(g: &SemanticGraph, kind: NodeKind) -> Vec<Option<usize>> {
    g.nodes()
        .iter()
        .map(|n| n.class.filter(|_| n.kind == kind).map(|c| c as usize))
        .collect()
}

/// Confusion matrices (truth by prediction) of one map or many: places
/// by each method, placeholders by the two that answer them.
#[derive(Clone, Debug)]
struct Confusions {
    local: Confusion,
    mrf: Confusion,
    toponet: Confusion,
    ph_mrf: Confusion,
    ph_toponet: Confusion,
}

impl Confusions {
    fn new(classes: usize) -> Self {
        let e = Confusion::new(classes);
        Confusions {
            local: e.clone(),
            mrf: e.clone(),
            toponet: e.clone(),
            ph_mrf: e.clone(),
            ph_toponet: e,
        }
    }

    fn of(g: &SemanticGraph, local: &[usize], mrf: &[usize], toponet: &[usize]) -> Self {
        let mut c = Confusions::new(g.num_classes());
        let (places, placeholders) = (
            truth_of(g, NodeKind::Place),
            truth_of(g, NodeKind::Placeholder),
        );
        c.local.add(local, &places);
        c.mrf.add(mrf, &places);
        c.toponet.add(toponet, &places);
        c.ph_mrf.add(mrf, &placeholders);
        c.ph_toponet.add(toponet, &placeholders);
        c
    }

    fn merge(&mut self, o: &Confusions) {
        self.local.merge(&o.local);
        self.mrf.merge(&o.mrf);
        self.toponet.merge(&o.toponet);
        self.ph_mrf.merge(&o.ph_mrf);
        self.ph_toponet.merge(&o.ph_toponet);
    }

    fn json(&self, labels: &[&str]) -> serde_json::Value {
        json!({
            "labels": labels,
            "places": {"local": self.local.counts, "mrf": self.mrf.counts, "toponet": self.toponet.counts},
            "placeholders": {"mrf": self.ph_mrf.counts, "toponet": self.ph_toponet.counts},
        })
    }
}

/// The local model's answer: the argmax of each node's place values.
fn local_argmax(g: &SemanticGraph) -> Vec<usize> {
    (0..g.len()).map(|i| argmax(g.log_values(i))).collect()
}

/// Every node of one test map with its truth and each method's answer
/// (`--nodes`): `mrf` and `toponet` hold `[node * C + c]` marginals.
fn node_answers(
    g: &SemanticGraph,
    room_of: &BTreeMap<i64, &str>,
    setup: ClassSetup,
    mrf: &[f64],
    toponet: &[f64],
) -> Vec<serde_json::Value> {
    let nc = g.num_classes();
    let row = |m: &[f64], i: usize| m.get(i * nc..(i + 1) * nc).map(<[f64]>::to_vec);
    g.nodes()
        .iter()
        .enumerate()
        .map(|(i, n)| {
            json!({"id": n.id,
                   "placeholder": n.kind == NodeKind::Placeholder,
                   "truth": n.class.and_then(|c| setup.classes().get(c as usize)),
                   "room": room_of.get(&n.id),
                   "place_values": n.log_values,
                   "mrf": row(mrf, i),
                   "toponet": row(toponet, i)})
        })
        .collect()
}

/// Every labelled place of a test map with its position, room and the
/// answers of local SPNs, MRF and TopoNet (in [`spots::METHODS`] order).
fn place_answers(
    g: &SemanticGraph,
    seq: &Sequence,
    room_of: &BTreeMap<i64, &str>,
    outlines: &RoomOutlines,
    answers: [&[usize]; 3],
) -> Vec<PlaceAnswer> {
    g.nodes()
        .iter()
        .enumerate()
        .filter(|(_, n)| n.kind == NodeKind::Place)
        .filter_map(|(i, n)| {
            let truth = n.class? as usize;
            let t = seq.topo.node(seq.topo.index_of(n.id)?)?;
            let room = room_of.get(&n.id).copied();
            Some(PlaceAnswer {
                floor: seq.floor,
                room: room.map(str::to_string),
                x: t.x,
                y: t.y,
                outline_m: room
                    .and_then(|r| outlines.get(r))
                    .map(|r| r.distance_to_outline(t.x, t.y)),
                truth,
                answers: answers.map(|a| a[i]),
            })
        })
        .collect()
}

/// The room id of every node of a sequence that `rooms.dat` lists.
fn rooms_of(seq: &Sequence) -> BTreeMap<i64, &str> {
    seq.topo
        .nodes()
        .iter()
        .filter_map(|n| n.room_id.as_deref().map(|r| (n.id, r)))
        .collect()
}

/// Two bounds on what reasoning over rooms could make of one map's place
/// values, which only the true rooms give (`rooms.dat`; no method here
/// reads them): the place accuracy when every room's places take the
/// class of the product of their place values (the sum of their log
/// values), and when they take TopoNet's most frequent answer among them
/// (ties to the lower class). `room_of` maps node ids to room ids; a place
/// with none is its own room.
fn room_bounds(
    g: &SemanticGraph,
    room_of: &BTreeMap<i64, &str>,
    toponet: &[usize],
) -> (Option<f64>, Option<f64>) {
    let nc = g.num_classes();
    // Per room (its id, or the node's id where it has none): the summed
    // log values and TopoNet's answer counts.
    type Room = (Vec<f64>, Vec<f64>);
    let mut rooms: BTreeMap<(Option<&str>, i64), Room> = BTreeMap::new();
    let key = |i: usize| {
        let id = g.nodes()[i].id;
        room_of.get(&id).map_or((None, id), |&r| (Some(r), 0))
    };
    let places: Vec<usize> = (0..g.len())
        .filter(|&i| g.nodes()[i].kind == NodeKind::Place)
        .collect();
    for &i in &places {
        let (sum, votes) = rooms
            .entry(key(i))
            .or_insert_with(|| (vec![0.0; nc], vec![0.0; nc]));
        sum.iter_mut()
            .zip(g.log_values(i))
            .for_each(|(s, v)| *s += v);
        votes[toponet[i]] += 1.0;
    }
    let mut product = vec![0; g.len()];
    let mut majority = vec![0; g.len()];
    for &i in &places {
        let (sum, votes) = &rooms[&key(i)];
        product[i] = argmax(sum);
        majority[i] = argmax(votes);
    }
    (
        node_accuracy(g, &product, NodeKind::Place),
        node_accuracy(g, &majority, NodeKind::Place),
    )
}

/// Everything measured on one test sequence.
struct SeqResult {
    name: String,
    local: Option<f64>,
    mrf: Option<f64>,
    toponet: Option<f64>,
    ph_mrf: Option<f64>,
    ph_toponet: Option<f64>,
    /// The MRF as DESIGN.md section 5 gives it: unary = the place values
    /// unscaled, nothing calibrated (see [`AS_SPECIFIED_NOTE`]).
    mrf_spec: Option<f64>,
    ph_mrf_spec: Option<f64>,
    bp_iterations: usize,
    bp_converged: bool,
    /// Novelty scores of both methods.
    nov: NoveltyScores,
    toponet_pred: Vec<usize>,
    confusion: Confusions,
    /// [`room_bounds`]: place values multiplied over each true room, and
    /// TopoNet's majority in it.
    rooms_known: (Option<f64>, Option<f64>),
    /// Every labelled place with the three methods' answers, for
    /// [`spots`].
    answers: Vec<PlaceAnswer>,
}

/// One method's novelty scores of a test map: the original map, then its
/// class-swapped copies; structure scores (the AUC reported) and raw
/// per-node log-likelihoods (reported beside them).
#[derive(Default)]
struct MethodScores {
    structure: (f64, Vec<f64>),
    raw: (f64, Vec<f64>),
    pushed: usize,
}

impl MethodScores {
    /// Adds the scores of the next map (the original first) whose model gave
    /// `log_likelihood`.
    fn push(&mut self, log_likelihood: f64, g: &SemanticGraph, observed: usize) {
        let s = structure_score(log_likelihood, g);
        let r = per_node_score(log_likelihood, observed);
        if self.pushed == 0 {
            self.structure.0 = s;
            self.raw.0 = r;
        } else {
            self.structure.1.push(s);
            self.raw.1.push(r);
        }
        self.pushed += 1;
    }
}

#[derive(Default)]
struct NoveltyScores {
    toponet: MethodScores,
    mrf: MethodScores,
}

/// A split's name, training floors, test floor, calibration and results.
type SplitResult = (String, Vec<u8>, u8, Calibration, Vec<SeqResult>);

/// The test-time knobs of one split.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Calibration {
    pub toponet_scale: f64,
    pub temperature: f64,
    pub pooling: Pooling,
    /// Rounds of context propagation (log-linear pooling only; 1 otherwise).
    pub rounds: usize,
    pub mrf_scale: f64,
    /// Held-out objective reached (mean of place and placeholder accuracy),
    /// `NaN` when not calibrated.
    toponet_objective: f64,
    mrf_objective: f64,
    /// TopoNet's knobs chosen on each calibration fold alone and scored on
    /// another fold's held-out floor, the mean over the ordered pairs of
    /// folds: how well a choice made on one training floor carries to
    /// another. Unlike `toponet_objective` it does not favour settings that
    /// pick the grid's largest raw score, so it can judge the calibration's
    /// own settings (`NaN` with fewer than two folds).
    toponet_crossed: f64,
}

impl Calibration {
    pub fn fixed(t: &TopoNetArgs) -> Self {
        Calibration {
            toponet_scale: t.place_value_scale,
            temperature: t.decomposition_temperature,
            pooling: t.decomposition_pooling,
            rounds: usize::from(t.context_rounds),
            mrf_scale: t.place_value_scale,
            toponet_objective: f64::NAN,
            mrf_objective: f64::NAN,
            toponet_crossed: f64::NAN,
        }
    }

    fn json(&self) -> serde_json::Value {
        let f = |x: f64| x.is_finite().then_some(x);
        json!({"toponet": {"place_value_scale": self.toponet_scale,
                           "decomposition_temperature": self.temperature,
                           "decomposition_pooling": self.pooling.name(),
                           "context_rounds": self.rounds,
                           "held_out_objective": f(self.toponet_objective),
                           "crossed_objective": f(self.toponet_crossed)},
               "mrf": {"place_value_scale": self.mrf_scale,
                       "held_out_objective": f(self.mrf_objective)}})
    }
}

/// The calibration objective of one map: the mean of its place and
/// placeholder accuracies (whichever exist).
fn objective(g: &SemanticGraph, pred: &[usize]) -> Option<f64> {
    let v: Vec<f64> = [NodeKind::Place, NodeKind::Placeholder]
        .into_iter()
        .filter_map(|k| node_accuracy(g, pred, k))
        .collect();
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// What [`calibrate`] trains its inner-fold models with.
pub(crate) struct CalibrationInputs<'a> {
    pub model: &'a PlaceModelArgs,
    pub cache: &'a CacheArgs,
    pub calibration: &'a CalibrationArgs,
    /// The TopoNet seed (decompositions of the held-out maps).
    pub seed: u64,
    /// Damping of context propagation (--context-damping).
    pub damping: f64,
    /// Recorded online replays of the held-out floors (`--calibrate-on`):
    /// when given, each fold's held-out maps are those online graphs with
    /// their published place values instead of the floor's COLD maps with
    /// values from the floor map ([`crate::recorded`]).
    pub recorded: Option<&'a std::path::Path>,
}

/// Chooses the place-value scale of each method and the decomposition
/// temperature on held-out training floors: for each inner fold, trains a
/// place model, TopoNet and MRF on the other training floors (cached like
/// the outer models) and scores every grid point on the held-out floor's
/// maps by [`objective`], averaged over maps and folds. A point is chosen
/// by the mean score of its neighbours within `--calibration-smoothing`
/// grid steps, and reports its own score. Ties go to the larger scale and
/// temperature (closer to the models as trained). `train` is a split's
/// training floors as [`calibration_floors`] checked them.
pub(crate) fn calibrate(
    data: &Dataset,
    all: &BTreeMap<String, SequencePlaces>,
    setup: ClassSetup,
    train: &[u8],
    a: &CalibrationInputs<'_>,
    cfg: &TopoNetConfig,
    bp: &BpConfig,
) -> anyhow::Result<Calibration> {
    let c = a.calibration;
    let nc = setup.num_classes();
    let bad = |x: &f64| !(x.is_finite() && *x > 0.0);
    if c.scale_grid.is_empty() || c.scale_grid.iter().any(bad) {
        bail!("--scale-grid needs finite scales > 0");
    }
    if c.temperature_grid.is_empty()
        || c.temperature_grid
            .iter()
            .any(|t| !(t.is_finite() && *t >= 0.0))
    {
        bail!("--temperature-grid needs finite temperatures >= 0");
    }
    if c.pooling_grid.is_empty() {
        bail!("--pooling-grid needs at least one pooling");
    }
    if c.rounds_grid.is_empty() || c.rounds_grid.contains(&0) {
        bail!("--rounds-grid needs round counts >= 1");
    }
    if !(0.0..1.0).contains(&a.damping) {
        bail!("--context-damping must be in [0, 1)");
    }
    let ns = c.scale_grid.len();
    // The TopoNet grid: every scale, temperature and pooling, and with
    // log-linear pooling every round count (linear pooling has one round).
    // Each point holds its scale as an index into the scale grid, and
    // `steps_of` its place in the grids for the smoothing: the ranks of its
    // scale and round count (the grids may come in any order).
    let scale_rank = ranks(&c.scale_grid);
    let rounds: Vec<f64> = c.rounds_grid.iter().map(|&r| f64::from(r)).collect();
    let rounds_rank = ranks(&rounds);
    let mut points: Vec<(usize, f64, Pooling, usize)> = Vec::new();
    let mut steps_of: Vec<(usize, usize)> = Vec::new();
    for (s, &sr) in scale_rank.iter().enumerate() {
        for &t in &c.temperature_grid {
            for &p in &c.pooling_grid {
                match p {
                    Pooling::Linear => {
                        points.push((s, t, p, 1));
                        steps_of.push((sr, 0));
                    }
                    Pooling::LogLinear => {
                        for (ri, &r) in c.rounds_grid.iter().enumerate() {
                            points.push((s, t, p, usize::from(r)));
                            steps_of.push((sr, rounds_rank[ri]));
                        }
                    }
                }
            }
        }
    }
    let mut sum_m = vec![0.0; ns];
    let mut maps = 0usize;
    // Per fold: TopoNet's summed scores of every grid point, and its maps.
    let mut per_fold: Vec<(Vec<f64>, usize)> = Vec::new();
    // Each fold: the held-out floor and the floors it trains on.
    let folds = calibration_folds(train, c.calibration_folds);
    // A recording is checked before minutes of training.
    if let Some(dir) = a.recorded {
        for (held, inner) in &folds {
            crate::recorded::check_fold(dir, *held, inner, nc)?;
        }
    }
    for (held, inner) in folds {
        let name = fold_split(&inner, held);
        // With a recording, its directory and the held-out floor's rooms.
        let recorded = a
            .recorded
            .map(|dir| data.rooms(held).map(|rooms| (dir, rooms)))
            .transpose()?;
        let (grids, labels) = training_set(all, &inner, setup);
        if grids.is_empty() {
            bail!("calibration fold {name}: no labelled training places");
        }
        let what = format!("{nc}cls calibration {name} place");
        let place = cached_place_model(setup, a.model, a.cache, &grids, &labels, &what)?;
        let place = with_coarse_expert(place, all, &inner, a.model, a.cache, &what)?;
        let place = place.values(a.cache);
        let train_graphs = floor_graphs(data, all, &inner, &place, setup)?;
        let toponet = cached_toponet(&train_graphs, cfg, a.cache)?.model;
        let mrf = CooccurrenceMrf::train(&train_graphs)?;
        drop(train_graphs);
        let held_out: Vec<&SequencePlaces> = all.values().filter(|s| s.floor == held).collect();
        let scores: Vec<(Vec<f64>, Vec<f64>)> = held_out
            .par_iter()
            .map(|sp| -> anyhow::Result<_> {
                let g = match &recorded {
                    Some((dir, rooms)) => {
                        crate::recorded::recorded_graph(dir, held, &sp.name, setup, rooms)?
                    }
                    None => sequence_graph(data, sp, &place, setup)?,
                };
                let seed = a.seed ^ name_seed(&sp.name);
                let inst = toponet.instantiate(&g, cfg.decompositions, seed)?;
                let ask = InferenceRequest::MARGINALS;
                let scaled: Vec<SemanticGraph> = c
                    .scale_grid
                    .iter()
                    .map(|&s| g.scaled(s))
                    .collect::<Result<_, _>>()?;
                let mut m_scores = Vec::with_capacity(ns);
                for gs in &scaled {
                    let b = mrf.infer(gs, &BpConfig { seed, ..*bp })?;
                    m_scores.push(objective(gs, &b.argmax(nc)).unwrap_or(0.0));
                }
                // The points of one (scale, temperature, pooling) differ in
                // their round counts alone: one propagation run answers them.
                let mut t_scores = Vec::with_capacity(points.len());
                for group in points.chunk_by(|x, y| (x.0, x.1, x.2) == (y.0, y.1, y.2)) {
                    let (si, temp, pooling, _) = group[0];
                    let gs = &scaled[si];
                    let answers = match pooling {
                        Pooling::Linear => {
                            vec![toponet.infer_pooled(gs, &inst, ask, temp, pooling)?; group.len()]
                        }
                        Pooling::LogLinear => {
                            let rounds: Vec<usize> = group.iter().map(|p| p.3).collect();
                            toponet.propagated_at(gs, &inst, ask, temp, a.damping, &rounds)?
                        }
                    };
                    t_scores.extend(
                        answers
                            .iter()
                            .map(|r| objective(gs, &r.argmax()).unwrap_or(0.0)),
                    );
                }
                Ok((t_scores, m_scores))
            })
            .collect::<anyhow::Result<_>>()?;
        let mut fold_t = vec![0.0; points.len()];
        for (t, m) in &scores {
            fold_t.iter_mut().zip(t).for_each(|(s, x)| *s += x);
            sum_m.iter_mut().zip(m).for_each(|(s, x)| *s += x);
        }
        per_fold.push((fold_t, scores.len()));
        maps += scores.len();
    }
    if maps == 0 {
        bail!("calibration: no held-out maps");
    }
    // TopoNet's scores summed over every fold.
    let mut sum_t = vec![0.0; points.len()];
    for (fold_t, _) in &per_fold {
        sum_t.iter_mut().zip(fold_t).for_each(|(s, x)| *s += x);
    }
    // A point is chosen by the mean score of its neighbourhood in scale and
    // round count, at its own temperature and pooling.
    let steps = c.calibration_smoothing;
    // TopoNet's point for summed scores `sums`.
    let choose_t = |sums: &[f64]| {
        let near = smoothed(sums, steps, |i, j| {
            let ((_, ti, pi, _), (_, tj, pj, _)) = (points[i], points[j]);
            let ((si, ri), (sj, rj)) = (steps_of[i], steps_of[j]);
            (ti == tj && pi == pj).then(|| si.abs_diff(sj).max(ri.abs_diff(rj)))
        });
        // Ties go to linear pooling, the exact mixture, then to fewer rounds.
        best_point(&near, |i| {
            let (s, t, p, r) = points[i];
            (
                c.scale_grid[s],
                t,
                u8::from(p == Pooling::Linear),
                u16::MAX - r as u16,
            )
        })
    };
    let toponet_crossed = crossed_objective(&per_fold, choose_t);
    let near_m = smoothed(&sum_m, steps, |i, j| {
        Some(scale_rank[i].abs_diff(scale_rank[j]))
    });
    let bt = choose_t(&sum_t);
    let bm = best_point(&near_m, |i| (c.scale_grid[i], 0.0, 0, 0));
    let (si, temperature, pooling, rounds) = points[bt];
    Ok(Calibration {
        toponet_scale: c.scale_grid[si],
        temperature,
        pooling,
        rounds,
        mrf_scale: c.scale_grid[bm],
        toponet_objective: sum_t[bt] / maps as f64,
        mrf_objective: sum_m[bm] / maps as f64,
        toponet_crossed,
    })
}

/// The calibration judged across its folds: for every ordered pair of
/// folds, the point `choose` picks from the first fold's summed scores,
/// scored by the second fold's mean over its maps; the mean over the
/// pairs. `NaN` with fewer than two folds.
fn crossed_objective(per_fold: &[(Vec<f64>, usize)], choose: impl Fn(&[f64]) -> usize) -> f64 {
    let mut crossed = Vec::new();
    for (a, (chosen_on, _)) in per_fold.iter().enumerate() {
        let point = choose(chosen_on);
        for (b, (scored_on, maps)) in per_fold.iter().enumerate() {
            if a != b && *maps > 0 {
                crossed.push(scored_on[point] / *maps as f64);
            }
        }
    }
    if crossed.is_empty() {
        f64::NAN
    } else {
        crossed.iter().sum::<f64>() / crossed.len() as f64
    }
}

/// The rank of each of `values` in ascending order (ties by position).
fn ranks(values: &[f64]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..values.len()).collect();
    order.sort_by(|&a, &b| values[a].total_cmp(&values[b]).then(a.cmp(&b)));
    let mut rank = vec![0; values.len()];
    for (r, &i) in order.iter().enumerate() {
        rank[i] = r;
    }
    rank
}

/// Each score replaced by the mean of the scores within `steps` of it,
/// where `distance(i, j)` is the grid distance of points `i` and `j` (None:
/// not comparable). A point is always its own neighbour, so 0 steps leaves
/// the scores as they are.
fn smoothed(
    scores: &[f64],
    steps: usize,
    distance: impl Fn(usize, usize) -> Option<usize>,
) -> Vec<f64> {
    if steps == 0 {
        return scores.to_vec();
    }
    (0..scores.len())
        .map(|i| {
            let near: Vec<f64> = (0..scores.len())
                .filter(|&j| distance(i, j).is_some_and(|d| d <= steps))
                .map(|j| scores[j])
                .collect();
            near.iter().sum::<f64>() / near.len() as f64
        })
        .collect()
}

/// The index of the best of `scores` (not empty): the highest, and among
/// scores equal to within 1e-12 the one whose `key` (scale, temperature,
/// preferences) is largest, lexicographically.
fn best_point(scores: &[f64], key: impl Fn(usize) -> (f64, f64, u8, u16)) -> usize {
    let mut best = 0;
    for i in 1..scores.len() {
        let (x, y) = (scores[i], scores[best]);
        let tie = (x - y).abs() <= 1e-12;
        if (!tie && x > y)
            || (tie && key(i).partial_cmp(&key(best)) == Some(std::cmp::Ordering::Greater))
        {
            best = i;
        }
    }
    best
}

/// The training floors of `split`, checked for a calibration that holds
/// out `folds` of them one at a time (at least two floors, at most all of
/// them held out), else an error naming `what` asked for it: commands
/// check this before any work, and [`calibrate`] relies on it.
pub(crate) fn calibration_floors(split: &str, folds: usize, what: &str) -> anyhow::Result<Vec<u8>> {
    let (train, _) = crate::places::parse_split(split)?;
    if train.len() < 2 {
        bail!(
            "{what} holds out one training floor at a time, so split '{split}' needs at least \
             two training floors"
        );
    }
    if folds > train.len() {
        bail!(
            "{what}: split '{split}' has {} training floors to hold out (1 to {} folds, or 0 \
             for none)",
            train.len(),
            train.len()
        );
    }
    Ok(train)
}

/// The calibration's folds of training floors `train`: the last `n`, each
/// held out in turn, with the floors it trains on.
pub(crate) fn calibration_folds(train: &[u8], n: usize) -> Vec<(u8, Vec<u8>)> {
    train
        .iter()
        .rev()
        .take(n)
        .map(|&held| (held, train.iter().copied().filter(|&f| f != held).collect()))
        .collect()
}

/// The name of a calibration fold, and the split its online recording
/// must have been replayed with: its training floors, a dash, the
/// held-out floor (`45-6`).
pub(crate) fn fold_split(inner: &[u8], held: u8) -> String {
    format!(
        "{}-{held}",
        inner.iter().map(|f| f.to_string()).collect::<String>()
    )
}

/// Mean and standard deviation of the figures that exist (NaN for none).
pub(crate) fn ms(xs: impl Iterator<Item = Option<f64>>) -> MeanStd {
    let v: Vec<f64> = xs.flatten().collect();
    MeanStd::of(&v)
}

pub(crate) fn msj(m: MeanStd) -> serde_json::Value {
    json!({"mean": m.mean, "std": m.std})
}

/// [`room_bounds`] over some test sequences: the product bound, then
/// TopoNet's majority.
fn rooms_known<'r>(rs: impl Iterator<Item = &'r SeqResult> + Clone) -> (MeanStd, MeanStd) {
    (
        ms(rs.clone().map(|r| r.rooms_known.0)),
        ms(rs.map(|r| r.rooms_known.1)),
    )
}

fn rooms_known_json((product, majority): (MeanStd, MeanStd)) -> serde_json::Value {
    json!({"local_product": msj(product), "toponet_majority": msj(majority)})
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

/// What the closing lines of `toponet eval` say of one class setup.
struct SetupSummary {
    classes: usize,
    splits: usize,
    /// Table A and Table B cells TopoNet wins against the calibrated MRF.
    wins: (usize, usize),
    /// The same against the MRF as specified.
    wins_as_specified: (usize, usize),
    /// TopoNet's held-out and crossed calibration objectives, mean over
    /// the splits (`NaN` when not calibrated).
    held_out: f64,
    crossed: f64,
}

/// A fraction as a percentage, or "-" where there is none (`NaN`: not
/// calibrated, or fewer than two calibration folds to cross).
fn pct_or_dash(x: f64) -> String {
    if x.is_finite() {
        format!("{:.2}%", 100.0 * x)
    } else {
        "-".into()
    }
}

/// A cell of Table A is TopoNet's when its mean place accuracy is at least
/// both baselines' (a tie counts: "at least as good as both").
fn table_a_cell(local: &MeanStd, mrf: &MeanStd, toponet: &MeanStd) -> bool {
    toponet.mean >= local.mean && toponet.mean >= mrf.mean
}

/// A cell of Table B is TopoNet's when its mean placeholder accuracy is
/// above the MRF's (a tie does not count: "better than the MRF").
fn table_b_cell(mrf: &MeanStd, toponet: &MeanStd) -> bool {
    toponet.mean > mrf.mean
}

/// What the second MRF of [`print_as_specified`] is, printed under it.
const AS_SPECIFIED_NOTE: &str = "MRF as specified: the design brief's baseline (co-occurrence \
     potentials, loopy BP), unary = the place values as the place model gives them, nothing \
     calibrated; the SPNs + MRF column of Tables A \
     and B gets its own place-value scale chosen on the held-out floors, as TopoNet's knobs are \
     (ARCHITECTURE.md, \"A calibrated pairwise MRF is a strong baseline here\")";

/// Tables A and B once more against the MRF as DESIGN.md section 5 gives
/// it (the place values unscaled), beside the calibrated MRF of the main
/// tables, so a reader can hold TopoNet against both. Returns the cells
/// TopoNet wins against it: places (at least the local SPNs and this
/// MRF), placeholders (above this MRF).
fn print_as_specified(
    nc: usize,
    split_results: &[SplitResult],
    every: &[&SeqResult],
) -> (usize, usize) {
    println!();
    println!("Against the MRF as specified, {nc} classes");
    println!(
        "{:>8}  {:>18}  {:>18}  {:>6}  {:>18}  {:>18}  {:>6}",
        "split", "places: MRF spec", "TopoNet", ">= both", "placeholders: MRF", "TopoNet", "> MRF"
    );
    // One row: the MRF's and TopoNet's places and placeholders, with the
    // two cell columns given.
    let row = |name: &str, rs: &[&SeqResult], cell_a: &str, cell_b: &str| {
        println!(
            "{:>8}  {}  {}  {:>6}  {}  {}  {:>6}",
            name,
            pct(&ms(rs.iter().map(|r| r.mrf_spec))),
            pct(&ms(rs.iter().map(|r| r.toponet))),
            cell_a,
            pct(&ms(rs.iter().map(|r| r.ph_mrf_spec))),
            pct(&ms(rs.iter().map(|r| r.ph_toponet))),
            cell_b
        );
    };
    let yes = |w: bool| if w { "yes" } else { "no" };
    let (mut wa, mut wb) = (0, 0);
    for (name, _, _, _, rs) in split_results {
        let refs: Vec<&SeqResult> = rs.iter().collect();
        let a = table_a_cell(
            &ms(rs.iter().map(|r| r.local)),
            &ms(rs.iter().map(|r| r.mrf_spec)),
            &ms(rs.iter().map(|r| r.toponet)),
        );
        let b = table_b_cell(
            &ms(rs.iter().map(|r| r.ph_mrf_spec)),
            &ms(rs.iter().map(|r| r.ph_toponet)),
        );
        row(name, &refs, yes(a), yes(b));
        wa += a as usize;
        wb += b as usize;
    }
    let n = split_results.len();
    row("overall", every, &format!("{wa}/{n}"), &format!("{wb}/{n}"));
    println!("{AS_SPECIFIED_NOTE}");
    (wa, wb)
}

fn pct(m: &MeanStd) -> String {
    format!("{:6.2}% ± {:5.2}%", 100.0 * m.mean, 100.0 * m.std)
}

pub fn eval(a: &EvalArgs) -> anyhow::Result<()> {
    let t0 = Instant::now();
    // The calibration's folds, before any work: each holds out one
    // training floor of each split.
    let folds = a.calibration.calibration_folds;
    if folds > 0 {
        for s in &a.splits {
            calibration_floors(s, folds, &format!("--calibration-folds {folds}"))?;
        }
    }
    // Every output is tried before the evaluation, not found unwritable after it.
    if let Some(p) = &a.json {
        check::output_file("--json", p)?;
    }
    a.cache.check()?;
    check::output_dir("--out", &a.out)?;
    if let Some(dir) = &a.nodes {
        check::output_dir("--nodes", dir)?;
    }
    let data: Dataset = a.data.open()?;
    let views = a.model.views(a.ring.ring());
    let Protocol {
        splits,
        setups,
        places: all,
    } = Protocol::load(&data, &a.splits, &a.classes, views, &a.cache)?;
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
        let mut split_results: Vec<SplitResult> = Vec::new();
        for Split { name, train, test } in &splits {
            let (grids, labels) = training_set(&all, train, setup);
            if grids.is_empty() {
                bail!("split {name}: no labelled training places");
            }
            let what = format!("{nc}cls {name} place");
            let place = cached_place_model(setup, &a.model, &a.cache, &grids, &labels, &what)?;
            if place.hit {
                eprintln!("{what}: using the cached place model");
            }
            let place = with_coarse_expert(place, &all, train, &a.model, &a.cache, &what)?;
            let place = place.values(&a.cache);
            let train_graphs = floor_graphs(&data, &all, train, &place, setup)?;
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
            drop(train_graphs);
            let cal = if a.calibration.calibration_folds == 0 {
                Calibration::fixed(&a.toponet)
            } else {
                let inputs = CalibrationInputs {
                    model: &a.model,
                    cache: &a.cache,
                    calibration: &a.calibration,
                    seed: a.toponet.seed,
                    damping: a.toponet.context_damping,
                    recorded: None,
                };
                calibrate(&data, &all, setup, train, &inputs, &cfg, &bp)?
            };
            eprintln!(
                "{nc}cls {name}: calibration: TopoNet scale {} temperature {} pooling {} rounds {}, MRF scale {} \
                 (TopoNet's held-out objective {}, crossed between folds {})",
                cal.toponet_scale,
                cal.temperature,
                cal.pooling,
                cal.rounds,
                cal.mrf_scale,
                pct_or_dash(cal.toponet_objective),
                pct_or_dash(cal.toponet_crossed)
            );
            let test_seqs: Vec<&SequencePlaces> =
                all.values().filter(|s| s.floor == *test).collect();
            let outlines = data.rooms(*test)?;
            let results: Vec<SeqResult> = test_seqs
                .par_iter()
                .map(|sp| -> anyhow::Result<SeqResult> {
                    let g = sequence_graph(&data, sp, &place, setup)?;
                    let seed = a.toponet.seed ^ name_seed(&sp.name);
                    let local = local_argmax(&g);
                    let gm = g.scaled(cal.mrf_scale)?;
                    let gt = g.scaled(cal.toponet_scale)?;
                    let bp_r = mrf.infer(&gm, &BpConfig { seed, ..bp })?;
                    let mrf_pred = bp_r.argmax(nc);
                    // The baseline as specified, with the place values as the
                    // place model gives them (the same run when the
                    // calibration chose scale 1).
                    let spec_pred = if cal.mrf_scale == 1.0 {
                        mrf_pred.clone()
                    } else {
                        mrf.infer(&g, &BpConfig { seed, ..bp })?.argmax(nc)
                    };
                    let inst = toponet.instantiate(&gt, cfg.decompositions, seed)?;
                    let r = toponet.infer_propagated(
                        &gt,
                        &inst,
                        InferenceRequest::MARGINALS,
                        cal.temperature,
                        cal.pooling,
                        cal.rounds,
                        a.toponet.context_damping,
                    )?;
                    let pred = r.argmax();
                    if std::env::var_os("TOPONET_DIAG").is_some() {
                        diagnose(&sp.name, &gt, &inst, &r, &pred);
                    }
                    let seq = data
                        .sequence(&sp.name)
                        .with_context(|| format!("no sequence {}", sp.name))?;
                    let rooms = rooms_of(seq);
                    if let Some(dir) = &a.nodes {
                        let doc = node_answers(&g, &rooms, setup, &bp_r.marginals, &r.marginals);
                        let doc = json!({"sequence": sp.name, "split": name,
                                         "calibration": cal.json(), "classes": setup.classes(),
                                         "nodes": doc});
                        let path = dir.join(format!("{nc}cls-{}.json", sp.name));
                        std::fs::write(&path, serde_json::to_string(&doc)? + "\n")
                            .with_context(|| format!("writing {}", path.display()))?;
                    }
                    let nobs = g.num_observed();
                    let mut nov = NoveltyScores::default();
                    nov.toponet.push(r.log_likelihood, &gt, nobs);
                    nov.mrf.push(bp_r.log_partition, &gm, nobs);
                    for &(x, y) in &pairs {
                        let s = gt.with_swapped_classes(x, y)?;
                        let l = toponet.infer(&s, &inst, InferenceRequest::LOG_LIKELIHOOD)?;
                        nov.toponet.push(l.log_likelihood, &s, nobs);
                        let s = gm.with_swapped_classes(x, y)?;
                        let b = mrf.infer(&s, &BpConfig { seed, ..bp })?;
                        nov.mrf.push(b.log_partition, &s, nobs);
                    }
                    Ok(SeqResult {
                        name: sp.name.clone(),
                        local: node_accuracy(&g, &local, NodeKind::Place),
                        mrf: node_accuracy(&g, &mrf_pred, NodeKind::Place),
                        toponet: node_accuracy(&g, &pred, NodeKind::Place),
                        ph_mrf: node_accuracy(&g, &mrf_pred, NodeKind::Placeholder),
                        ph_toponet: node_accuracy(&g, &pred, NodeKind::Placeholder),
                        mrf_spec: node_accuracy(&g, &spec_pred, NodeKind::Place),
                        ph_mrf_spec: node_accuracy(&g, &spec_pred, NodeKind::Placeholder),
                        bp_iterations: bp_r.iterations,
                        bp_converged: bp_r.converged,
                        nov,
                        confusion: Confusions::of(&g, &local, &mrf_pred, &pred),
                        rooms_known: room_bounds(&g, &rooms, &pred),
                        answers: place_answers(
                            &g,
                            seq,
                            &rooms,
                            &outlines,
                            [&local, &mrf_pred, &pred],
                        ),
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
            split_results.push((name.clone(), train.clone(), *test, cal, results));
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
        // Per split: the novelty ROCs of TopoNet and MRF (structure scores)
        // and the AUCs of the raw scores.
        type SplitRocs = (String, Option<Roc>, Option<Roc>, (Option<f64>, Option<f64>));
        let mut split_rocs: Vec<SplitRocs> = Vec::new();
        for (name, train, test, cal, rs) in &split_results {
            let (l, m, t) = (
                ms(rs.iter().map(|r| r.local)),
                ms(rs.iter().map(|r| r.mrf)),
                ms(rs.iter().map(|r| r.toponet)),
            );
            let win = table_a_cell(&l, &m, &t);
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
            wins_b += table_b_cell(&pm, &pt) as usize;
            let refs: Vec<&SeqResult> = rs.iter().collect();
            let rt = auc_of(&refs, |r| &r.nov.toponet.structure);
            let rm = auc_of(&refs, |r| &r.nov.mrf.structure);
            let (at, am) = (rt.as_ref().map(|r| r.auc), rm.as_ref().map(|r| r.auc));
            let raw = (
                auc_of(&refs, |r| &r.nov.toponet.raw).map(|r| r.auc),
                auc_of(&refs, |r| &r.nov.mrf.raw).map(|r| r.auc),
            );
            split_rocs.push((name.clone(), rt, rm, raw));
            let seqs: serde_json::Map<String, serde_json::Value> = rs
                .iter()
                .map(|r| {
                    (
                        r.name.clone(),
                        json!({
                            "places": {"local": r.local, "mrf": r.mrf, "toponet": r.toponet,
                                       "mrf_as_specified": r.mrf_spec},
                            "placeholders": {"mrf": r.ph_mrf, "toponet": r.ph_toponet,
                                             "mrf_as_specified": r.ph_mrf_spec},
                            "novelty_score": {"toponet": r.nov.toponet.structure.0, "mrf": r.nov.mrf.structure.0,
                                              "toponet_swapped": r.nov.toponet.structure.1, "mrf_swapped": r.nov.mrf.structure.1,
                                              "toponet_raw": r.nov.toponet.raw.0, "mrf_raw": r.nov.mrf.raw.0},
                            "places_rooms_known": {"local_product": r.rooms_known.0, "toponet_majority": r.rooms_known.1},
                            "bp_iterations": r.bp_iterations,
                            "bp_converged": r.bp_converged,
                        }),
                    )
                })
                .collect();
            let (ms_spec, ph_spec) = (
                ms(rs.iter().map(|r| r.mrf_spec)),
                ms(rs.iter().map(|r| r.ph_mrf_spec)),
            );
            json_splits.push(json!({
                "split": name, "train": train, "test": test,
                "places": {"local": msj(l), "mrf": msj(m), "toponet": msj(t),
                           "mrf_as_specified": msj(ms_spec)},
                "placeholders": {"mrf": msj(pm), "toponet": msj(pt),
                                 "mrf_as_specified": msj(ph_spec)},
                "places_rooms_known": rooms_known_json(rooms_known(rs.iter())),
                "novelty_auc": {"mrf": am, "toponet": at},
                "calibration": cal.json(),
                "sequences": seqs,
            }));
        }
        let every: Vec<&SeqResult> = split_results.iter().flat_map(|s| s.4.iter()).collect();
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
        let rooms_all = rooms_known(every.iter().copied());
        println!(
            "{:>8}  {}  {:>18}  {}  {:>6}",
            "rooms",
            pct(&rooms_all.0),
            "",
            pct(&rooms_all.1),
            "bound",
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
        println!(
            "rooms: a bound that needs the true rooms, which no method reads: every room's places take \
             the class of the product of their place values (local column) or TopoNet's most frequent \
             answer among them (TopoNet column)"
        );
        println!();
        println!("Table B: placeholder classification, {nc} classes");
        println!(
            "{:>8}  {:>18}  {:>18}  {:>6}",
            "split", "SPNs + MRF", "TopoNet", "> MRF"
        );
        for (name, _, _, _, rs) in &split_results {
            let (pm, pt) = (
                ms(rs.iter().map(|r| r.ph_mrf)),
                ms(rs.iter().map(|r| r.ph_toponet)),
            );
            println!(
                "{:>8}  {}  {}  {:>6}",
                name,
                pct(&pm),
                pct(&pt),
                if table_b_cell(&pm, &pt) { "yes" } else { "no" }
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
        let (spec_a, spec_b) = print_as_specified(nc, &split_results, &every);
        let mut conf = Confusions::new(nc);
        for r in &every {
            conf.merge(&r.confusion);
        }
        println!();
        println!(
            "TopoNet on the places of every test floor, {nc} classes (rows: truth, columns: answer):"
        );
        print_confusion(setup, &conf.toponet);
        println!("and on the placeholders:");
        print_confusion(setup, &conf.ph_toponet);
        let answers: Vec<PlaceAnswer> = every
            .iter()
            .flat_map(|r| r.answers.iter().cloned())
            .collect();
        let spot_list = spots::group(&answers);
        let spot_report = spots::summary_json(&answers, &spot_list, setup.classes());
        println!();
        spots::print(&spot_report);
        let mut floors: Vec<u8> = answers.iter().map(|a| a.floor).collect();
        floors.sort_unstable();
        floors.dedup();
        for f in floors {
            // Spots never span floors: a floor's are those of its places.
            let on_floor: Vec<spots::Spot> = spot_list
                .iter()
                .filter(|s| answers[s.members[0]].floor == f)
                .cloned()
                .collect();
            let n: usize = on_floor.iter().map(|s| s.members.len()).sum();
            let panels: Vec<(&str, Vec<render_map::SpotMark>)> =
                ["LOCAL SPNS", "SPNS + MRF", "TOPONET"]
                    .into_iter()
                    .enumerate()
                    .map(|(m, name)| (name, spots::marks(&answers, &on_floor, m)))
                    .collect();
            let png = a.out.join(format!("spots-{nc}cls-floor{f}.png"));
            render_map::spots_png(
                &png,
                &format!("FLOOR {f} {nc} CLASSES: WRONG PLACE ANSWERS BY SPOT OVER {n} ANSWERS"),
                &data.floor_map(f)?,
                &panels,
            )?;
            eprintln!("wrote {}", png.display());
        }
        let png = a.out.join(format!("confusion-toponet-{nc}cls.png"));
        render::confusion_png(
            &png,
            &format!(
                "TOPONET PLACES {nc} CLASSES  POOLED ACC {:.1}%",
                100.0 * conf.toponet.accuracy()
            ),
            setup.classes(),
            &conf.toponet.counts,
        )?;
        eprintln!("wrote {}", png.display());
        // A ROC is a threshold on one model's scores: each split has its own
        // models (and calibrated scales), so the figure is the mean of the
        // per-split AUCs; the ROC pooled over the splits' models is reported
        // beside it.
        let mean =
            |xs: Vec<f64>| (!xs.is_empty()).then(|| xs.iter().sum::<f64>() / xs.len() as f64);
        let at = mean(
            split_rocs
                .iter()
                .filter_map(|s| s.1.as_ref().map(|r| r.auc))
                .collect(),
        );
        let am = mean(
            split_rocs
                .iter()
                .filter_map(|s| s.2.as_ref().map(|r| r.auc))
                .collect(),
        );
        let raw_t = mean(split_rocs.iter().filter_map(|s| s.3.0).collect());
        let raw_m = mean(split_rocs.iter().filter_map(|s| s.3.1).collect());
        let roc_t = auc_of(&every, |r| &r.nov.toponet.structure);
        let roc_m = auc_of(&every, |r| &r.nov.mrf.structure);
        let (pooled_t, pooled_m) = (roc_t.as_ref().map(|r| r.auc), roc_m.as_ref().map(|r| r.auc));
        let fmt = |x: Option<f64>| x.map_or("n/a".to_string(), |v| format!("{v:.3}"));
        println!();
        println!(
            "Novelty AUC, {nc} classes ({} swapped class pairs per map), mean over the splits' models: \
             SPNs + MRF {}  TopoNet {}   (paper: {} / {})",
            pairs.len(),
            fmt(am),
            fmt(at),
            fmt(p.as_ref().and_then(|p| p.auc_mrf)),
            fmt(p.as_ref().and_then(|p| p.auc_toponet))
        );
        println!(
            "  one ROC pooled over the four splits' models: MRF {}  TopoNet {}; \
             raw per-place log-likelihood instead of the ratio: MRF {}  TopoNet {}",
            fmt(pooled_m),
            fmt(pooled_t),
            fmt(raw_m),
            fmt(raw_t)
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
        // One curve per split and method (each a single model's ROC).
        let mut rocs: Vec<(String, &Roc)> = Vec::new();
        for (method, pick) in [("TOPONET", 0), ("SPNS + MRF", 1)] {
            for (name, rt, rm, _) in &split_rocs {
                if let Some(r) = [rt, rm][pick] {
                    rocs.push((format!("{method} {name}"), r));
                }
            }
        }
        if !rocs.is_empty() {
            let png = a.out.join(format!("roc-{nc}cls.png"));
            let curves: Vec<_> = rocs
                .iter()
                .map(|(n, r)| (n.as_str(), r.points.as_slice(), r.auc))
                .collect();
            render_map::roc_png(&png, &format!("NOVELTY {nc} CLASSES"), &curves)?;
            eprintln!("wrote {}", png.display());
        }
        // The calibration's own figures, training floors only: what a
        // setting of the calibration can be judged by.
        let mean_of = |f: fn(&Calibration) -> f64| {
            let v: Vec<f64> = split_results
                .iter()
                .map(|s| f(&s.3))
                .filter(|x| x.is_finite())
                .collect();
            v.iter().sum::<f64>() / v.len() as f64
        };
        let held_out = mean_of(|c| c.toponet_objective);
        let crossed = mean_of(|c| c.toponet_crossed);
        summary.push(SetupSummary {
            classes: nc,
            splits: split_results.len(),
            wins: (wins_a, wins_b),
            wins_as_specified: (spec_a, spec_b),
            held_out,
            crossed,
        });
        json_setups.push(json!({
            "classes": nc,
            "overall": {
                "places": {"local": msj(l), "mrf": msj(m), "toponet": msj(t),
                           "mrf_as_specified": msj(ms(every.iter().map(|r| r.mrf_spec)))},
                "placeholders": {"mrf": msj(pm), "toponet": msj(pt),
                                 "mrf_as_specified": msj(ms(every.iter().map(|r| r.ph_mrf_spec)))},
                "places_rooms_known": rooms_known_json(rooms_all),
                "novelty_auc": {"mrf": am, "toponet": at},
                "novelty_auc_pooled": {"mrf": pooled_m, "toponet": pooled_t},
                "novelty_auc_raw": {"mrf": raw_m, "toponet": raw_t},
                "calibration": {"toponet_held_out_objective": held_out.is_finite().then_some(held_out),
                                "toponet_crossed_objective": crossed.is_finite().then_some(crossed)},
                "confusion": conf.json(setup.classes()),
                "error_spots": spot_report,
            },
            "paper": p.as_ref().map(|p| json!({
                "places": {"local": p.local, "mrf": p.mrf, "toponet": p.toponet},
                "placeholders": {"mrf": p.ph_mrf, "toponet": p.ph_toponet},
                "novelty_auc": {"mrf": p.auc_mrf, "toponet": p.auc_toponet},
            })),
            "cells": {"places_toponet_ge_both": wins_a, "placeholders_toponet_gt_mrf": wins_b,
                      "places_toponet_ge_both_as_specified": spec_a,
                      "placeholders_toponet_gt_mrf_as_specified": spec_b},
            "swap_pairs": pairs,
            "bp": {"tolerance": bp.tolerance, "max_iterations": bp.max_iterations,
                   "iterations_median": median_usize(&iters), "iterations_max": iters.iter().max()},
            "splits": json_splits,
        }));
    }
    let secs = t0.elapsed().as_secs_f64();
    println!();
    for s in &summary {
        let (nc, n, (wa, wb), (sa, sb)) = (s.classes, s.splits, s.wins, s.wins_as_specified);
        println!(
            "{nc} classes: TopoNet >= both baselines in {wa}/{n} cells of Table A, > MRF in {wb}/{n} of Table B \
             (against the MRF as specified: {sa}/{n} and {sb}/{n})"
        );
        println!(
            "{nc} classes: calibration on the training floors alone: TopoNet's held-out objective {}, \
             crossed between folds {} (knobs chosen on one held-out floor, scored on another; \
             the figure to judge calibration settings by)",
            pct_or_dash(s.held_out),
            pct_or_dash(s.crossed)
        );
    }
    println!("total time {secs:.1} s");
    if let Some(p) = &a.json {
        let (m, t) = a.model.configs();
        let doc = json!({
            "setups": json_setups,
            "settings": {"place_model": format!("{m:?}"), "place_training": format!("{t:?}"),
                         "views": format!("{views:?}"),
                         "coarse_weight": a.model.coarse_weight,
                         "toponet": format!("{cfg:?}"), "bp": format!("{bp:?}"),
                         "context_damping": a.toponet.context_damping,
                         "calibration": format!("{:?}", a.calibration),
                         "data": data.root().display().to_string()},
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_crossed_objective_scores_each_folds_choice_on_the_other() {
        let argmax = |v: &[f64]| {
            (0..v.len())
                .max_by(|&i, &j| v[i].partial_cmp(&v[j]).unwrap())
                .unwrap()
        };
        // Fold A (2 maps) prefers point 0, fold B (4 maps) point 1.
        let folds = vec![(vec![1.8, 1.0], 2), (vec![2.0, 3.6], 4)];
        // A's choice scored on B: 2.0 / 4; B's on A: 1.0 / 2.
        let x = crossed_objective(&folds, argmax);
        assert!((x - (0.5 + 0.5) / 2.0).abs() < 1e-12, "{x}");
        // Where both folds agree it is the mean of their own best scores.
        let folds = vec![(vec![1.8, 1.0], 2), (vec![3.6, 2.0], 4)];
        assert!((crossed_objective(&folds, argmax) - 0.9).abs() < 1e-12);
        assert!(crossed_objective(&folds[..1], argmax).is_nan());
    }

    #[test]
    fn table_a_counts_ties_and_table_b_does_not() {
        let m = |x| ms([Some(x), Some(x)].into_iter());
        assert!(table_a_cell(&m(0.9), &m(0.95), &m(0.95)));
        assert!(!table_a_cell(&m(0.96), &m(0.95), &m(0.955)));
        assert!(!table_a_cell(&m(0.9), &m(0.97), &m(0.96)));
        assert!(!table_b_cell(&m(0.95), &m(0.95)));
        assert!(table_b_cell(&m(0.95), &m(0.951)));
    }

    #[test]
    fn smoothing_prefers_a_broad_optimum_to_a_lone_spike() {
        // Scales 0.05..1: a spike at the first, a plateau around the fifth.
        let scores = [0.95, 0.80, 0.80, 0.90, 0.92, 0.91, 0.80, 0.70];
        let scales = [0.05, 0.1, 0.15, 0.2, 0.3, 0.5, 0.75, 1.0];
        let rank = ranks(&scales);
        let d = |i: usize, j: usize| Some(rank[i].abs_diff(rank[j]));
        let key = |i: usize| (scales[i], 0.0, 0, 0);
        assert_eq!(best_point(&smoothed(&scores, 0, d), key), 0);
        let s = smoothed(&scores, 1, d);
        assert_eq!(best_point(&s, key), 4);
        assert!((s[0] - (0.95 + 0.80) / 2.0).abs() < 1e-12);
        assert!((s[4] - (0.90 + 0.92 + 0.91) / 3.0).abs() < 1e-12);
        // The grid's order does not matter, only the values' ranks.
        let rev: Vec<f64> = scales.iter().rev().copied().collect();
        let rs: Vec<f64> = scores.iter().rev().copied().collect();
        let rank = ranks(&rev);
        let s = smoothed(&rs, 1, |i, j| Some(rank[i].abs_diff(rank[j])));
        assert_eq!(best_point(&s, |i| (rev[i], 0.0, 0, 0)), 3);
        // Points that are not comparable are never averaged.
        assert_eq!(smoothed(&scores, 1, |i, j| (i == j).then_some(0)), scores);
    }

    #[test]
    fn room_bounds_classify_each_true_room_as_one() {
        // Rooms A (nodes 1, 2, 3) and B (4, 5); node 6 has no room, node 7
        // is a placeholder in room B. Node 1 leans to class 1, and its
        // room's product to class 0; TopoNet answers 1, 1, 0 in room A.
        let mut g = SemanticGraph::new(2);
        let v = |a: f64, b: f64| Some(vec![a, b]);
        let place = NodeKind::Place;
        g.add_node(1, place, Some(0), v(-1.0, -0.5)).unwrap();
        g.add_node(2, place, Some(0), v(-0.1, -3.0)).unwrap();
        g.add_node(3, place, Some(0), v(-0.2, -2.0)).unwrap();
        g.add_node(4, place, Some(1), v(-1.0, -2.0)).unwrap();
        g.add_node(5, place, None, v(-5.0, -0.1)).unwrap();
        g.add_node(6, place, Some(1), v(-0.1, -1.0)).unwrap();
        g.add_node(7, NodeKind::Placeholder, Some(0), None).unwrap();
        let rooms: BTreeMap<i64, &str> =
            [(1, "A"), (2, "A"), (3, "A"), (4, "B"), (5, "B"), (7, "B")].into();
        // The placeholder's answer 1 would break room B's tie if it counted.
        let toponet = [1, 1, 0, 0, 1, 1, 1];
        let (product, majority) = room_bounds(&g, &rooms, &toponet);
        // Product: A -> 0 (3 right), B -> 1 (node 4 right; node 5 has no
        // class), node 6 alone -> 0 (wrong): 4 of 5 labelled places.
        assert!((product.unwrap() - 0.8).abs() < 1e-12, "{product:?}");
        // Majority: A -> 1 (wrong thrice), B ties 1-1 -> 0 (node 4 wrong),
        // node 6 keeps its answer 1 (right): 1 of 5.
        assert!((majority.unwrap() - 0.2).abs() < 1e-12, "{majority:?}");
    }

    #[test]
    fn node_answers_name_each_node_with_its_rows() {
        let mut g = SemanticGraph::new(6);
        g.add_node(10, NodeKind::Place, Some(2), Some(vec![-1.0; 6]))
            .unwrap();
        g.add_node(11, NodeKind::Placeholder, None, None).unwrap();
        let rooms: BTreeMap<i64, &str> = [(10, "4-2PO-1")].into();
        let m: Vec<f64> = (0..12).map(f64::from).collect();
        let t: Vec<f64> = (0..12).map(|x| f64::from(x) / 10.0).collect();
        let v = node_answers(&g, &rooms, ClassSetup::Six, &m, &t);
        assert_eq!(v[0]["id"], 10);
        assert_eq!(v[0]["placeholder"], false);
        assert_eq!(v[0]["truth"], ClassSetup::Six.classes()[2]);
        assert_eq!(v[0]["room"], "4-2PO-1");
        assert_eq!(v[0]["place_values"], json!(vec![-1.0; 6]));
        assert_eq!(v[1]["placeholder"], true);
        assert!(v[1]["truth"].is_null() && v[1]["room"].is_null());
        assert!(v[1]["place_values"].is_null());
        assert_eq!(v[1]["mrf"], json!([6.0, 7.0, 8.0, 9.0, 10.0, 11.0]));
        assert_eq!(v[1]["toponet"], json!([0.6, 0.7, 0.8, 0.9, 1.0, 1.1]));
    }

    #[test]
    fn the_best_point_wins_and_ties_go_to_the_larger_knobs() {
        let keys = [
            (0.1, 0.0, 0, 0),
            (0.1, 1.0, 0, 0),
            (0.5, 0.0, 0, 0),
            (1.0, 0.0, 0, 0),
            (1.0, 0.0, 1, 0),
        ];
        let key = |i: usize| keys[i];
        assert_eq!(best_point(&[0.2, 0.9, 0.3, 0.1, 0.1], key), 1);
        assert_eq!(best_point(&[0.5, 0.5, 0.5, 0.1, 0.1], key), 2);
        assert_eq!(best_point(&[0.7, 0.7, 0.1, 0.1, 0.1], key), 1);
        assert_eq!(best_point(&[0.1], key), 0);
        // Equal scores at equal knobs: the preferred pooling (linear).
        assert_eq!(best_point(&[0.1, 0.1, 0.1, 0.9, 0.9], key), 4);
    }

    /// Places of classes 0 and 1, a placeholder of class 1 and one of
    /// unknown class.
    fn two_places_two_placeholders() -> SemanticGraph {
        let mut g = SemanticGraph::new(2);
        g.add_node(0, NodeKind::Place, Some(0), Some(vec![0.0, -1.0]))
            .unwrap();
        g.add_node(1, NodeKind::Place, Some(1), Some(vec![0.0, -1.0]))
            .unwrap();
        g.add_node(2, NodeKind::Placeholder, Some(1), None).unwrap();
        g.add_node(3, NodeKind::Placeholder, None, None).unwrap();
        g
    }

    #[test]
    fn the_objective_averages_place_and_placeholder_accuracy() {
        let g = two_places_two_placeholders();
        // Places 1/2 right, the labelled placeholder right: (0.5 + 1) / 2.
        assert_eq!(objective(&g, &[0, 0, 1, 0]), Some(0.75));
        let mut h = SemanticGraph::new(2);
        h.add_node(0, NodeKind::Place, None, None).unwrap();
        assert_eq!(objective(&h, &[0]), None);
    }

    #[test]
    fn confusions_count_places_and_placeholders_apart() {
        let g = two_places_two_placeholders();
        let c = Confusions::of(&g, &[0, 0, 0, 0], &[0, 1, 0, 1], &[1, 1, 1, 1]);
        assert_eq!(c.local.counts, vec![vec![1, 0], vec![1, 0]]);
        assert_eq!(c.mrf.counts, vec![vec![1, 0], vec![0, 1]]);
        assert_eq!(c.toponet.counts, vec![vec![0, 1], vec![0, 1]]);
        // Node 3 has no known class and counts nowhere.
        assert_eq!(c.ph_mrf.counts, vec![vec![0, 0], vec![1, 0]]);
        assert_eq!(c.ph_toponet.counts, vec![vec![0, 0], vec![0, 1]]);
        let mut all = Confusions::new(2);
        all.merge(&c);
        all.merge(&c);
        assert_eq!(all.toponet.counts, vec![vec![0, 2], vec![0, 2]]);
        let j = all.json(&["A", "B"]);
        assert_eq!(j["placeholders"]["toponet"][1][1], 2);
    }

    #[test]
    fn the_toponet_key_ignores_only_the_test_decompositions() {
        let g = two_places_two_placeholders();
        let cfg = TopoNetConfig::default();
        let key = toponet_key(std::slice::from_ref(&g), &cfg);
        let more_at_test = TopoNetConfig {
            decompositions: 80,
            ..cfg.clone()
        };
        assert_eq!(toponet_key(std::slice::from_ref(&g), &more_at_test), key);
        let more_in_training = TopoNetConfig {
            train_decompositions: cfg.train_decompositions + 1,
            ..cfg.clone()
        };
        assert_ne!(
            toponet_key(std::slice::from_ref(&g), &more_in_training),
            key
        );
        let mut other_prior = cfg.clone();
        other_prior.train.em.prior *= 2.0;
        assert_ne!(toponet_key(std::slice::from_ref(&g), &other_prior), key);
        let mut h = two_places_two_placeholders();
        h.add_edge(0, 1).unwrap();
        assert_ne!(toponet_key(&[h], &cfg), key);
    }
}
