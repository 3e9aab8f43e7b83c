//! The aggregator's map state, free of Zenoh: the growing semantic graph,
//! its N decompositions (extended, not redone, as the graph grows), a cache
//! of part results by content, and the step from part results to the
//! published per-node semantics.
//!
//! One update is [`MapState::plan`] (which parts are not cached, as one
//! batch per template) then [`MapState::complete`] with their results. A
//! part's cache key is its template and the exact bits of its nodes' place
//! values, so a part is evaluated again only when its nodes or their
//! likelihoods change, and the answer equals a from-scratch evaluation of
//! the same decompositions.

use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use toponet_mapping::ClassSetup;
use toponet_model::decompose::{Decomposition, decompose};
use toponet_model::error::ModelError;
use toponet_model::graph::{NodeKind as GraphKind, SemanticGraph};
use toponet_model::instantiate::{
    InferenceRequest, Instantiation, MapInference, PartJob, Pooling, Propagation,
};
use toponet_model::template::Template;
use toponet_model::template_spn::{PartBatch, PartOutputs, PartResults};
use toponet_proto::{
    ClassDistribution, GraphDelta, GraphNode, GraphSnapshot, GraphView, NodeKind, NodeRecord,
    NodeSemantics, Novelty,
};

/// What the aggregator knows of a node besides its place values.
#[derive(Clone, Debug, PartialEq)]
pub struct NodeInfo {
    /// Node id.
    pub id: u64,
    /// Place or placeholder.
    pub kind: NodeKind,
    /// Position (m).
    pub x: f64,
    /// Position (m).
    pub y: f64,
    /// Stamp (s) of its newest change or observation.
    pub stamp: f64,
    /// `log P(x | y = c)`, once the place-worker has sent it.
    pub likelihoods: Option<Vec<f64>>,
}

/// A part's cached results.
#[derive(Clone, Debug, PartialEq)]
struct Cached {
    log_value: f64,
    clamped: Vec<f64>,
    mpe_log_value: f64,
    mpe: Vec<u32>,
}

type PartKey = (u8, Vec<u64>);

/// Most likelihoods kept for nodes that are not places yet (they arrive a
/// moment before the delta that makes the node a place).
pub const MAX_PENDING: usize = 4096;

/// The parts one update must evaluate, per template, and how to put the
/// answers back together.
#[derive(Debug)]
pub struct Plan {
    inst: Instantiation,
    jobs: Vec<PartJob>,
    keys: Vec<Vec<PartKey>>,
    /// One batch per template of the parts not in the cache (possibly none).
    pub requests: Vec<PartBatch>,
    request_keys: Vec<Vec<PartKey>>,
    /// Where context propagation stands: `None` in the first round.
    rounds: Option<Rounds>,
    /// The keys of this update's earlier rounds (kept in the cache).
    earlier: Vec<PartKey>,
}

impl Plan {
    /// The round of context propagation this plan evaluates, from 1.
    pub fn round(&self) -> usize {
        self.rounds
            .as_ref()
            .map_or(1, |r| r.propagation.rounds() + 1)
    }
}

/// Context propagation between rounds.
#[derive(Debug)]
struct Rounds {
    /// The first round's answers (`log P(x)`, MPE, weights).
    first: MapInference,
    propagation: Propagation,
}

/// What [`MapState::complete`] leads to.
#[derive(Debug)]
pub enum Step {
    /// The update's answers.
    Done(MapInference),
    /// Another round of context propagation: evaluate its requests and
    /// complete it in turn.
    Next(Box<Plan>),
}

impl Step {
    /// The answers if this was the last round.
    pub fn done(self) -> Option<MapInference> {
        match self {
            Step::Done(i) => Some(i),
            Step::Next(_) => None,
        }
    }
}

/// Counters of cache use.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CacheStats {
    /// Parts answered from the cache.
    pub hits: u64,
    /// Parts sent for evaluation.
    pub misses: u64,
}

/// The aggregator's state for one robot.
#[derive(Debug)]
pub struct MapState {
    setup: ClassSetup,
    templates: Vec<Template>,
    num_decompositions: usize,
    seed: u64,
    rngs: Vec<ChaCha8Rng>,
    nodes: Vec<NodeInfo>,
    index: HashMap<u64, usize>,
    edges: Vec<(u64, u64)>,
    graph: SemanticGraph,
    decompositions: Vec<Decomposition>,
    cache: HashMap<PartKey, Cached>,
    /// Likelihoods waiting for their node to be a place: values, stamp and
    /// arrival number (the oldest goes first past [`MAX_PENDING`]).
    pending: HashMap<u64, (Vec<f64>, f64, u64)>,
    /// `(arrival, id)` of the waiting ones, oldest first; an entry whose
    /// id has gone, or come again later, is stale and skipped.
    pending_order: VecDeque<(u64, u64)>,
    arrivals: u64,
    /// Waiting likelihoods pushed out by newer ones since last taken.
    evicted: u64,
    /// The graph followed (the mapper's epoch of it; 0: none yet).
    graph_epoch: u64,
    seq: u64,
    stamp: f64,
    stats: CacheStats,
    /// Place-value scale applied to incoming likelihoods (see
    /// [`MapState::with_calibration`]).
    scale: f64,
    /// Decomposition temperature of the marginals.
    temperature: f64,
    /// How the decompositions' marginals are combined.
    pooling: Pooling,
    /// Rounds of context propagation (log-linear pooling) and their damping.
    context_rounds: usize,
    context_damping: f64,
}

impl MapState {
    /// An empty map over `setup`'s classes, decomposed `n` ways with
    /// `templates` (largest first), reproducibly from `seed`.
    pub fn new(setup: ClassSetup, templates: &[Template], n: usize, seed: u64) -> Self {
        MapState {
            setup,
            templates: templates.to_vec(),
            num_decompositions: n.max(1),
            seed,
            rngs: Vec::new(),
            nodes: Vec::new(),
            index: HashMap::new(),
            edges: Vec::new(),
            graph: SemanticGraph::new(setup.num_classes()),
            decompositions: Vec::new(),
            cache: HashMap::new(),
            pending: HashMap::new(),
            pending_order: VecDeque::new(),
            arrivals: 0,
            evicted: 0,
            graph_epoch: 0,
            seq: 0,
            stamp: 0.0,
            stats: CacheStats::default(),
            scale: 1.0,
            temperature: 1.0,
            pooling: Pooling::Linear,
            context_rounds: 1,
            context_damping: 0.5,
        }
    }

    /// The same state with the test-time knobs `toponet eval` calibrates:
    /// every place's likelihoods are multiplied by `scale` before the model
    /// sees them (published `local` distributions stay as the place model
    /// gave them), and marginals mix the decompositions at `temperature`,
    /// combined by `pooling` (1, 1 and linear: the model exactly as trained).
    pub fn with_calibration(
        mut self,
        scale: f64,
        temperature: f64,
        pooling: Pooling,
    ) -> Result<Self, String> {
        if !(scale.is_finite() && scale > 0.0) {
            return Err(format!(
                "place-value scale {scale} is not a finite number > 0"
            ));
        }
        if !(temperature.is_finite() && temperature >= 0.0) {
            return Err(format!(
                "decomposition temperature {temperature} is not a finite number >= 0"
            ));
        }
        self.scale = scale;
        self.temperature = temperature;
        self.pooling = pooling;
        Ok(self)
    }

    /// The same state with `rounds` rounds of context propagation between
    /// the parts, damped by `damping` (as `TopoNet::infer_propagated`; more
    /// than one round needs log-linear pooling, set by
    /// [`MapState::with_calibration`] first). Every round past the first is
    /// one more evaluation of every part by the workers:
    /// [`MapState::complete`] answers [`Step::Next`] until the last.
    pub fn with_propagation(mut self, rounds: usize, damping: f64) -> Result<Self, String> {
        if rounds == 0 {
            return Err("context propagation needs at least one round".into());
        }
        if rounds > 1 && self.pooling != Pooling::LogLinear {
            return Err(format!(
                "{rounds} rounds of context propagation need log-linear pooling, not {}",
                self.pooling
            ));
        }
        if !(0.0..1.0).contains(&damping) {
            return Err(format!("context damping {damping} is outside [0, 1)"));
        }
        self.context_rounds = rounds;
        self.context_damping = damping;
        Ok(self)
    }

    /// Last graph delta applied.
    pub fn seq(&self) -> u64 {
        self.seq
    }

    /// The graph followed: the epoch of the deltas and snapshot applied (0
    /// before any).
    pub fn graph_epoch(&self) -> u64 {
        self.graph_epoch
    }

    /// Forgets the graph followed, with everything learnt of it (nodes,
    /// decompositions, likelihoods, those waiting for their nodes, cached
    /// parts), and follows graph `graph_epoch` from its first delta: the
    /// topo-mapper began a new graph. Settings and counters are kept.
    pub fn begin_graph(&mut self, graph_epoch: u64) {
        *self = self.blank(graph_epoch);
    }

    /// An empty state following graph `graph_epoch`, with this one's
    /// settings and counters.
    fn blank(&self, graph_epoch: u64) -> MapState {
        MapState {
            stats: self.stats,
            scale: self.scale,
            temperature: self.temperature,
            pooling: self.pooling,
            context_rounds: self.context_rounds,
            context_damping: self.context_damping,
            graph_epoch,
            ..MapState::new(
                self.setup,
                &self.templates,
                self.num_decompositions,
                self.seed,
            )
        }
    }

    /// The nodes in arrival order (graph index order).
    pub fn nodes(&self) -> &[NodeInfo] {
        &self.nodes
    }

    /// The semantic graph the model sees.
    pub fn graph(&self) -> &SemanticGraph {
        &self.graph
    }

    /// The current decompositions.
    pub fn decompositions(&self) -> &[Decomposition] {
        &self.decompositions
    }

    /// Cache use so far.
    pub fn cache_stats(&self) -> CacheStats {
        self.stats
    }

    /// Applies the next delta (its `seq` must follow the last one, in the
    /// graph followed; the first delta of a state that follows none makes
    /// it follow the delta's graph): adds nodes and edges, promotes
    /// placeholders, and extends every decomposition over the new nodes.
    pub fn apply_delta(&mut self, delta: &GraphDelta) -> Result<(), String> {
        if toponet_proto::follow(self.graph_epoch, delta.graph_epoch)
            == toponet_proto::Follow::Other
        {
            return Err(format!(
                "delta {} of graph {:016x}, not of {:016x}",
                delta.seq, delta.graph_epoch, self.graph_epoch
            ));
        }
        if Some(delta.seq) != self.seq.checked_add(1) {
            return Err(format!("delta {} after {}", delta.seq, self.seq));
        }
        if !delta.removed.is_empty() {
            return Err("node removal needs a snapshot".into());
        }
        self.apply(&delta.nodes, &delta.edges)?;
        self.graph_epoch = delta.graph_epoch;
        self.seq = delta.seq;
        self.stamp = self.stamp.max(delta.stamp);
        Ok(())
    }

    /// Replaces everything by a snapshot (after a gap); decompositions are
    /// made afresh. Known likelihoods are kept, and so is every setting
    /// (calibration, context propagation), so a reset state answers as a
    /// state that saw the same map delta by delta would. A snapshot of
    /// another graph than the one followed keeps no likelihoods and no
    /// cached parts: the state follows its graph. A snapshot that does not
    /// apply leaves the state as it was.
    pub fn reset(&mut self, snapshot: &GraphSnapshot) -> Result<(), String> {
        let same_graph = snapshot.graph_epoch == self.graph_epoch;
        let mut known: HashMap<u64, (Vec<f64>, f64, u64)> = HashMap::new();
        if same_graph {
            known.clone_from(&self.pending);
            for n in &self.nodes {
                if let Some(l) = &n.likelihoods {
                    known.insert(n.id, (l.clone(), n.stamp, 0));
                }
            }
        }
        // Fresh graph and decompositions; settings, part cache and counters kept.
        let mut fresh = MapState {
            cache: std::mem::take(&mut self.cache),
            pending_order: {
                let mut order: Vec<(u64, u64)> = known.iter().map(|(&id, p)| (p.2, id)).collect();
                order.sort_unstable();
                order.into()
            },
            pending: known,
            arrivals: self.arrivals,
            ..self.blank(snapshot.graph_epoch)
        };
        if let Err(e) = fresh.apply(&snapshot.nodes, &snapshot.edges) {
            self.cache = fresh.cache;
            return Err(e);
        }
        if !same_graph {
            fresh.cache.clear();
        }
        fresh.seq = snapshot.seq;
        fresh.stamp = snapshot.stamp;
        *self = fresh;
        Ok(())
    }

    fn apply(&mut self, nodes: &[NodeRecord], edges: &[(u64, u64)]) -> Result<(), String> {
        // Check before changing anything, so a bad message leaves no trace.
        let incoming: HashSet<u64> = nodes.iter().map(|n| n.id).collect();
        for &(a, b) in edges {
            let known = |id: u64| self.index.contains_key(&id) || incoming.contains(&id);
            if !(known(a) && known(b)) || a == b {
                return Err(format!("edge ({a}, {b}) names an unknown node"));
            }
        }
        for r in nodes {
            let was_place = self
                .index
                .get(&r.id)
                .is_some_and(|&i| self.nodes[i].kind == NodeKind::Place);
            if was_place && r.kind != NodeKind::Place {
                return Err(format!("place {} cannot become a placeholder", r.id));
            }
        }
        let old = self.nodes.len();
        for r in nodes {
            match self.index.get(&r.id).copied() {
                Some(i) => {
                    let n = &mut self.nodes[i];
                    n.kind = r.kind;
                    n.x = r.x;
                    n.y = r.y;
                    n.stamp = n.stamp.max(r.stamp);
                }
                None => {
                    let kind = match r.kind {
                        NodeKind::Place => GraphKind::Place,
                        _ => GraphKind::Placeholder,
                    };
                    let i = self
                        .graph
                        .add_node(r.id as i64, kind, None, None)
                        .map_err(|e| e.to_string())?;
                    self.index.insert(r.id, i);
                    self.nodes.push(NodeInfo {
                        id: r.id,
                        kind: r.kind,
                        x: r.x,
                        y: r.y,
                        stamp: r.stamp,
                        likelihoods: None,
                    });
                }
            }
            if r.kind == NodeKind::Place
                && let Some((lv, stamp, _)) = self.pending.remove(&r.id)
            {
                self.set_likelihoods(r.id, lv, stamp)?;
            }
        }
        for &(a, b) in edges {
            let (Some(&i), Some(&j)) = (self.index.get(&a), self.index.get(&b)) else {
                return Err(format!("edge ({a}, {b}) names an unknown node"));
            };
            self.graph.add_edge(i, j).map_err(|e| e.to_string())?;
            self.edges.push((a, b));
        }
        self.edges.sort_unstable();
        self.edges.dedup();
        self.redecompose(old).map_err(|e| e.to_string())
    }

    fn redecompose(&mut self, old: usize) -> Result<(), ModelError> {
        if self.graph.nodes().is_empty() {
            return Ok(());
        }
        if self.decompositions.is_empty() {
            self.rngs = (0..self.num_decompositions)
                .map(|d| ChaCha8Rng::seed_from_u64(self.seed.wrapping_add(d as u64)))
                .collect();
            self.decompositions = self
                .rngs
                .iter_mut()
                .map(|rng| decompose(&self.graph, &self.templates, rng))
                .collect();
        } else if self.nodes.len() > old {
            for (d, rng) in self.decompositions.iter_mut().zip(&mut self.rngs) {
                *d = d.extend(&self.graph, &self.templates, rng)?;
            }
        }
        Ok(())
    }

    /// How many waiting likelihoods newer ones pushed out since last asked.
    pub fn take_evicted(&mut self) -> u64 {
        std::mem::take(&mut self.evicted)
    }

    /// Sets a place's likelihoods: `Ok(true)` once applied, `Ok(false)`
    /// if kept until a delta makes node `id` a place (it is not known yet,
    /// or still a placeholder: only places carry observations).
    pub fn set_likelihoods(&mut self, id: u64, lv: Vec<f64>, stamp: f64) -> Result<bool, String> {
        if lv.len() != self.setup.num_classes() {
            return Err(format!(
                "place {id}: {} class likelihoods, the TopoNet has {} classes (is the \
                 place-worker's model for another class setup than the aggregator's?)",
                lv.len(),
                self.setup.num_classes()
            ));
        }
        let place = self
            .index
            .get(&id)
            .copied()
            .filter(|&i| self.nodes[i].kind == NodeKind::Place);
        let Some(i) = place else {
            // Full: the oldest waiting goes (likelihoods for ids no delta
            // names would otherwise keep every later one out for good; a
            // real one pushed out is asked for again by the repair).
            if self.pending.len() >= MAX_PENDING && !self.pending.contains_key(&id) {
                while let Some((arrival, oldest)) = self.pending_order.pop_front() {
                    if self.pending.get(&oldest).is_some_and(|p| p.2 == arrival) {
                        self.pending.remove(&oldest);
                        self.evicted += 1;
                        break;
                    }
                }
            }
            self.arrivals += 1;
            self.pending.insert(id, (lv, stamp, self.arrivals));
            self.pending_order.push_back((self.arrivals, id));
            if self.pending_order.len() > 2 * MAX_PENDING {
                let pending = &self.pending;
                self.pending_order
                    .retain(|(arrival, id)| pending.get(id).is_some_and(|p| p.2 == *arrival));
            }
            return Ok(false);
        };
        let scaled = lv.iter().map(|v| v * self.scale).collect();
        self.graph
            .set_log_values(i, Some(scaled))
            .map_err(|e| e.to_string())?;
        let n = &mut self.nodes[i];
        n.likelihoods = Some(lv);
        n.stamp = n.stamp.max(stamp);
        Ok(true)
    }

    /// The parts of the current decompositions whose results are not cached.
    pub fn plan(&self) -> Result<Option<Plan>, ModelError> {
        if self.decompositions.is_empty() {
            return Ok(None);
        }
        let inst = Instantiation::new(&self.decompositions)?;
        let jobs = inst.jobs(&self.graph, false, PartOutputs::ALL)?;
        Ok(Some(self.plan_jobs(inst, jobs)))
    }

    /// The plan of `jobs`: their parts not in the cache.
    fn plan_jobs(&self, inst: Instantiation, jobs: Vec<PartJob>) -> Plan {
        let c = self.setup.num_classes();
        let mut keys = Vec::with_capacity(jobs.len());
        let mut requests = Vec::new();
        let mut request_keys = Vec::new();
        for job in &jobs {
            let t = job.batch.template;
            let per = t.size() * c;
            let mut job_keys = Vec::with_capacity(job.part_ids.len());
            let mut missing = PartBatch {
                template: t,
                num_classes: c as u32,
                log_values: Vec::new(),
                clamps: Vec::new(),
                outputs: PartOutputs::ALL,
            };
            let mut missing_keys = Vec::new();
            let mut asked: HashSet<PartKey> = HashSet::new();
            for j in 0..job.part_ids.len() {
                let values = &job.batch.log_values[j * per..(j + 1) * per];
                let key = (
                    t.code(),
                    values.iter().map(|v| v.to_bits()).collect::<Vec<u64>>(),
                );
                if !self.cache.contains_key(&key) && asked.insert(key.clone()) {
                    missing.log_values.extend_from_slice(values);
                    missing_keys.push(key.clone());
                }
                job_keys.push(key);
            }
            if !missing_keys.is_empty() {
                requests.push(missing);
                request_keys.push(missing_keys);
            }
            keys.push(job_keys);
        }
        Plan {
            inst,
            jobs,
            keys,
            requests,
            request_keys,
            rounds: None,
            earlier: Vec::new(),
        }
    }

    /// Finishes a round of an update: caches `results` (one per
    /// `plan.requests`, in order) and aggregates every part into the
    /// map-level answers, or into the next round of context propagation.
    pub fn complete(&mut self, plan: Plan, results: &[PartResults]) -> Result<Step, ModelError> {
        if results.len() != plan.requests.len() {
            return Err(ModelError::Mismatch(format!(
                "{} results for {} requests",
                results.len(),
                plan.requests.len()
            )));
        }
        for ((req, keys), res) in plan.requests.iter().zip(&plan.request_keys).zip(results) {
            let n = req.template.size();
            let c = req.num_classes as usize;
            let m = keys.len();
            let fits = res.log_value.len() == m
                && res.log_clamped.len() == m * n * c
                && res.mpe_log_value.len() == m
                && res.mpe_assignment.len() == m * n;
            if !fits {
                return Err(ModelError::Mismatch(format!(
                    "results of a {} request do not fit it",
                    req.template
                )));
            }
            for (j, key) in keys.iter().enumerate() {
                self.cache.insert(
                    key.clone(),
                    Cached {
                        log_value: res.log_value[j],
                        clamped: res.log_clamped[j * n * c..(j + 1) * n * c].to_vec(),
                        mpe_log_value: res.mpe_log_value[j],
                        mpe: res.mpe_assignment[j * n..(j + 1) * n].to_vec(),
                    },
                );
            }
            self.stats.misses += m as u64;
        }
        let mut full = Vec::with_capacity(plan.jobs.len());
        for keys in &plan.keys {
            let mut r = PartResults {
                log_value: Vec::with_capacity(keys.len()),
                log_clamped: Vec::new(),
                mpe_log_value: Vec::with_capacity(keys.len()),
                mpe_assignment: Vec::new(),
            };
            for key in keys {
                let cached = self
                    .cache
                    .get(key)
                    .ok_or_else(|| ModelError::Mismatch("a part has no result".into()))?;
                r.log_value.push(cached.log_value);
                r.log_clamped.extend_from_slice(&cached.clamped);
                r.mpe_log_value.push(cached.mpe_log_value);
                r.mpe_assignment.extend_from_slice(&cached.mpe);
            }
            full.push(r);
        }
        let total: u64 = plan.keys.iter().map(|k| k.len() as u64).sum();
        let asked: u64 = plan.request_keys.iter().map(|k| k.len() as u64).sum();
        self.stats.hits += total - asked;
        let pairs: Vec<(&PartJob, &PartResults)> = plan.jobs.iter().zip(&full).collect();
        let mut rounds = match plan.rounds {
            None => {
                let first = plan.inst.aggregate_pooled(
                    self.setup.num_classes(),
                    &pairs,
                    InferenceRequest::ALL,
                    self.temperature,
                    self.pooling,
                )?;
                if self.context_rounds == 1 {
                    self.keep_only(&plan.keys, &plan.earlier);
                    return Ok(Step::Done(first));
                }
                let propagation = Propagation::new(
                    &plan.inst,
                    &self.graph,
                    &first.log_decomposition_weights,
                    self.temperature,
                    self.context_damping,
                )?;
                Rounds { first, propagation }
            }
            Some(r) => r,
        };
        rounds.propagation.absorb(&plan.inst, &self.graph, &pairs)?;
        let mut earlier = plan.earlier;
        earlier.extend(plan.keys.into_iter().flatten());
        if rounds.propagation.rounds() >= self.context_rounds {
            self.keep_only(&[], &earlier);
            return Ok(Step::Done(MapInference {
                marginals: rounds.propagation.marginals().to_vec(),
                ..rounds.first
            }));
        }
        // Later rounds ask for MPEs too, so that every cached entry is whole.
        let jobs = rounds
            .propagation
            .jobs(&plan.inst, &self.graph, false, PartOutputs::ALL)?;
        let mut next = self.plan_jobs(plan.inst, jobs);
        next.rounds = Some(rounds);
        next.earlier = earlier;
        Ok(Step::Next(Box::new(next)))
    }

    /// Drops every cached part this update did not use.
    fn keep_only(&mut self, keys: &[Vec<PartKey>], earlier: &[PartKey]) {
        let used: HashSet<&PartKey> = keys.iter().flatten().chain(earlier).collect();
        self.cache.retain(|k, _| used.contains(k));
    }

    /// The public semantics of every node under `inference`.
    pub fn semantics(&self, inference: &MapInference) -> Vec<NodeSemantics> {
        let names = self.setup.classes();
        let dist = |p: &[f64]| -> ClassDistribution {
            names
                .iter()
                .zip(p)
                .map(|(n, &v)| (n.to_string(), v))
                .collect()
        };
        self.nodes
            .iter()
            .enumerate()
            .map(|(i, n)| {
                let posterior = dist(inference.marginal(i));
                let mpe = inference
                    .mpe
                    .as_ref()
                    .and_then(|m| m.assignment.get(i))
                    .and_then(|&k| names.get(k as usize))
                    .unwrap_or(&names[0])
                    .to_string();
                let local = n.likelihoods.as_ref().map(|lv| dist(&softmax(lv)));
                NodeSemantics::new(n.id, n.kind, n.x, n.y, posterior, mpe, local, n.stamp)
            })
            .collect()
    }

    /// Novelty: `log P(x_explored)` of the map, and its ratio per place to
    /// independent places (`toponet_model::novelty`).
    pub fn novelty(&self, inference: &MapInference, threshold: Option<f64>) -> Novelty {
        let places = self
            .nodes
            .iter()
            .filter(|n| n.likelihoods.is_some())
            .count();
        Novelty::new(
            self.stamp_of_newest(),
            inference.log_likelihood,
            self.graph.log_reference_likelihood(),
            places as u64,
            threshold,
        )
    }

    /// The graph as published.
    pub fn graph_view(&self) -> GraphView {
        let nodes = self
            .nodes
            .iter()
            .map(|n| GraphNode::new(n.id, n.kind, n.x, n.y))
            .collect();
        GraphView::new(self.stamp_of_newest(), nodes, self.edges.clone())
    }

    fn stamp_of_newest(&self) -> f64 {
        self.nodes
            .iter()
            .map(|n| n.stamp)
            .fold(self.stamp, f64::max)
    }

    /// Node ids by graph index.
    pub fn ids(&self) -> BTreeMap<usize, u64> {
        self.nodes
            .iter()
            .enumerate()
            .map(|(i, n)| (i, n.id))
            .collect()
    }
}

/// `exp(lv - logsumexp(lv))`: the class posterior of a place under a uniform prior.
pub fn softmax(lv: &[f64]) -> Vec<f64> {
    let m = lv.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if m == f64::NEG_INFINITY {
        return vec![1.0 / lv.len().max(1) as f64; lv.len()];
    }
    let e: Vec<f64> = lv.iter().map(|v| (v - m).exp()).collect();
    let s: f64 = e.iter().sum();
    e.into_iter().map(|v| v / s).collect()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rand::Rng;
    use toponet_model::graph::Adjacency;
    use toponet_model::template_spn::{TemplateTrainConfig, evaluate_parts};
    use toponet_model::topo::{TopoNet, TopoNetConfig};
    use toponet_spn::learn::EmConfig;

    /// A small TopoNet trained from a seed on a random labelled grid graph.
    pub(crate) fn tiny_model(c: usize, seed: u64) -> TopoNet {
        tiny_model_with_prior(c, seed, 0.5)
    }

    /// [`tiny_model`] with EM smoothing `prior` (0: the class combinations
    /// its training parts never show get weights of 0).
    pub(crate) fn tiny_model_with_prior(c: usize, seed: u64, prior: f64) -> TopoNet {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut g = SemanticGraph::new(c);
        let side = 6;
        for i in 0..side * side {
            let class = (i / side * c / side) as u32;
            let lv: Vec<f64> = (0..c)
                .map(|k| if k as u32 == class { -1.0 } else { -3.0 } + rng.random_range(-0.5..0.5))
                .collect();
            g.add_node(i as i64, GraphKind::Place, Some(class), Some(lv))
                .unwrap();
        }
        for i in 0..side {
            for j in 0..side {
                if i + 1 < side {
                    g.add_edge(i * side + j, (i + 1) * side + j).unwrap();
                }
                if j + 1 < side {
                    g.add_edge(i * side + j, i * side + j + 1).unwrap();
                }
            }
        }
        let cfg = TopoNetConfig {
            train_decompositions: 3,
            decompositions: 5,
            train: TemplateTrainConfig {
                em: EmConfig {
                    iterations: 3,
                    prior,
                },
                seed,
            },
            ..TopoNetConfig::default()
        };
        TopoNet::train(&[g], &cfg).unwrap()
    }

    fn evaluate_locally(model: &TopoNet, plan: &Plan) -> Vec<PartResults> {
        plan.requests
            .iter()
            .map(|b| evaluate_parts(model.spn(b.template).unwrap(), b).unwrap())
            .collect()
    }

    /// The graph of the tests' deltas.
    pub(crate) const GRAPH: u64 = 0x5eed;

    /// A path that grows by one place (and a placeholder beside it) per delta.
    fn delta(seq: u64) -> GraphDelta {
        let place = 2 * seq - 1;
        let ph = 2 * seq;
        let mut edges = vec![(place, ph)];
        if seq > 1 {
            edges.push((place - 2, place));
        }
        GraphDelta::new(
            GRAPH,
            seq,
            seq as f64,
            vec![
                NodeRecord::new(
                    place,
                    NodeKind::Place,
                    seq as f64,
                    0.0,
                    seq as f64,
                    Some(vec![2; 1176]),
                ),
                NodeRecord::new(ph, NodeKind::Placeholder, seq as f64, 0.8, seq as f64, None),
            ],
            Vec::new(),
            edges,
        )
    }

    #[test]
    fn incremental_updates_equal_a_from_scratch_evaluation() {
        let setup = ClassSetup::Six;
        let model = tiny_model(6, 3);
        let mut state = MapState::new(setup, model.templates(), 8, 11);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut evaluated_total = 0u64;
        for seq in 1..=12 {
            state.apply_delta(&delta(seq)).unwrap();
            let lv: Vec<f64> = (0..6).map(|_| rng.random_range(-6.0..-0.5)).collect();
            state.set_likelihoods(2 * seq - 1, lv, seq as f64).unwrap();
            let plan = state.plan().unwrap().unwrap();
            evaluated_total += plan.requests.iter().map(|r| r.len() as u64).sum::<u64>();
            let results = evaluate_locally(&model, &plan);
            let online = state.complete(plan, &results).unwrap().done().unwrap();
            let inst = Instantiation::new(state.decompositions()).unwrap();
            let scratch = model
                .infer(state.graph(), &inst, InferenceRequest::ALL)
                .unwrap();
            assert!(
                (online.log_likelihood - scratch.log_likelihood).abs() < 1e-9,
                "step {seq}"
            );
            assert_eq!(online.marginals.len(), scratch.marginals.len());
            for (a, b) in online.marginals.iter().zip(&scratch.marginals) {
                assert!((a - b).abs() < 1e-9, "step {seq}: {a} vs {b}");
            }
            assert_eq!(
                online.mpe.as_ref().map(|m| &m.assignment),
                scratch.mpe.as_ref().map(|m| &m.assignment)
            );
            let sem = state.semantics(&online);
            assert_eq!(sem.len(), 2 * seq as usize, "every node has a result");
            for s in &sem {
                assert!((s.posterior.values().sum::<f64>() - 1.0).abs() < 1e-9);
                assert_eq!(s.local.is_some(), s.kind == NodeKind::Place);
            }
        }
        let stats = state.cache_stats();
        assert!(stats.hits > 0, "later updates reuse cached parts");
        assert_eq!(stats.misses, evaluated_total);
        // A likelihood change alone re-evaluates only the parts holding that node.
        state.set_likelihoods(1, vec![-1.0; 6], 20.0).unwrap();
        let plan = state.plan().unwrap().unwrap();
        let asked: usize = plan.requests.iter().map(|r| r.len()).sum();
        let containing: HashSet<Vec<usize>> = state
            .decompositions()
            .iter()
            .flat_map(|d| {
                d.parts()
                    .iter()
                    .filter(|p| p.nodes.contains(&0))
                    .map(|p| p.nodes.clone())
            })
            .collect();
        assert!(
            asked <= containing.len(),
            "{asked} parts asked, {} hold node 0",
            containing.len()
        );
        assert!(asked > 0);
    }

    #[test]
    fn a_calibrated_state_answers_like_the_offline_calibrated_model() {
        let setup = ClassSetup::Six;
        // Classes in runs along a path: parts learn that neighbours agree,
        // so decompositions differ in likelihood and the temperature matters.
        let mut train = SemanticGraph::new(6);
        for i in 0..60 {
            let class = (i / 5 % 6) as u32;
            let lv = (0..6)
                .map(|k| if k == class { -1.0 } else { -2.0 })
                .collect();
            train
                .add_node(i as i64, GraphKind::Place, Some(class), Some(lv))
                .unwrap();
            if i > 0 {
                train.add_edge(i - 1, i).unwrap();
            }
        }
        let cfg = TopoNetConfig {
            train_decompositions: 4,
            ..TopoNetConfig::default()
        };
        let model = TopoNet::train(&[train], &cfg).unwrap();
        let (scale, temp, pooling) = (0.5, 0.0, Pooling::LogLinear);
        let mut state = MapState::new(setup, model.templates(), 8, 11)
            .with_calibration(scale, temp, pooling)
            .unwrap();
        // One delta with a path of 12 places, so the decompositions differ.
        let nodes: Vec<NodeRecord> = (1..=12u64)
            .map(|id| {
                NodeRecord::new(
                    id,
                    NodeKind::Place,
                    id as f64,
                    0.0,
                    1.0,
                    Some(vec![2; 1176]),
                )
            })
            .collect();
        let edges: Vec<(u64, u64)> = (1..12u64).map(|id| (id, id + 1)).collect();
        state
            .apply_delta(&GraphDelta::new(GRAPH, 1, 1.0, nodes, Vec::new(), edges))
            .unwrap();
        let mut raw = SemanticGraph::new(6);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for id in 1..=12u64 {
            let lv: Vec<f64> = (0..6).map(|_| rng.random_range(-9.0..-0.5)).collect();
            state.set_likelihoods(id, lv.clone(), 1.0).unwrap();
            raw.add_node(id as i64, GraphKind::Place, None, Some(lv))
                .unwrap();
        }
        // The published local distributions stay the place model's own.
        let lv0 = state.nodes()[0].likelihoods.clone().unwrap();
        assert_eq!(Some(lv0.as_slice()), raw.node(0).log_values.as_deref());
        let plan = state.plan().unwrap().unwrap();
        let results = evaluate_locally(&model, &plan);
        let online = state.complete(plan, &results).unwrap().done().unwrap();
        // The model sees the scaled values and pools at the temperature.
        let scaled = raw.scaled(scale).unwrap();
        for i in 0..scaled.len() {
            assert_eq!(state.graph().log_values(i), scaled.log_values(i));
        }
        let inst = Instantiation::new(state.decompositions()).unwrap();
        let offline = model
            .infer_pooled(state.graph(), &inst, InferenceRequest::ALL, temp, pooling)
            .unwrap();
        for (a, b) in online.marginals.iter().zip(&offline.marginals) {
            assert!((a - b).abs() < 1e-9, "{a} vs {b}");
        }
        let exact = model
            .infer(state.graph(), &inst, InferenceRequest::ALL)
            .unwrap();
        let moved = online
            .marginals
            .iter()
            .zip(&exact.marginals)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(moved > 1e-6, "the knobs change the marginals");
        // Novelty: the ratio to independent places of the scaled evidence.
        let n = state.novelty(&online, Some(0.0));
        let want = (online.log_likelihood - scaled.log_reference_likelihood()) / 12.0;
        assert!((n.structure_per_place - want).abs() < 1e-9);
        assert_eq!(n.novel, Some(want < 0.0));
        assert!(
            MapState::new(setup, model.templates(), 8, 11)
                .with_calibration(0.0, 1.0, Pooling::Linear)
                .is_err()
        );
        assert!(
            MapState::new(setup, model.templates(), 8, 11)
                .with_calibration(1.0, f64::NAN, Pooling::Linear)
                .is_err()
        );
    }

    #[test]
    fn bad_input_is_refused_without_harm() {
        let model = tiny_model(6, 1);
        let mut state = MapState::new(ClassSetup::Six, model.templates(), 4, 1);
        assert!(state.apply_delta(&delta(2)).is_err(), "a gap");
        state.apply_delta(&delta(1)).unwrap();
        assert!(state.set_likelihoods(1, vec![0.0; 5], 0.0).is_err());
        let mut bad = delta(2);
        bad.edges.push((3, 99));
        assert!(state.apply_delta(&bad).is_err());
        // Likelihoods for a node not seen yet wait for it.
        state.set_likelihoods(3, vec![-1.0; 6], 2.0).unwrap();
        let mut s2 = MapState::new(ClassSetup::Six, model.templates(), 4, 1);
        s2.apply_delta(&delta(1)).unwrap();
        s2.set_likelihoods(3, vec![-1.0; 6], 2.0).unwrap();
        s2.apply_delta(&delta(2)).unwrap();
        assert!(s2.nodes()[2].likelihoods.is_some());
        assert_eq!(softmax(&[0.0, 0.0]), vec![0.5, 0.5]);
    }

    #[test]
    fn placeholders_get_no_observation_and_places_stay_places() {
        let model = tiny_model(6, 1);
        let mut state = MapState::new(ClassSetup::Six, model.templates(), 4, 1);
        state.apply_delta(&delta(1)).unwrap();
        // Node 2 is a placeholder: its values wait for it to become a place.
        assert_eq!(state.set_likelihoods(2, vec![-1.0; 6], 1.0), Ok(false));
        assert!(state.nodes()[1].likelihoods.is_none());
        assert!(state.graph().node(1).log_values.is_none());
        let mut promote = delta(2);
        promote.nodes.push(NodeRecord::new(
            2,
            NodeKind::Place,
            1.0,
            0.8,
            2.0,
            Some(vec![2; 1176]),
        ));
        state.apply_delta(&promote).unwrap();
        assert_eq!(state.nodes()[1].likelihoods, Some(vec![-1.0; 6]));
        // A place cannot turn back into a placeholder; nothing changes.
        let mut demote = delta(3);
        demote.nodes.push(NodeRecord::new(
            1,
            NodeKind::Placeholder,
            1.0,
            0.0,
            3.0,
            None,
        ));
        let before = state.nodes().len();
        assert!(state.apply_delta(&demote).is_err());
        assert_eq!((state.seq(), state.nodes().len()), (2, before));
        // Values for nodes never seen are kept, but not without bound: past
        // it the oldest goes, counted, so a burst of them for ids no delta
        // names does not keep every later one out.
        for id in 0..MAX_PENDING as u64 {
            state
                .set_likelihoods(1_000 + id, vec![-1.0; 6], 0.0)
                .unwrap();
        }
        assert_eq!(state.take_evicted(), 0);
        assert_eq!(state.set_likelihoods(99_999, vec![-1.0; 6], 0.0), Ok(false));
        assert_eq!(state.take_evicted(), 1);
        assert_eq!(state.pending.len(), MAX_PENDING);
        assert!(!state.pending.contains_key(&1_000), "the oldest went");
        assert!(state.pending.contains_key(&1_001));
        assert!(state.pending.contains_key(&99_999));
        // One sent again is as new as its last arrival: the next oldest goes.
        state.set_likelihoods(1_001, vec![-2.0; 6], 0.0).unwrap();
        state.set_likelihoods(99_998, vec![-1.0; 6], 0.0).unwrap();
        assert_eq!(state.take_evicted(), 1);
        assert!(state.pending.contains_key(&1_001));
        assert!(!state.pending.contains_key(&1_002));
        // However many come, the waiting ones and their order stay bounded.
        for id in 0..5 * MAX_PENDING as u64 {
            state
                .set_likelihoods(50_000 + id % 7, vec![-1.0; 6], 0.0)
                .unwrap();
            state
                .set_likelihoods(200_000 + id, vec![-1.0; 6], 0.0)
                .unwrap();
        }
        assert_eq!(state.pending.len(), MAX_PENDING);
        assert!(state.pending_order.len() <= 2 * MAX_PENDING + 1);
    }

    /// With context propagation the state asks for one more evaluation per
    /// round and ends on the offline `infer_propagated`'s marginals, with
    /// the first round's log P(x) and MPE; an unchanged map asks nothing new.
    #[test]
    fn propagation_rounds_run_through_the_workers_like_offline() {
        let setup = ClassSetup::Six;
        let model = tiny_model(6, 3);
        let (rounds, damping) = (4, 0.5);
        let mut state = MapState::new(setup, model.templates(), 8, 11)
            .with_calibration(1.0, 0.0, Pooling::LogLinear)
            .unwrap()
            .with_propagation(rounds, damping)
            .unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for seq in 1..=6 {
            state.apply_delta(&delta(seq)).unwrap();
            let lv: Vec<f64> = (0..6).map(|_| rng.random_range(-6.0..-0.5)).collect();
            state.set_likelihoods(2 * seq - 1, lv, seq as f64).unwrap();
        }
        let run = |state: &mut MapState| {
            let mut plan = state.plan().unwrap().unwrap();
            let mut seen = Vec::new();
            loop {
                seen.push((
                    plan.round(),
                    plan.requests.iter().map(|r| r.len()).sum::<usize>(),
                ));
                let results = evaluate_locally(&model, &plan);
                match state.complete(plan, &results).unwrap() {
                    Step::Done(i) => return (i, seen),
                    Step::Next(next) => plan = *next,
                }
            }
        };
        // The offline answer on the state's own graph and decompositions.
        let offline_of = |state: &MapState| {
            let inst = Instantiation::new(state.decompositions()).unwrap();
            let offline = model
                .infer_propagated(
                    state.graph(),
                    &inst,
                    InferenceRequest::ALL,
                    0.0,
                    Pooling::LogLinear,
                    rounds,
                    damping,
                )
                .unwrap();
            (inst, offline)
        };
        let (online, seen) = run(&mut state);
        assert_eq!(
            seen.iter().map(|s| s.0).collect::<Vec<_>>(),
            (1..=rounds).collect::<Vec<_>>()
        );
        assert!(
            seen.iter().all(|s| s.1 > 0),
            "every round evaluates parts: {seen:?}"
        );
        let (inst, offline) = offline_of(&state);
        assert!((online.log_likelihood - offline.log_likelihood).abs() < 1e-9);
        assert_eq!(
            online.mpe.as_ref().map(|m| &m.assignment),
            offline.mpe.as_ref().map(|m| &m.assignment)
        );
        for (a, b) in online.marginals.iter().zip(&offline.marginals) {
            assert!((a - b).abs() < 1e-9, "{a} vs {b}");
        }
        let one_round = model
            .infer_pooled(
                state.graph(),
                &inst,
                InferenceRequest::ALL,
                0.0,
                Pooling::LogLinear,
            )
            .unwrap();
        let moved = online
            .marginals
            .iter()
            .zip(&one_round.marginals)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(moved > 1e-6, "the rounds change the marginals");
        // Nothing changed: every round is answered from the cache.
        state
            .set_likelihoods(1, state.nodes()[0].likelihoods.clone().unwrap(), 30.0)
            .unwrap();
        let (again, seen) = run(&mut state);
        assert!(seen.iter().all(|s| s.1 == 0), "{seen:?}");
        assert_eq!(again.marginals, online.marginals);
        // A snapshot that does not apply changes nothing; one that does
        // keeps the propagation settings: all rounds, as offline.
        let (nodes, edges): (Vec<NodeRecord>, Vec<(u64, u64)>) =
            (1..=6).fold((Vec::new(), Vec::new()), |(mut n, mut e), seq| {
                let d = delta(seq);
                n.extend(d.nodes);
                e.extend(d.edges);
                (n, e)
            });
        let mut bad_edges = edges.clone();
        bad_edges.push((1, 99));
        let before = state.nodes().len();
        assert!(
            state
                .reset(&GraphSnapshot::new(GRAPH, 6, 6.0, nodes.clone(), bad_edges))
                .is_err()
        );
        assert_eq!((state.seq(), state.nodes().len()), (6, before));
        state
            .reset(&GraphSnapshot::new(GRAPH, 6, 6.0, nodes, edges))
            .unwrap();
        let (reset, seen) = run(&mut state);
        assert_eq!(
            seen.iter().map(|s| s.0).collect::<Vec<_>>(),
            (1..=rounds).collect::<Vec<_>>()
        );
        let (_, offline) = offline_of(&state);
        for (a, b) in reset.marginals.iter().zip(&offline.marginals) {
            assert!((a - b).abs() < 1e-9, "{a} vs {b}");
        }
        assert!(
            MapState::new(setup, model.templates(), 8, 11)
                .with_propagation(0, 0.5)
                .is_err()
        );
        assert!(
            MapState::new(setup, model.templates(), 8, 11)
                .with_propagation(2, 1.0)
                .is_err()
        );
    }

    #[test]
    fn a_new_graph_of_the_mapper_leaves_nothing_of_the_old_one() {
        let setup = ClassSetup::Six;
        let model = tiny_model(6, 3);
        let mut state = MapState::new(setup, model.templates(), 4, 11);
        assert_eq!(state.graph_epoch(), 0);
        for seq in 1..=4 {
            state.apply_delta(&delta(seq)).unwrap();
            state
                .set_likelihoods(2 * seq - 1, vec![-1.0; 6], 1.0)
                .unwrap();
        }
        assert_eq!(
            state.graph_epoch(),
            GRAPH,
            "follows its first delta's graph"
        );
        // Likelihoods of a node to come wait for it.
        assert!(!state.set_likelihoods(9, vec![-2.0; 6], 1.0).unwrap());
        let before = (state.seq(), state.nodes().to_vec());
        // Delta 5 of another graph does not apply to this one.
        let mut other = delta(5);
        other.graph_epoch = GRAPH + 1;
        let e = state.apply_delta(&other).unwrap_err();
        assert!(e.contains("of graph"), "{e}");
        assert_eq!((state.seq(), state.nodes().to_vec()), before);

        // The mapper began graph GRAPH + 1: its deltas from 1, its ids
        // from 1, at other places.
        state.begin_graph(GRAPH + 1);
        assert_eq!((state.seq(), state.graph_epoch()), (0, GRAPH + 1));
        assert!(state.nodes().is_empty() && state.decompositions().is_empty());
        let new = |seq: u64| {
            let mut d = delta(seq);
            d.graph_epoch = GRAPH + 1;
            for n in &mut d.nodes {
                n.y += 10.0;
            }
            d
        };
        assert!(
            state.apply_delta(&delta(1)).is_err(),
            "a late delta of the old graph"
        );
        state.apply_delta(&new(1)).unwrap();
        state.apply_delta(&new(2)).unwrap();
        let ids: Vec<u64> = state.nodes().iter().map(|n| n.id).collect();
        assert_eq!(ids, [1, 2, 3, 4]);
        assert!(state.nodes().iter().all(|n| n.y >= 10.0), "old positions");
        assert!(
            state.nodes().iter().all(|n| n.likelihoods.is_none()),
            "old likelihoods"
        );
        // Node 9's waiting likelihoods were the old graph's.
        let mut d = new(5);
        d.seq = 3;
        d.edges = vec![(9, 10)];
        state.apply_delta(&d).unwrap();
        assert!(state.nodes().iter().all(|n| n.likelihoods.is_none()));

        // A snapshot of the graph followed keeps its likelihoods; one of
        // another graph keeps none.
        state.set_likelihoods(1, vec![-1.5; 6], 2.0).unwrap();
        let nodes: Vec<NodeRecord> = (1..=2).flat_map(|s| new(s).nodes).collect();
        let edges: Vec<(u64, u64)> = (1..=2).flat_map(|s| new(s).edges).collect();
        let snapshot =
            |graph_epoch| GraphSnapshot::new(graph_epoch, 2, 2.0, nodes.clone(), edges.clone());
        state.reset(&snapshot(GRAPH + 1)).unwrap();
        assert!(state.nodes()[0].likelihoods.is_some());
        state.reset(&snapshot(GRAPH + 2)).unwrap();
        assert_eq!(state.graph_epoch(), GRAPH + 2);
        assert!(state.nodes().iter().all(|n| n.likelihoods.is_none()));
    }
}
