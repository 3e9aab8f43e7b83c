//! The instantiated TopoNet of one map, and the aggregation of part results
//! into exact map-level answers, in log space.
//!
//! For `N` decompositions `d` of the map, the instantiated SPN is
//! `P(X, Y) = (1/N) sum_d prod_{k in d} S_T(k)(X_k, Y_k)`. With the part
//! results of [`crate::template_spn::evaluate_parts`] (`log S_k`, the clamped
//! values `log S_k|_{Y_i = c}`, and part MPEs), the aggregator finishes exact
//! inference without seeing any SPN:
//!
//! - `log P(x) = logsumexp_d L_d - ln N` with `L_d = sum_{k in d} log S_k`;
//! - `P(y_i = c | x) = sum_d w_d S_{k(d,i)}|_{Y_i = c} / S_{k(d,i)}` with
//!   `w_d = exp(L_d - logsumexp L)`, the posterior weight of decomposition `d`
//!   (the same as DESIGN.md's formula, divided by `P(x)`);
//! - MPE: the root sum becomes a max, so the map's MPE value is
//!   `max_d (1/N) prod_{k in d} MPE_k` and its assignment joins the part MPE
//!   assignments of the best decomposition.
//!
//! Parts shared by several decompositions are evaluated once.
//!
//! Beyond the exact answers, [`Propagation`] runs rounds of
//! loopy message passing with the parts as factors, each round one more
//! evaluation of every part on new soft evidence (a test-time knob the
//! calibration chooses; see ARCHITECTURE.md, "A fourth knob").

use std::collections::HashMap;

use rayon::prelude::*;

use toponet_spn::MISSING;

use crate::decompose::Decomposition;
use crate::error::ModelError;
use crate::graph::{Adjacency, SemanticGraph};
use crate::template::{Part, Template};
use crate::template_spn::{PartBatch, PartOutputs, PartResults};

/// The instantiated model's structure for one map: its decompositions over
/// a shared table of distinct parts.
#[derive(Clone, Debug, PartialEq)]
pub struct Instantiation {
    num_nodes: usize,
    parts: Vec<Part>,
    /// Per decomposition, the ids of its parts.
    decompositions: Vec<Vec<u32>>,
    /// `[d * num_nodes + node]`: (part id, slot).
    slots: Vec<(u32, u32)>,
    /// Offset of each part's `(slot, class)` block, in slots.
    slot_offset: Vec<usize>,
    /// `[slot]`: the part each slot belongs to (the inverse of
    /// `slot_offset`, for loops over slots).
    slot_part: Vec<u32>,
}

/// One map-level query's answers.
#[derive(Clone, Debug, PartialEq)]
pub struct MapInference {
    /// Number of classes.
    pub num_classes: usize,
    /// `log P(x)` of the evidence (observations, and clamped classes if any).
    pub log_likelihood: f64,
    /// Empty unless asked for, else `[node * C + c]`: `P(y_node = c | x)`.
    pub marginals: Vec<f64>,
    /// The MPE of the whole map, if asked for.
    pub mpe: Option<MapMpe>,
    /// `log P(d | x)` of every decomposition `d`: its share of the root sum
    /// given the evidence (uniform prior `1/N`).
    pub log_decomposition_weights: Vec<f64>,
}

impl MapInference {
    /// The posterior of `node` over the classes (empty if not computed).
    pub fn marginal(&self, node: usize) -> &[f64] {
        let c = self.num_classes;
        self.marginals.get(node * c..(node + 1) * c).unwrap_or(&[])
    }

    /// The most probable class of every node by its marginal.
    pub fn argmax(&self) -> Vec<usize> {
        self.marginals
            .chunks(self.num_classes.max(1))
            .map(crate::metrics::argmax)
            .collect()
    }
}

/// The MPE of a whole map.
#[derive(Clone, Debug, PartialEq)]
pub struct MapMpe {
    /// `log max_d (1/N) prod_{k in d} MPE_k`.
    pub log_value: f64,
    /// The class of every node.
    pub assignment: Vec<u32>,
    /// The decomposition that attains it.
    pub decomposition: usize,
}

/// How the marginals of the decompositions are combined into a node's
/// marginal, under weights `w_d` (summing to 1) proportional to
/// `P(x | d)^temperature`.
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum Pooling {
    /// The mixture `sum_d w_d P_d(y_i | x)`: at temperature 1 the exact
    /// marginal of the instantiated SPN.
    #[default]
    Linear,
    /// The log-linear opinion pool `prod_d P_d(y_i | x)^w_d`, normalised:
    /// a class must be likely in every decomposition, so the contexts of the
    /// node's different parts (its neighbours on one side in one
    /// decomposition, on the other side in the next) all bear on it. Not
    /// the instantiated SPN's marginal at any temperature.
    LogLinear,
}

impl Pooling {
    /// Every pooling, in the order calibration grids list them.
    pub const ALL: [Pooling; 2] = [Pooling::Linear, Pooling::LogLinear];

    /// The name used on the command line and in JSON.
    pub fn name(self) -> &'static str {
        match self {
            Pooling::Linear => "linear",
            Pooling::LogLinear => "log-linear",
        }
    }
}

impl std::fmt::Display for Pooling {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Pooling {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Pooling::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| format!("unknown pooling '{s}' (expected linear or log-linear)"))
    }
}

/// Which map-level answers to compute (`log P(x)` always comes along).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct InferenceRequest {
    /// Marginals of every node.
    pub marginals: bool,
    /// The MPE of the whole map.
    pub mpe: bool,
    /// Clamp nodes whose class is known in the graph (otherwise all latent).
    pub clamp_known: bool,
}

impl InferenceRequest {
    /// Marginals and MPE, nothing clamped.
    pub const ALL: InferenceRequest = InferenceRequest {
        marginals: true,
        mpe: true,
        clamp_known: false,
    };
    /// Marginals only.
    pub const MARGINALS: InferenceRequest = InferenceRequest {
        marginals: true,
        mpe: false,
        clamp_known: false,
    };
    /// MPE only.
    pub const MPE: InferenceRequest = InferenceRequest {
        marginals: false,
        mpe: true,
        clamp_known: false,
    };
    /// `log P(x)` only.
    pub const LOG_LIKELIHOOD: InferenceRequest = InferenceRequest {
        marginals: false,
        mpe: false,
        clamp_known: false,
    };

    /// What each part must return for this request.
    pub fn part_outputs(self) -> PartOutputs {
        PartOutputs {
            clamped: self.marginals,
            mpe: self.mpe,
        }
    }
}

/// A part batch with the ids of the distinct parts it carries, in order.
#[derive(Clone, Debug, PartialEq)]
pub struct PartJob {
    /// Part ids of [`Instantiation::parts`], one per part of the batch.
    pub part_ids: Vec<u32>,
    /// The batch to send to a worker of its template.
    pub batch: PartBatch,
}

impl Instantiation {
    /// The instantiation over `decompositions`, which must all cover the same
    /// number of nodes (at least one decomposition).
    pub fn new(decompositions: &[Decomposition]) -> Result<Self, ModelError> {
        let first = decompositions
            .first()
            .ok_or_else(|| ModelError::Mismatch("an instantiation needs a decomposition".into()))?;
        let num_nodes = first.num_nodes();
        let mut ids: HashMap<&Part, u32> = HashMap::new();
        let mut parts: Vec<Part> = Vec::new();
        let mut decs = Vec::with_capacity(decompositions.len());
        let mut slots = Vec::with_capacity(decompositions.len() * num_nodes);
        for (di, d) in decompositions.iter().enumerate() {
            if d.num_nodes() != num_nodes {
                return Err(ModelError::Mismatch(format!(
                    "decomposition {di} covers {} nodes, the first {num_nodes}",
                    d.num_nodes()
                )));
            }
            let mut list = Vec::with_capacity(d.parts().len());
            for p in d.parts() {
                let id = *ids.entry(p).or_insert_with(|| {
                    parts.push(p.clone());
                    parts.len() as u32 - 1
                });
                list.push(id);
            }
            for n in 0..num_nodes {
                let (k, s) = d.part_of(n);
                slots.push((list[k], s as u32));
            }
            decs.push(list);
        }
        let mut slot_offset = Vec::with_capacity(parts.len() + 1);
        let mut slot_part = Vec::new();
        for (k, p) in parts.iter().enumerate() {
            slot_offset.push(slot_part.len());
            slot_part.extend(std::iter::repeat_n(k as u32, p.nodes.len()));
        }
        slot_offset.push(slot_part.len());
        Ok(Instantiation {
            num_nodes,
            parts,
            decompositions: decs,
            slots,
            slot_offset,
            slot_part,
        })
    }

    /// Number of nodes of the map.
    pub fn num_nodes(&self) -> usize {
        self.num_nodes
    }

    /// Number of decompositions `N`.
    pub fn num_decompositions(&self) -> usize {
        self.decompositions.len()
    }

    /// The distinct parts over all decompositions.
    pub fn parts(&self) -> &[Part] {
        &self.parts
    }

    /// The part ids of decomposition `d`.
    pub fn decomposition(&self, d: usize) -> &[u32] {
        &self.decompositions[d]
    }

    /// One batch per template present, with the evidence of `g` (the graph
    /// the decompositions were made for): place values, and the known classes
    /// as clamps if `clamp_known`.
    pub fn jobs(
        &self,
        g: &SemanticGraph,
        clamp_known: bool,
        outputs: PartOutputs,
    ) -> Result<Vec<PartJob>, ModelError> {
        self.check_graph(g)?;
        self.jobs_with_slot_values(g, &self.slot_values(g), clamp_known, outputs)
    }

    /// Number of part slots: the sizes of the distinct parts, summed.
    pub fn num_slots(&self) -> usize {
        self.slot_offset[self.parts.len()]
    }

    fn check_graph(&self, g: &SemanticGraph) -> Result<(), ModelError> {
        if g.len() != self.num_nodes {
            return Err(ModelError::Mismatch(format!(
                "graph of {} nodes for an instantiation over {}",
                g.len(),
                self.num_nodes
            )));
        }
        Ok(())
    }

    /// `[slot * C + c]`: each part slot's node's place values (the leaves
    /// of [`Instantiation::jobs`]). `g` must have this instantiation's nodes.
    fn slot_values(&self, g: &SemanticGraph) -> Vec<f64> {
        let mut out = Vec::with_capacity(self.num_slots() * g.num_classes());
        for p in &self.parts {
            for &n in &p.nodes {
                out.extend_from_slice(g.log_values(n));
            }
        }
        out
    }

    /// [`Instantiation::jobs`] with every slot's leaf log-values given,
    /// `[slot * C + c]` (as [`Instantiation::slot_values`] lays them out),
    /// instead of its node's place values: the batches of a propagation
    /// round.
    fn jobs_with_slot_values(
        &self,
        g: &SemanticGraph,
        slot_values: &[f64],
        clamp_known: bool,
        outputs: PartOutputs,
    ) -> Result<Vec<PartJob>, ModelError> {
        self.check_graph(g)?;
        let c = g.num_classes();
        if slot_values.len() != self.num_slots() * c {
            return Err(ModelError::Mismatch(format!(
                "{} slot values for {} slots of {c} classes",
                slot_values.len(),
                self.num_slots()
            )));
        }
        let mut by_template: Vec<(Template, PartJob)> = Vec::new();
        for (id, p) in self.parts.iter().enumerate() {
            let pos = match by_template.iter().position(|(t, _)| *t == p.template) {
                Some(i) => i,
                None => {
                    by_template.push((
                        p.template,
                        PartJob {
                            part_ids: Vec::new(),
                            batch: PartBatch {
                                template: p.template,
                                num_classes: c as u32,
                                log_values: Vec::new(),
                                clamps: Vec::new(),
                                outputs,
                            },
                        },
                    ));
                    by_template.len() - 1
                }
            };
            let job = &mut by_template[pos].1;
            job.part_ids.push(id as u32);
            let o = self.slot_offset[id];
            job.batch
                .log_values
                .extend_from_slice(&slot_values[o * c..(o + p.nodes.len()) * c]);
            for &n in &p.nodes {
                if clamp_known {
                    job.batch.clamps.push(g.node(n).class.unwrap_or(MISSING));
                }
            }
        }
        by_template.sort_by_key(|(t, _)| *t);
        Ok(by_template.into_iter().map(|(_, j)| j).collect())
    }

    /// Combines the results of every job (in any order) into the map-level
    /// answers of `request`.
    pub fn aggregate(
        &self,
        num_classes: usize,
        jobs: &[(&PartJob, &PartResults)],
        request: InferenceRequest,
    ) -> Result<MapInference, ModelError> {
        self.aggregate_tempered(num_classes, jobs, request, 1.0)
    }

    /// [`Instantiation::aggregate`] with the marginals mixed over the
    /// decompositions by weights `w_d` proportional to `P(x | d)^temperature`.
    /// Temperature 1 is the exact posterior of the mixture (what
    /// `aggregate` does); 0 averages every decomposition's marginals with
    /// equal weight. Below 1 the marginals are no longer those of the
    /// instantiated SPN: a knob against the posterior collapsing onto one
    /// decomposition when the parts' likelihoods are overconfident.
    /// `log P(x)` and the MPE are exact whatever the temperature.
    pub fn aggregate_tempered(
        &self,
        num_classes: usize,
        jobs: &[(&PartJob, &PartResults)],
        request: InferenceRequest,
        temperature: f64,
    ) -> Result<MapInference, ModelError> {
        self.aggregate_pooled(num_classes, jobs, request, temperature, Pooling::Linear)
    }

    /// [`Instantiation::aggregate_tempered`] with the decompositions'
    /// marginals combined by `pooling` under the same weights `w_d`:
    /// [`Pooling::Linear`] is `aggregate_tempered` itself (bit for bit),
    /// [`Pooling::LogLinear`] their weighted geometric mean. `log P(x)` and
    /// the MPE do not depend on the pooling.
    pub fn aggregate_pooled(
        &self,
        num_classes: usize,
        jobs: &[(&PartJob, &PartResults)],
        request: InferenceRequest,
        temperature: f64,
        pooling: Pooling,
    ) -> Result<MapInference, ModelError> {
        if !(temperature.is_finite() && temperature >= 0.0) {
            return Err(ModelError::Mismatch(format!(
                "decomposition temperature {temperature} is not a finite number >= 0"
            )));
        }
        let c = num_classes;
        let Collected {
            log_value,
            clamped,
            mpe_value,
            mpe_assign,
        } = self.collect(c, jobs, request)?;
        let nd = self.decompositions.len();
        let ln_n = (nd as f64).ln();
        let l: Vec<f64> = self
            .decompositions
            .iter()
            .map(|d| d.iter().map(|&k| log_value[k as usize]).sum())
            .collect();
        let lse = log_sum_exp(&l);
        let log_likelihood = lse - ln_n;

        let mut marginals = Vec::new();
        if request.marginals {
            let w = pool_weights(&l, temperature);
            marginals = vec![0.0; self.num_nodes * c];
            match pooling {
                Pooling::Linear => self.pool_linear(c, &w, &clamped, &log_value, &mut marginals),
                Pooling::LogLinear => {
                    self.pool_log_linear(c, &w, &clamped, &log_value, &mut marginals)
                }
            }
            // Remove rounding drift so each marginal sums to 1.
            for m in marginals.chunks_mut(c) {
                let z: f64 = m.iter().sum();
                if z > 0.0 {
                    m.iter_mut().for_each(|x| *x /= z);
                }
            }
        }

        let mpe = if request.mpe {
            let (best, value) = self
                .decompositions
                .iter()
                .map(|d| d.iter().map(|&k| mpe_value[k as usize]).sum::<f64>())
                .enumerate()
                .fold(
                    (0, f64::NEG_INFINITY),
                    |a, (d, v)| if v > a.1 { (d, v) } else { a },
                );
            let mut assignment = vec![MISSING; self.num_nodes];
            let slots = &self.slots[best * self.num_nodes..(best + 1) * self.num_nodes];
            for (node, &(k, s)) in slots.iter().enumerate() {
                assignment[node] = mpe_assign[self.slot_offset[k as usize] + s as usize];
            }
            Some(MapMpe {
                log_value: value - ln_n,
                assignment,
                decomposition: best,
            })
        } else {
            None
        };
        Ok(MapInference {
            num_classes: c,
            log_likelihood,
            marginals,
            mpe,
            // No decomposition explains the map (every `L_d` is `-inf`): no
            // weight, rather than `-inf - -inf`.
            log_decomposition_weights: if lse == f64::NEG_INFINITY {
                vec![f64::NEG_INFINITY; l.len()]
            } else {
                l.iter().map(|x| x - lse).collect()
            },
        })
    }

    /// One round of context propagation: the jobs' results are the parts
    /// evaluated on leaves `slot_values`; `previous` are the last round's
    /// contexts (see [`Propagation`]).
    fn propagate(
        &self,
        g: &SemanticGraph,
        jobs: &[(&PartJob, &PartResults)],
        slot_values: &[f64],
        weights: &[f64],
        previous: Option<&[f64]>,
        damping: f64,
    ) -> Result<Propagated, ModelError> {
        self.check_graph(g)?;
        let c = g.num_classes();
        let ns = self.num_slots();
        if slot_values.len() != ns * c || weights.len() != self.decompositions.len() {
            return Err(ModelError::Mismatch(format!(
                "a propagation made for another instantiation (not {ns} slots of {c} classes)"
            )));
        }
        // Weights and damping were checked by `Propagation::new`.
        let col = self.collect(c, jobs, InferenceRequest::MARGINALS)?;
        let mut omega = vec![0.0; self.parts.len()];
        for (d, &wd) in weights.iter().enumerate() {
            for &k in &self.decompositions[d] {
                omega[k as usize] += wd;
            }
        }
        // Every slot's context and next leaf depend on its own part alone,
        // so the slots are done in parallel (the same bits in any order);
        // only the beliefs sum over parts, in part order.
        let slot_part = &self.slot_part;
        let mut contexts = vec![0.0; ns * c];
        contexts
            .par_chunks_mut(c)
            .with_min_len(SLOTS_PER_TASK)
            .enumerate()
            .for_each(|(slot, out)| {
                let ls = col.log_value[slot_part[slot] as usize];
                if ls == f64::NEG_INFINITY {
                    // A part of probability 0 says nothing.
                    return;
                }
                let q = slot * c;
                for (j, x) in out.iter_mut().enumerate() {
                    let leaf = slot_values[q + j];
                    *x = if leaf == f64::NEG_INFINITY {
                        f64::NEG_INFINITY
                    } else {
                        col.clamped[q + j] - ls - leaf
                    };
                }
                let z = log_sum_exp(out);
                if !z.is_finite() {
                    out.fill(0.0);
                    return;
                }
                out.iter_mut().for_each(|x| *x -= z);
                if let Some(prev) = previous {
                    for (x, &old) in out.iter_mut().zip(&prev[q..q + c]) {
                        if x.is_finite() && old.is_finite() {
                            *x = (1.0 - damping) * *x + damping * old;
                        }
                    }
                }
            });
        let mut belief = Vec::with_capacity(self.num_nodes * c);
        for i in 0..self.num_nodes {
            belief.extend_from_slice(g.log_values(i));
        }
        let scaled = |w: f64, x: f64| if w == 0.0 { 0.0 } else { w * x };
        for (k, p) in self.parts.iter().enumerate() {
            let o = self.slot_offset[k];
            for (s, &i) in p.nodes.iter().enumerate() {
                for j in 0..c {
                    belief[i * c + j] += scaled(omega[k], contexts[(o + s) * c + j]);
                }
            }
        }
        let mut next = vec![0.0; ns * c];
        next.par_chunks_mut(c)
            .with_min_len(SLOTS_PER_TASK)
            .enumerate()
            .for_each(|(slot, out)| {
                let k = slot_part[slot] as usize;
                let i = self.parts[k].nodes[slot - self.slot_offset[k]];
                let q = slot * c;
                for (j, x) in out.iter_mut().enumerate() {
                    let own = contexts[q + j];
                    let b = belief[i * c + j];
                    // A class only this part rules out stays out.
                    *x = if own == f64::NEG_INFINITY {
                        f64::NEG_INFINITY
                    } else {
                        b - scaled(omega[k], own)
                    };
                }
                let z = log_sum_exp(out);
                if z.is_finite() {
                    out.iter_mut().for_each(|x| *x -= z);
                }
            });
        let mut marginals = vec![0.0; self.num_nodes * c];
        for (m, b) in marginals.chunks_mut(c).zip(belief.chunks(c)) {
            let z = log_sum_exp(b);
            if z.is_finite() {
                m.iter_mut().zip(b).for_each(|(m, x)| *m = (x - z).exp());
            }
        }
        Ok(Propagated {
            marginals,
            contexts,
            slot_values: next,
        })
    }

    /// Gathers the results of every job into per-part `log S` and per-slot
    /// clamped values (and part MPEs if asked), checking that they fit.
    fn collect(
        &self,
        c: usize,
        jobs: &[(&PartJob, &PartResults)],
        request: InferenceRequest,
    ) -> Result<Collected, ModelError> {
        // Every loop over slots goes by chunks of `c`.
        if c == 0 {
            return Err(ModelError::Mismatch("a map over no classes".into()));
        }
        let np = self.parts.len();
        let mut log_value = vec![f64::NAN; np];
        let mut clamped = if request.marginals {
            vec![f64::NAN; self.slot_offset[np] * c]
        } else {
            Vec::new()
        };
        let mut mpe_value = vec![f64::NAN; if request.mpe { np } else { 0 }];
        let mut mpe_assign = vec![MISSING; if request.mpe { self.slot_offset[np] } else { 0 }];
        for (job, res) in jobs {
            let m = job.part_ids.len();
            let ok = res.log_value.len() == m
                && (!request.marginals || res.log_clamped.len() == job.batch.log_values.len())
                && (!request.mpe
                    || (res.mpe_log_value.len() == m
                        && res.mpe_assignment.len() * c == job.batch.log_values.len()));
            if !ok || job.batch.num_classes as usize != c {
                return Err(ModelError::Mismatch(format!(
                    "results of a {} job do not fit it",
                    job.batch.template
                )));
            }
            let n = job.batch.template.size();
            for (j, &id) in job.part_ids.iter().enumerate() {
                let id = id as usize;
                let part = self
                    .parts
                    .get(id)
                    .filter(|p| p.template == job.batch.template)
                    .ok_or_else(|| {
                        ModelError::Mismatch(format!("no {} part {id}", job.batch.template))
                    })?;
                debug_assert_eq!(part.nodes.len(), n);
                log_value[id] = res.log_value[j];
                let o = self.slot_offset[id];
                if request.marginals {
                    clamped[o * c..(o + n) * c]
                        .copy_from_slice(&res.log_clamped[j * n * c..(j + 1) * n * c]);
                }
                if request.mpe {
                    mpe_value[id] = res.mpe_log_value[j];
                    mpe_assign[o..o + n].copy_from_slice(&res.mpe_assignment[j * n..(j + 1) * n]);
                }
            }
        }
        if let Some(id) = log_value.iter().position(|v| v.is_nan()) {
            return Err(ModelError::Mismatch(format!(
                "no result for part {id} ({})",
                self.parts[id].template
            )));
        }
        Ok(Collected {
            log_value,
            clamped,
            mpe_value,
            mpe_assign,
        })
    }

    /// Adds into `marginals` (zeroed, `nodes * c`) the `w`-weighted mixture
    /// of every decomposition's within-part posterior `S|_{Y_i=c} / S` of
    /// each node; `clamped` holds `log S|_{Y_i=c}` per part slot and
    /// `log_value` `log S` per part.
    fn pool_linear(
        &self,
        c: usize,
        w: &[f64],
        clamped: &[f64],
        log_value: &[f64],
        marginals: &mut [f64],
    ) {
        // The posteriors once per distinct part slot, of the parts of
        // decompositions with weight (at temperature 1 most have none), in
        // parallel: each slot's are its own, so the bits do not change.
        let mut weighed = vec![false; self.parts.len()];
        for (d, &wd) in w.iter().enumerate() {
            if wd != 0.0 {
                for &k in &self.decompositions[d] {
                    weighed[k as usize] = true;
                }
            }
        }
        let slot_part = &self.slot_part;
        let mut post = vec![0.0; clamped.len()];
        post.par_chunks_mut(c)
            .with_min_len(SLOTS_PER_TASK)
            .enumerate()
            .for_each(|(slot, out)| {
                let k = slot_part[slot] as usize;
                let ls = log_value[k];
                if !weighed[k] || ls == f64::NEG_INFINITY {
                    return;
                }
                let q = slot * c;
                for (o, &x) in out.iter_mut().zip(&clamped[q..q + c]) {
                    *o = (x - ls).exp();
                }
            });
        for (d, &wd) in w.iter().enumerate() {
            if wd == 0.0 {
                continue;
            }
            let slots = &self.slots[d * self.num_nodes..(d + 1) * self.num_nodes];
            for (node, &(k, s)) in slots.iter().enumerate() {
                let i = (self.slot_offset[k as usize] + s as usize) * c;
                let m = &mut marginals[node * c..(node + 1) * c];
                for (mk, pk) in m.iter_mut().zip(&post[i..i + c]) {
                    *mk += wd * pk;
                }
            }
        }
    }

    /// Writes into `marginals` (zeroed, `nodes * c`) the weighted geometric
    /// mean of every decomposition's within-part posterior of each node,
    /// normalised; arguments as in [`Instantiation::pool_linear`], whose
    /// posteriors' logs are read straight from `clamped - log_value`.
    /// Decompositions of weight 0 take no part; nodes stay zero if all do.
    fn pool_log_linear(
        &self,
        c: usize,
        w: &[f64],
        clamped: &[f64],
        log_value: &[f64],
        marginals: &mut [f64],
    ) {
        let mut any = false;
        for (d, &wd) in w.iter().enumerate() {
            if wd == 0.0 {
                continue;
            }
            any = true;
            let slots = &self.slots[d * self.num_nodes..(d + 1) * self.num_nodes];
            for (node, &(k, s)) in slots.iter().enumerate() {
                let ls = log_value[k as usize];
                let i = (self.slot_offset[k as usize] + s as usize) * c;
                let m = &mut marginals[node * c..(node + 1) * c];
                for (mk, lk) in m.iter_mut().zip(&clamped[i..i + c]) {
                    // A class impossible in one decomposition of weight > 0
                    // is impossible in the pool (-inf stays -inf).
                    *mk += wd * (lk - ls);
                }
            }
        }
        if !any {
            return;
        }
        for m in marginals.chunks_mut(c) {
            let z = log_sum_exp(m);
            m.iter_mut().for_each(|x| *x = (*x - z).exp());
        }
    }
}

/// The pooling weights `w_d` of the decompositions from their log-values
/// `l_d` (`log P(x | d)` up to a constant): proportional to
/// `P(x | d)^temperature`, summing to 1; all 0 if every decomposition has
/// probability 0. Decompositions of probability 0 stay out at any
/// temperature.
pub fn pool_weights(l: &[f64], temperature: f64) -> Vec<f64> {
    if l.iter().all(|&x| x == f64::NEG_INFINITY) {
        return vec![0.0; l.len()];
    }
    let t: Vec<f64> = l
        .iter()
        .map(|&x| {
            if x == f64::NEG_INFINITY {
                x
            } else {
                temperature * x
            }
        })
        .collect();
    let z = log_sum_exp(&t);
    t.iter().map(|x| (x - z).exp()).collect()
}

/// One round of context propagation.
struct Propagated {
    /// `[node * C + c]`: the node marginals after this round.
    marginals: Vec<f64>,
    /// `[slot * C + c]`: the normalised log context message of every part
    /// slot, damped (the next round's `previous`).
    contexts: Vec<f64>,
    /// `[slot * C + c]`: the leaf log-values of the next round's parts.
    slot_values: Vec<f64>,
}

/// Context propagation between the parts of one map, round by round: a
/// loopy message passing in which every distinct part `k` is a factor of
/// weight `omega_k = sum_{d contains k} w_d` (the pooling weights `w_d` of
/// [`pool_weights`]).
///
/// - The context of part `k` at its slot of node `i` is what the part adds
///   to the leaf it was given: `log S_k|_{Y_i=c} - log S_k - leaf(c)`,
///   normalised over `c`, then damped towards the last round's
///   (`(1 - damping) new + damping old`).
/// - Node `i`'s belief is its place values plus the `omega`-weighted sum of
///   its parts' contexts; the marginal is the belief normalised.
/// - The next leaf of that slot is the belief without that part's own
///   context, normalised: what the rest of the map says about node `i`.
///
/// The first round's leaves are the place values ([`Instantiation::jobs`]),
/// and its marginals are [`Pooling::LogLinear`]'s at the same weights: each
/// node hears its parts' neighbours. Every further round carries evidence
/// one part further, so a node hears the whole map as loopy belief
/// propagation does, while `log P(x)` and the MPE stay those of the first
/// round. Whoever evaluates the parts (this process or the template
/// workers) drives it: [`Propagation::jobs`], evaluate, [`Propagation::absorb`].
#[derive(Clone, Debug, PartialEq)]
pub struct Propagation {
    weights: Vec<f64>,
    damping: f64,
    /// `[slot * C + c]`: the leaves of the next round.
    slot_values: Vec<f64>,
    /// The last round's damped contexts (none before the first round).
    contexts: Option<Vec<f64>>,
    marginals: Vec<f64>,
    rounds: usize,
}

impl Propagation {
    /// Propagation over `g` (the graph `inst` was made for), before its
    /// first round, with the decompositions weighted as the first round's
    /// answers `log_decomposition_weights` give at `temperature`.
    pub fn new(
        inst: &Instantiation,
        g: &SemanticGraph,
        log_decomposition_weights: &[f64],
        temperature: f64,
        damping: f64,
    ) -> Result<Self, ModelError> {
        inst.check_graph(g)?;
        if log_decomposition_weights.len() != inst.decompositions.len() {
            return Err(ModelError::Mismatch(format!(
                "{} weights for {} decompositions",
                log_decomposition_weights.len(),
                inst.decompositions.len()
            )));
        }
        if !(0.0..1.0).contains(&damping) {
            return Err(ModelError::Mismatch(format!(
                "damping {damping} is outside [0, 1)"
            )));
        }
        Ok(Propagation {
            weights: pool_weights(log_decomposition_weights, temperature),
            damping,
            slot_values: inst.slot_values(g),
            contexts: None,
            marginals: Vec::new(),
            rounds: 0,
        })
    }

    /// The part batches of the next round (the first round's are
    /// [`Instantiation::jobs`]'s).
    pub fn jobs(
        &self,
        inst: &Instantiation,
        g: &SemanticGraph,
        clamp_known: bool,
        outputs: PartOutputs,
    ) -> Result<Vec<PartJob>, ModelError> {
        inst.jobs_with_slot_values(g, &self.slot_values, clamp_known, outputs)
    }

    /// Takes in the results of the next round's jobs: the round is done.
    pub fn absorb(
        &mut self,
        inst: &Instantiation,
        g: &SemanticGraph,
        jobs: &[(&PartJob, &PartResults)],
    ) -> Result<(), ModelError> {
        let p = inst.propagate(
            g,
            jobs,
            &self.slot_values,
            &self.weights,
            self.contexts.as_deref(),
            self.damping,
        )?;
        self.slot_values = p.slot_values;
        self.contexts = Some(p.contexts);
        self.marginals = p.marginals;
        self.rounds += 1;
        Ok(())
    }

    /// Rounds done.
    pub fn rounds(&self) -> usize {
        self.rounds
    }

    /// `[node * C + c]`: the marginals after the last round (empty before
    /// the first).
    pub fn marginals(&self) -> &[f64] {
        &self.marginals
    }
}

/// Results of one round of part evaluations, laid out by part and slot.
struct Collected {
    log_value: Vec<f64>,
    clamped: Vec<f64>,
    mpe_value: Vec<f64>,
    mpe_assign: Vec<u32>,
}

/// The fewest slots a parallel task takes in a propagation round and in
/// the linear pool: a slot is a few `exp`s, about 0.2 us, so a task of
/// 128 is some 25 us, well above what rayon spends to hand it out.
pub(crate) const SLOTS_PER_TASK: usize = 128;

fn log_sum_exp(xs: &[f64]) -> f64 {
    toponet_spn::logspace::log_sum_exp(xs).unwrap_or(f64::NAN)
}
