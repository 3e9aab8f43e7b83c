//! Scoring a published semantic map against ground truth, and the offline
//! model on the same graph for comparison.
//!
//! Ground truth of a node is the class of the room outline containing its
//! position. The *online* answer is what the services published; the
//! *offline* answer is the same models on the same graph, with each
//! place's polar grid raytraced in the floor map instead of integrated
//! from scans, decomposed from scratch. Their difference is what the
//! online sensing path (scans, rolling grid, incremental decompositions)
//! costs or gains.

use std::collections::BTreeMap;

use anyhow::Context;

use toponet_mapping::{ClassSetup, FloorMap, PolarGrid, RoomOutlines, ViewRing};
use toponet_model::PlaceModel;
use toponet_model::graph::{NodeKind as GraphKind, SemanticGraph};
use toponet_model::instantiate::{InferenceRequest, Pooling};
use toponet_model::topo::TopoNet;
use toponet_proto::{GraphSnapshot, NodeKind, NodeRecord};

use crate::Collected;

/// Accuracies of one map, as fractions (`None` where no node of that kind
/// has a known class).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Scores {
    /// Local place model alone, over places.
    pub local: Option<f64>,
    /// TopoNet posterior argmax, over places.
    pub places: Option<f64>,
    /// TopoNet posterior argmax, over placeholders.
    pub placeholders: Option<f64>,
    /// Places in the map.
    pub num_places: usize,
    /// Placeholders in the map.
    pub num_placeholders: usize,
    /// Places with a known ground-truth class (the denominator of `local`, `places`).
    pub scored_places: usize,
    /// Placeholders with a known ground-truth class.
    pub scored_placeholders: usize,
}

impl Scores {
    fn finish(&mut self, local: &Tally, places: &Tally, holders: &Tally) {
        self.local = local.fraction();
        self.places = places.fraction();
        self.placeholders = holders.fraction();
        self.scored_places = places.total;
        self.scored_placeholders = holders.total;
    }
}

/// Ground truth of a map point: the class of the room containing it.
pub fn truth_at(rooms: &RoomOutlines, setup: ClassSetup, x: f64, y: f64) -> Option<usize> {
    rooms
        .room_at(x, y)
        .and_then(|r| setup.class_of_code(&r.class_code))
}

#[derive(Default)]
struct Tally {
    right: usize,
    total: usize,
}

impl Tally {
    fn add(&mut self, truth: usize, answer: Option<usize>) {
        self.total += 1;
        self.right += (answer == Some(truth)) as usize;
    }
    fn fraction(&self) -> Option<f64> {
        (self.total > 0).then(|| self.right as f64 / self.total as f64)
    }
}

fn argmax_name(setup: ClassSetup, d: &BTreeMap<String, f64>) -> Option<usize> {
    d.iter()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .and_then(|(k, _)| setup.index_of_name(k))
}

/// Scores the published map: every node of `graph` with a published value.
pub fn score_online(
    graph: &GraphSnapshot,
    collected: &Collected,
    setup: ClassSetup,
    rooms: &RoomOutlines,
) -> Scores {
    let (mut local, mut places, mut holders) =
        (Tally::default(), Tally::default(), Tally::default());
    let mut s = Scores::default();
    for n in &graph.nodes {
        let Some(sem) = collected.nodes.get(&n.id) else {
            continue;
        };
        let place = n.kind == NodeKind::Place;
        if place {
            s.num_places += 1;
        } else {
            s.num_placeholders += 1;
        }
        let Some(t) = truth_at(rooms, setup, n.x, n.y) else {
            continue;
        };
        if place {
            local.add(t, sem.local.as_ref().and_then(|d| argmax_name(setup, d)));
            places.add(t, argmax_name(setup, &sem.posterior));
        } else {
            holders.add(t, argmax_name(setup, &sem.posterior));
        }
    }
    s.finish(&local, &places, &holders);
    s
}

/// The semantic graph of a published graph: ground truth from `rooms`,
/// place values from `place` on grids raytraced in `map` at each place and
/// at the points of its view ring `ring` (the mean over them, as online).
pub fn offline_graph(
    graph: &GraphSnapshot,
    place: &PlaceModel,
    map: &FloorMap,
    rooms: &RoomOutlines,
    ring: ViewRing,
) -> anyhow::Result<SemanticGraph> {
    let setup = place.setup();
    let grids: Vec<Vec<PolarGrid>> = graph
        .nodes
        .iter()
        .filter(|n| n.kind == NodeKind::Place)
        .map(|n| ring.grids(map, n.x, n.y))
        .collect();
    let refs: Vec<Vec<&PolarGrid>> = grids.iter().map(|v| v.iter().collect()).collect();
    let mut values = place.log_likelihoods_of_views(&refs)?.into_iter();
    graph_with_values(graph, setup, rooms, |n| {
        values
            .next()
            .with_context(|| format!("no place value for place {}", n.id))
    })
}

/// The semantic graph of `graph` with ground truth from `rooms` and each
/// place's values from `values`, called once per place in node order.
fn graph_with_values(
    graph: &GraphSnapshot,
    setup: ClassSetup,
    rooms: &RoomOutlines,
    mut values: impl FnMut(&NodeRecord) -> anyhow::Result<Vec<f64>>,
) -> anyhow::Result<SemanticGraph> {
    let mut g = SemanticGraph::new(setup.num_classes());
    let mut index = BTreeMap::new();
    for n in &graph.nodes {
        let (kind, lv) = match n.kind {
            NodeKind::Place => (GraphKind::Place, Some(values(n)?)),
            _ => (GraphKind::Placeholder, None),
        };
        let class = truth_at(rooms, setup, n.x, n.y).map(|c| c as u32);
        let id = i64::try_from(n.id)?;
        index.insert(n.id, g.add_node(id, kind, class, lv)?);
    }
    for (a, b) in &graph.edges {
        let (Some(&a), Some(&b)) = (index.get(a), index.get(b)) else {
            anyhow::bail!("graph edge {a}-{b} names a missing node");
        };
        g.add_edge(a, b)?;
    }
    Ok(g)
}

/// The semantic graph of a published graph with the place values the
/// services published: ground truth from `rooms`, and for every place the
/// log of its published `local` distribution. That is its place value up
/// to a constant per node, which no marginal or MPE of a TopoNet or the
/// MRF depends on. A probability published as 0 enters as
/// `ln(f64::MIN_POSITIVE)`. Scored offline (fresh decompositions), it
/// separates what the online values cost from what the aggregator's grown
/// decompositions cost.
pub fn online_values_graph(
    graph: &GraphSnapshot,
    collected: &Collected,
    setup: ClassSetup,
    rooms: &RoomOutlines,
) -> anyhow::Result<SemanticGraph> {
    graph_with_values(graph, setup, rooms, |n| {
        let local = collected
            .nodes
            .get(&n.id)
            .and_then(|s| s.local.as_ref())
            .with_context(|| format!("place {} has no published local values", n.id))?;
        setup
            .classes()
            .iter()
            .map(|c| {
                let p = local.get(*c).copied().with_context(|| {
                    format!(
                        "place {}: the published local values have no class {c}",
                        n.id
                    )
                })?;
                Ok(p.max(f64::MIN_POSITIVE).ln())
            })
            .collect()
    })
}

/// The test-time knobs `toponet eval` calibrates, as the aggregator applies
/// them (`toponet_aggregator::Config`); the default (1, 1) is the model
/// exactly as trained.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Calibration {
    /// Multiplies every place's likelihoods before inference.
    pub place_value_scale: f64,
    /// Mixes the marginals over decompositions by `P(x | d)^T`.
    pub decomposition_temperature: f64,
    /// How the decompositions' marginals are combined under those weights.
    pub decomposition_pooling: Pooling,
    /// Rounds of context propagation between the parts (log-linear pooling).
    pub context_rounds: usize,
    /// Damping of the context messages between rounds.
    pub context_damping: f64,
}

impl Default for Calibration {
    fn default() -> Self {
        Calibration {
            place_value_scale: 1.0,
            decomposition_temperature: 1.0,
            decomposition_pooling: Pooling::Linear,
            context_rounds: 1,
            context_damping: 0.5,
        }
    }
}

/// Scores the offline model on a semantic graph whose classes are the
/// ground truth: local argmax, and TopoNet marginals over `decompositions`
/// decompositions drawn from `seed`.
pub fn score_offline(
    g: &SemanticGraph,
    topo: &TopoNet,
    decompositions: usize,
    seed: u64,
    calibration: Calibration,
) -> anyhow::Result<Scores> {
    let scaled = g.scaled(calibration.place_value_scale)?;
    let inst = topo.instantiate(&scaled, decompositions, seed)?;
    let pred = topo
        .infer_propagated(
            &scaled,
            &inst,
            InferenceRequest::MARGINALS,
            calibration.decomposition_temperature,
            calibration.decomposition_pooling,
            calibration.context_rounds,
            calibration.context_damping,
        )?
        .argmax();
    let (mut local, mut places, mut holders) =
        (Tally::default(), Tally::default(), Tally::default());
    let mut s = Scores::default();
    for (i, (n, p)) in g.nodes().iter().zip(&pred).enumerate() {
        let place = n.kind == GraphKind::Place;
        if place {
            s.num_places += 1;
        } else {
            s.num_placeholders += 1;
        }
        let Some(t) = n.class.map(|c| c as usize) else {
            continue;
        };
        if place {
            local.add(t, Some(toponet_model::metrics::argmax(g.log_values(i))));
            places.add(t, Some(*p));
        } else {
            holders.add(t, Some(*p));
        }
    }
    s.finish(&local, &places, &holders);
    Ok(s)
}
