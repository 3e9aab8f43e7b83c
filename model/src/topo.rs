//! The trained TopoNet: one template SPN per template, trained on the
//! decomposed training maps, and in-process inference over a map (the
//! embedded path; the services split the same steps over Zenoh).

use std::path::Path;

use rayon::prelude::*;
use toponet_spn::generate::Dense;
use toponet_spn::{MISSING, SoftLeaf};

use crate::decompose::{DEFAULT_DECOMPOSITIONS, decompositions};
use crate::error::ModelError;
use crate::graph::SemanticGraph;
use crate::instantiate::{
    InferenceRequest, Instantiation, MapInference, PartJob, Pooling, Propagation,
};
use crate::template::Template;
use crate::template_spn::{
    PartResults, PartSample, TemplateSpn, TemplateTrainConfig, evaluate_parts,
    evaluate_parts_with_leaves, structure,
};

/// The default sums per region of the SPNs of the stars and the long paths.
pub const STAR_MIXTURES: usize = 12;

/// Settings of a TopoNet: templates, structures, training.
#[derive(Clone, Debug, PartialEq)]
pub struct TopoNetConfig {
    /// Templates, matched in [`Template::matching_order`] (singletons are
    /// always added).
    pub templates: Vec<Template>,
    /// Decompositions of each training map (the paper: 10).
    pub train_decompositions: usize,
    /// Decompositions of a test map (the paper: 40).
    pub decompositions: usize,
    /// EM settings and seed of the template SPNs.
    pub train: TemplateTrainConfig,
    /// Sums per region of the SPNs of the stars and of the long paths (four
    /// and five; see [`crate::template_spn::structure`]).
    pub star_mixtures: usize,
}

impl Default for TopoNetConfig {
    fn default() -> Self {
        TopoNetConfig {
            templates: Template::PAPER.to_vec(),
            train_decompositions: 10,
            decompositions: DEFAULT_DECOMPOSITIONS,
            train: TemplateTrainConfig::default(),
            star_mixtures: STAR_MIXTURES,
        }
    }
}

impl TopoNetConfig {
    /// The templates with singletons, in [`Template::matching_order`]
    /// (largest first), without repeats.
    pub fn template_set(&self) -> Vec<Template> {
        let mut t = self.templates.clone();
        t.push(Template::Singleton);
        Template::matching_order(&t)
    }

    /// The structure of each template's SPN.
    pub fn structure(&self, t: Template) -> Dense {
        structure(t, self.star_mixtures)
    }
}

/// A trained TopoNet: the template SPNs.
#[derive(Clone, Debug, PartialEq)]
pub struct TopoNet {
    num_classes: usize,
    templates: Vec<Template>,
    spns: Vec<TemplateSpn>,
}

/// The training parts of every template: each training map decomposed
/// `train_decompositions` times (seeded per map), each part once in slot
/// order and once reversed. Known classes (places and placeholders) are
/// hard values, unknown ones latent; place values come from the graph.
pub fn training_samples(
    graphs: &[SemanticGraph],
    cfg: &TopoNetConfig,
) -> Vec<(Template, Vec<PartSample>)> {
    let set = cfg.template_set();
    let mut out: Vec<(Template, Vec<PartSample>)> = set.iter().map(|&t| (t, Vec::new())).collect();
    for (gi, g) in graphs.iter().enumerate() {
        let seed = cfg.train.seed ^ (gi as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15);
        for d in decompositions(g, &set, cfg.train_decompositions, seed) {
            for p in d.parts() {
                let entry = &mut out
                    .iter_mut()
                    .find(|(t, _)| *t == p.template)
                    .expect("every template of a decomposition is in the set")
                    .1;
                let rev = p.template.reversed_slots();
                for order in [None, Some(rev)] {
                    let mut s = PartSample {
                        log_values: Vec::with_capacity(p.nodes.len() * g.num_classes()),
                        classes: Vec::with_capacity(p.nodes.len()),
                    };
                    for slot in 0..p.nodes.len() {
                        let n = p.nodes[order.map_or(slot, |r| r[slot])];
                        s.log_values.extend_from_slice(g.log_values(n));
                        s.classes.push(g.node(n).class.unwrap_or(MISSING));
                    }
                    entry.push(s);
                }
            }
        }
    }
    out
}

impl TopoNet {
    /// Trains a template SPN per template on the decomposed training maps.
    pub fn train(graphs: &[SemanticGraph], cfg: &TopoNetConfig) -> Result<Self, ModelError> {
        let num_classes = graphs
            .first()
            .map(SemanticGraph::num_classes)
            .ok_or_else(|| ModelError::Mismatch("no training maps".into()))?;
        if graphs.iter().any(|g| g.num_classes() != num_classes) {
            return Err(ModelError::Mismatch(
                "training maps with different class counts".into(),
            ));
        }
        let samples = training_samples(graphs, cfg);
        let mut spns = Vec::new();
        let mut templates = Vec::new();
        for (t, s) in samples {
            if s.is_empty() {
                continue;
            }
            let seed = cfg.train.seed.wrapping_add(t.code() as u64);
            let mut spn = TemplateSpn::new(t, num_classes, cfg.structure(t), seed)?;
            let tc = TemplateTrainConfig { seed, ..cfg.train };
            spn.train(&s, &tc)?;
            templates.push(t);
            spns.push(spn);
        }
        Ok(TopoNet {
            num_classes,
            templates,
            spns,
        })
    }

    /// A TopoNet from already trained template SPNs (must include singletons).
    pub fn from_spns(spns: Vec<TemplateSpn>) -> Result<Self, ModelError> {
        let num_classes = spns
            .first()
            .map(TemplateSpn::num_classes)
            .ok_or_else(|| ModelError::Mismatch("no template SPNs".into()))?;
        let templates: Vec<Template> = spns.iter().map(TemplateSpn::template).collect();
        if spns.iter().any(|s| s.num_classes() != num_classes) {
            return Err(ModelError::Mismatch(
                "template SPNs over different class counts".into(),
            ));
        }
        if !templates.contains(&Template::Singleton) {
            return Err(ModelError::Mismatch(
                "a TopoNet needs a singleton template".into(),
            ));
        }
        let mut sorted = templates.clone();
        sorted.sort();
        sorted.dedup();
        if sorted.len() != templates.len() {
            return Err(ModelError::Mismatch("a template appears twice".into()));
        }
        // The order training gives (`template_set`), whatever the file's.
        let templates = Template::matching_order(&templates);
        let mut spns = spns;
        spns.sort_by_key(|s| templates.iter().position(|&t| t == s.template()));
        Ok(TopoNet {
            num_classes,
            templates,
            spns,
        })
    }

    /// Number of classes.
    pub fn num_classes(&self) -> usize {
        self.num_classes
    }

    /// The templates it has SPNs for, in [`Template::matching_order`]
    /// (largest first; decompose with these).
    pub fn templates(&self) -> &[Template] {
        &self.templates
    }

    /// The templates' names (the template-worker families), in
    /// [`Template::matching_order`].
    pub fn template_names(&self) -> Vec<String> {
        self.templates
            .iter()
            .map(|t| t.name().to_string())
            .collect()
    }

    /// The SPN of template `t`.
    pub fn spn(&self, t: Template) -> Option<&TemplateSpn> {
        self.spns.iter().find(|s| s.template() == t)
    }

    /// `n` decompositions of `g` with this model's templates, as an
    /// instantiation, reproducibly from `seed`.
    pub fn instantiate(
        &self,
        g: &SemanticGraph,
        n: usize,
        seed: u64,
    ) -> Result<Instantiation, ModelError> {
        Instantiation::new(&decompositions(g, &self.templates, n, seed))
    }

    /// Map-level inference in this process: evaluates every part batch with
    /// the template SPNs and aggregates.
    pub fn infer(
        &self,
        g: &SemanticGraph,
        inst: &Instantiation,
        request: InferenceRequest,
    ) -> Result<MapInference, ModelError> {
        self.infer_tempered(g, inst, request, 1.0)
    }

    /// [`TopoNet::infer`] with the marginals mixed over decompositions at
    /// `temperature` (see [`Instantiation::aggregate_tempered`]).
    pub fn infer_tempered(
        &self,
        g: &SemanticGraph,
        inst: &Instantiation,
        request: InferenceRequest,
        temperature: f64,
    ) -> Result<MapInference, ModelError> {
        self.infer_pooled(g, inst, request, temperature, Pooling::Linear)
    }

    /// [`TopoNet::infer_tempered`] with the decompositions' marginals
    /// combined by `pooling` (see [`Instantiation::aggregate_pooled`]).
    pub fn infer_pooled(
        &self,
        g: &SemanticGraph,
        inst: &Instantiation,
        request: InferenceRequest,
        temperature: f64,
        pooling: Pooling,
    ) -> Result<MapInference, ModelError> {
        let (jobs, results) = self.first_round(g, inst, request)?;
        let pairs: Vec<_> = jobs.iter().zip(&results).collect();
        inst.aggregate_pooled(self.num_classes, &pairs, request, temperature, pooling)
    }

    /// Every part of `inst` evaluated on the place values of `g`: the jobs
    /// and their results.
    fn first_round(
        &self,
        g: &SemanticGraph,
        inst: &Instantiation,
        request: InferenceRequest,
    ) -> Result<(Vec<PartJob>, Vec<PartResults>), ModelError> {
        if g.num_classes() != self.num_classes {
            return Err(ModelError::Mismatch(format!(
                "a map over {} classes for a model over {}",
                g.num_classes(),
                self.num_classes
            )));
        }
        let jobs = inst.jobs(g, request.clamp_known, request.part_outputs())?;
        // Each node's soft-evidence leaf once, for every part slot it is in
        // (the `exp`s of its place values; the same bits as per slot).
        let leaves: Vec<SoftLeaf> = (0..inst.num_nodes())
            .map(|n| {
                let clamp = match g.node(n).class {
                    Some(k) if request.clamp_known => k,
                    _ => MISSING,
                };
                SoftLeaf::new(g.log_values(n), clamp)
            })
            .collect::<Result<_, _>>()?;
        // Templates in parallel; the engine splits each batch further.
        let parts = inst.parts();
        let results = jobs
            .par_iter()
            .map(|j| {
                evaluate_parts_with_leaves(self.spn_for(j)?, &j.batch, |p, s| {
                    &leaves[parts[j.part_ids[p] as usize].nodes[s]]
                })
            })
            .collect::<Result<_, _>>()?;
        Ok((jobs, results))
    }

    fn spn_for(&self, job: &PartJob) -> Result<&TemplateSpn, ModelError> {
        self.spn(job.batch.template).ok_or_else(|| {
            ModelError::Mismatch(format!("no SPN for the {} template", job.batch.template))
        })
    }

    /// [`TopoNet::infer_pooled`] followed by `rounds - 1` more rounds of
    /// context propagation between the parts (see [`Propagation`];
    /// `damping` in `[0, 1)`). One round is `infer_pooled` itself; more
    /// need log-linear pooling, whose first round they continue, and each
    /// evaluates every part once more, on leaves that carry what the rest
    /// of the map says about its nodes, so evidence reaches beyond a
    /// part's own nodes. `log P(x)` and the MPE are the first round's, the
    /// exact ones.
    #[allow(clippy::too_many_arguments)]
    pub fn infer_propagated(
        &self,
        g: &SemanticGraph,
        inst: &Instantiation,
        request: InferenceRequest,
        temperature: f64,
        pooling: Pooling,
        rounds: usize,
        damping: f64,
    ) -> Result<MapInference, ModelError> {
        if rounds == 0 {
            return Err(ModelError::Mismatch(
                "context propagation needs at least one round".into(),
            ));
        }
        if rounds == 1 || !request.marginals {
            return self.infer_pooled(g, inst, request, temperature, pooling);
        }
        if pooling != Pooling::LogLinear {
            return Err(ModelError::Mismatch(format!(
                "{rounds} rounds of context propagation need log-linear pooling, not {pooling}"
            )));
        }
        let mut out = self.propagated_at(g, inst, request, temperature, damping, &[rounds])?;
        Ok(out.remove(0))
    }

    /// The answers of [`TopoNet::infer_propagated`] with log-linear pooling
    /// after each of `rounds` (any order, each at least 1), from one run of
    /// `max(rounds)` rounds: what a calibration over round counts needs.
    pub fn propagated_at(
        &self,
        g: &SemanticGraph,
        inst: &Instantiation,
        request: InferenceRequest,
        temperature: f64,
        damping: f64,
        rounds: &[usize],
    ) -> Result<Vec<MapInference>, ModelError> {
        if rounds.contains(&0) {
            return Err(ModelError::Mismatch(
                "context propagation needs at least one round".into(),
            ));
        }
        let (jobs, results) = self.first_round(g, inst, request)?;
        let pairs: Vec<_> = jobs.iter().zip(&results).collect();
        let first = inst.aggregate_pooled(
            self.num_classes,
            &pairs,
            request,
            temperature,
            Pooling::LogLinear,
        )?;
        let last = rounds.iter().copied().max().unwrap_or(1);
        let mut out = vec![None; rounds.len()];
        let mut keep = |done: usize, m: &[f64]| {
            for (o, _) in out.iter_mut().zip(rounds).filter(|(_, r)| **r == done) {
                *o = Some(MapInference {
                    marginals: m.to_vec(),
                    ..first.clone()
                });
            }
        };
        // One round is log-linear pooling itself, bit for bit.
        keep(1, &first.marginals);
        if request.marginals && last > 1 {
            let mut prop = Propagation::new(
                inst,
                g,
                &first.log_decomposition_weights,
                temperature,
                damping,
            )?;
            prop.absorb(inst, g, &pairs)?;
            let outputs = InferenceRequest::MARGINALS.part_outputs();
            while prop.rounds() < last {
                let jobs = prop.jobs(inst, g, request.clamp_known, outputs)?;
                let results = jobs
                    .par_iter()
                    .map(|j| evaluate_parts(self.spn_for(j)?, &j.batch))
                    .collect::<Result<Vec<_>, _>>()?;
                let pairs: Vec<_> = jobs.iter().zip(&results).collect();
                prop.absorb(inst, g, &pairs)?;
                keep(prop.rounds(), prop.marginals());
            }
        }
        Ok(out
            .into_iter()
            .map(|o| o.unwrap_or_else(|| first.clone()))
            .collect())
    }

    /// Serialises every template SPN.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = b"TPNT".to_vec();
        out.push(1);
        out.extend_from_slice(&(self.spns.len() as u32).to_le_bytes());
        for s in &self.spns {
            let b = s.to_bytes();
            out.extend_from_slice(&(b.len() as u64).to_le_bytes());
            out.extend_from_slice(&b);
        }
        out
    }

    /// Reads a model written by [`TopoNet::to_bytes`].
    pub fn from_bytes(b: &[u8]) -> Result<Self, ModelError> {
        if b.len() < 9 || &b[..4] != b"TPNT" || b[4] != 1 {
            return Err(ModelError::Corrupt("not a TopoNet model (v1)".into()));
        }
        let n = u32::from_le_bytes([b[5], b[6], b[7], b[8]]) as usize;
        let mut o = 9;
        let mut spns = Vec::with_capacity(n.min(16));
        for _ in 0..n {
            let len = b
                .get(o..o + 8)
                .map(|x| u64::from_le_bytes(x.try_into().expect("8 bytes")) as usize)
                .ok_or_else(|| ModelError::Corrupt("truncated".into()))?;
            o += 8;
            let body = b
                .get(o..o.saturating_add(len))
                .ok_or_else(|| ModelError::Corrupt("truncated".into()))?;
            spns.push(TemplateSpn::from_bytes(body)?);
            o += len;
        }
        if o != b.len() {
            return Err(ModelError::Corrupt("trailing bytes".into()));
        }
        TopoNet::from_spns(spns)
    }

    /// Writes the model to `path`.
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        Ok(std::fs::write(path, self.to_bytes())?)
    }

    /// Reads a model from `path`.
    pub fn load(path: &Path) -> Result<Self, ModelError> {
        TopoNet::from_bytes(&std::fs::read(path)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decompose::Decomposition;
    use crate::graph::Adjacency;
    use crate::instantiate::Instantiation;
    use proptest::prelude::*;
    use toponet_spn::Evidence;
    use toponet_spn::logspace::log_sum_exp;

    /// A random connected graph of `n` nodes with random evidence; node 0 a
    /// placeholder when `placeholder`.
    fn random_map(n: usize, c: usize, seed: u64, placeholder: bool) -> SemanticGraph {
        crate::graph::random_graph(n, c, seed, (3.0, -1.0), |i| placeholder && i == 0, n / 2)
    }

    fn trained_model(c: usize, seed: u64) -> TopoNet {
        trained_model_with(c, seed, &Template::PAPER)
    }

    fn trained_model_with(c: usize, seed: u64, templates: &[Template]) -> TopoNet {
        let maps: Vec<SemanticGraph> = (0..4).map(|i| random_map(12, c, seed + i, true)).collect();
        let cfg = TopoNetConfig {
            templates: templates.to_vec(),
            train_decompositions: 3,
            train: TemplateTrainConfig {
                em: toponet_spn::learn::EmConfig {
                    iterations: 5,
                    prior: 0.5,
                },
                seed,
            },
            ..TopoNetConfig::default()
        };
        TopoNet::train(&maps, &cfg).unwrap()
    }

    /// The instantiated SPN's value with every class clamped, per
    /// decomposition: `log prod_k S_k(x_k, y_k)` (sum or max mode).
    fn clamped_log(
        model: &TopoNet,
        g: &SemanticGraph,
        parts: &[&crate::template::Part],
        y: &[u32],
        max: bool,
    ) -> f64 {
        let c = g.num_classes();
        parts
            .iter()
            .map(|p| {
                let spn = model.spn(p.template).unwrap();
                let mut ev = Evidence::new(spn.network(), 1);
                for (s, &n) in p.nodes.iter().enumerate() {
                    let v = toponet_spn::VarId(s as u32);
                    ev.set_soft(0, v, g.log_values(n)).unwrap();
                    ev.set(0, v, y[n]).unwrap();
                }
                assert_eq!(g.log_values(p.nodes[0]).len(), c);
                let r = if max {
                    spn.network().log_max_values(&ev).unwrap()
                } else {
                    spn.network().log_values(&ev).unwrap()
                };
                r.get(0, 0)
            })
            .sum()
    }

    fn all_assignments(n: usize, c: usize) -> Vec<Vec<u32>> {
        let total = c.pow(n as u32);
        (0..total)
            .map(|mut k| {
                (0..n)
                    .map(|_| {
                        let v = (k % c) as u32;
                        k /= c;
                        v
                    })
                    .collect()
            })
            .collect()
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(12))]

        /// Marginals, log P(x) and MPE of the instantiated SPN against brute
        /// force enumeration of every class assignment (up to 8 nodes, 3
        /// classes), with the paper's templates or with a path of four too.
        #[test]
        fn map_inference_equals_brute_force_enumeration(n in 1usize..=8, seed in 0u64..1000, ndec in 1usize..6, four in any::<bool>()) {
            let c = 3;
            let model = if four {
                trained_model_with(c, seed % 7, &[Template::Four, Template::Three, Template::Pair])
            } else {
                trained_model(c, seed % 7)
            };
            prop_assert_eq!(model.spn(Template::Four).is_some(), four);
            let g = random_map(n, c, seed, seed % 2 == 0);
            let decs = decompositions(&g, model.templates(), ndec, seed);
            let inst = Instantiation::new(&decs).unwrap();
            let r = model.infer(&g, &inst, InferenceRequest::ALL).unwrap();
            let nd = decs.len();
            let ys = all_assignments(n, c);
            // joint[y] = log (1/N) sum_d prod_k S_k(x_k, y_k); max-product likewise with max.
            let mut joint = Vec::with_capacity(ys.len());
            let mut best = f64::NEG_INFINITY;
            for y in &ys {
                let mut per_d = Vec::with_capacity(nd);
                for d in &decs {
                    let parts: Vec<&crate::template::Part> = d.parts().iter().collect();
                    per_d.push(clamped_log(&model, &g, &parts, y, false));
                    best = best.max(clamped_log(&model, &g, &parts, y, true) - (nd as f64).ln());
                }
                joint.push(log_sum_exp(&per_d).unwrap() - (nd as f64).ln());
            }
            let lpx = log_sum_exp(&joint).unwrap();
            prop_assert!((r.log_likelihood - lpx).abs() < 1e-6, "log P(x) {} vs {}", r.log_likelihood, lpx);
            for i in 0..n {
                for k in 0..c {
                    let sel: Vec<f64> = ys.iter().zip(&joint).filter(|(y, _)| y[i] == k as u32).map(|(_, j)| *j).collect();
                    let want = (log_sum_exp(&sel).unwrap() - lpx).exp();
                    let got = r.marginal(i)[k];
                    prop_assert!((got - want).abs() < 1e-6, "node {} class {}: {} vs {}", i, k, got, want);
                }
            }
            let mpe = r.mpe.unwrap();
            prop_assert!((mpe.log_value - best).abs() < 1e-6, "MPE {} vs {}", mpe.log_value, best);
            // The assignment attains the optimum in its decomposition.
            let parts: Vec<&crate::template::Part> = decs[mpe.decomposition].parts().iter().collect();
            let at = clamped_log(&model, &g, &parts, &mpe.assignment, true) - (nd as f64).ln();
            prop_assert!((at - best).abs() < 1e-6);
        }
    }

    #[test]
    fn clamping_known_classes_gives_point_marginals_and_a_lower_likelihood() {
        let model = trained_model(3, 1);
        let g = random_map(7, 3, 5, true);
        let inst = model.instantiate(&g, 5, 2).unwrap();
        let free = model.infer(&g, &inst, InferenceRequest::ALL).unwrap();
        let req = InferenceRequest {
            clamp_known: true,
            ..InferenceRequest::ALL
        };
        let cl = model.infer(&g, &inst, req).unwrap();
        assert!(cl.log_likelihood < free.log_likelihood);
        for i in 0..g.len() {
            let k = g.node(i).class.unwrap() as usize;
            assert!((cl.marginal(i)[k] - 1.0).abs() < 1e-12);
            assert_eq!(cl.mpe.as_ref().unwrap().assignment[i], k as u32);
        }
    }

    /// Each decomposition's own marginals: those of its instantiation alone.
    fn own_marginals(model: &TopoNet, g: &SemanticGraph, ds: &[Decomposition]) -> Vec<Vec<f64>> {
        (0..ds.len())
            .map(|d| {
                let one = Instantiation::new(&ds[d..d + 1]).unwrap();
                let r = model.infer(g, &one, InferenceRequest::MARGINALS).unwrap();
                r.marginals
            })
            .collect()
    }

    /// Temperature 1 is `infer` itself; temperature 0 is the plain average
    /// of each decomposition's own marginals; log P(x) never changes.
    #[test]
    fn tempered_marginals_span_the_posterior_and_the_plain_average() {
        let model = trained_model(3, 1);
        let g = random_map(8, 3, 4, false);
        let ds = decompositions(&g, &model.templates, 4, 3);
        let inst = Instantiation::new(&ds).unwrap();
        let exact = model.infer(&g, &inst, InferenceRequest::ALL).unwrap();
        let t1 = model
            .infer_tempered(&g, &inst, InferenceRequest::ALL, 1.0)
            .unwrap();
        assert_eq!(exact.marginals, t1.marginals);
        let t0 = model
            .infer_tempered(&g, &inst, InferenceRequest::ALL, 0.0)
            .unwrap();
        assert_eq!(exact.log_likelihood, t0.log_likelihood);
        let mut avg = vec![0.0; g.len() * 3];
        for own in own_marginals(&model, &g, &ds) {
            for (a, m) in avg.iter_mut().zip(&own) {
                *a += m / ds.len() as f64;
            }
        }
        for (a, b) in avg.iter().zip(&t0.marginals) {
            assert!((a - b).abs() < 1e-9, "{a} vs {b}");
        }
        for bad in [-0.5, f64::NAN, f64::INFINITY] {
            assert!(
                model
                    .infer_tempered(&g, &inst, InferenceRequest::MARGINALS, bad)
                    .is_err()
            );
        }
    }

    /// Log-linear pooling is the normalised weighted geometric mean of each
    /// decomposition's own marginals (equal weights at temperature 0, the
    /// exact posterior's weights at 1); linear pooling is `infer_tempered`
    /// bit for bit; log P(x) and the MPE never change.
    #[test]
    fn log_linear_pooling_is_the_geometric_mean_of_the_decompositions() {
        let model = trained_model(3, 1);
        let g = random_map(8, 3, 5, false);
        let ds = decompositions(&g, &model.templates, 4, 7);
        let inst = Instantiation::new(&ds).unwrap();
        let own = own_marginals(&model, &g, &ds);
        let exact = model.infer(&g, &inst, InferenceRequest::ALL).unwrap();
        for t in [0.0, 0.3, 1.0] {
            let lin = model
                .infer_pooled(&g, &inst, InferenceRequest::ALL, t, Pooling::Linear)
                .unwrap();
            let tempered = model
                .infer_tempered(&g, &inst, InferenceRequest::ALL, t)
                .unwrap();
            assert_eq!(lin, tempered);
            let r = model
                .infer_pooled(&g, &inst, InferenceRequest::ALL, t, Pooling::LogLinear)
                .unwrap();
            assert_eq!(r.log_likelihood, exact.log_likelihood);
            assert_eq!(r.mpe, exact.mpe);
            let w: Vec<f64> = {
                let l: Vec<f64> = r.log_decomposition_weights.iter().map(|x| t * x).collect();
                let m = l.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let z: f64 = l.iter().map(|x| (x - m).exp()).sum();
                l.iter().map(|x| (x - m).exp() / z).collect()
            };
            for i in 0..g.len() {
                let log: Vec<f64> = (0..3)
                    .map(|k| (0..ds.len()).map(|d| w[d] * own[d][i * 3 + k].ln()).sum())
                    .collect();
                let z: f64 = log.iter().map(|x| x.exp()).sum();
                for (k, lk) in log.iter().enumerate() {
                    let want = lk.exp() / z;
                    assert!(
                        (r.marginal(i)[k] - want).abs() < 1e-9,
                        "t {t} node {i} class {k}: {} vs {want}",
                        r.marginal(i)[k]
                    );
                }
            }
            if t == 0.0 {
                // A geometric mean is not the arithmetic one.
                let lin_moved = (0..g.len() * 3)
                    .map(|j| (lin.marginals[j] - r.marginals[j]).abs())
                    .fold(0.0, f64::max);
                assert!(lin_moved > 1e-6);
            }
        }
        assert_eq!("log-linear".parse::<Pooling>(), Ok(Pooling::LogLinear));
        assert!("geometric".parse::<Pooling>().is_err());
    }

    #[test]
    fn a_saved_model_loads_back_equal() {
        let model = trained_model(3, 2);
        let back = TopoNet::from_bytes(&model.to_bytes()).unwrap();
        assert_eq!(back, model);
        let mut b = model.to_bytes();
        b.push(0);
        assert!(TopoNet::from_bytes(&b).is_err());
        assert!(TopoNet::from_bytes(&b[..20]).is_err());
    }

    #[test]
    fn training_parts_come_in_both_orders() {
        let g = random_map(10, 3, 3, false);
        let cfg = TopoNetConfig {
            train_decompositions: 2,
            ..TopoNetConfig::default()
        };
        for (t, s) in training_samples(std::slice::from_ref(&g), &cfg) {
            assert_eq!(s.len() % 2, 0);
            for pair in s.chunks(2) {
                let rev = t.reversed_slots();
                for (slot, &r) in rev.iter().enumerate() {
                    assert_eq!(pair[1].classes[slot], pair[0].classes[r]);
                }
            }
        }
    }

    /// A path of `n` nodes, all places with random place values.
    fn path_map(n: usize, c: usize, seed: u64) -> SemanticGraph {
        let g = random_map(n, c, seed, false);
        let mut p = SemanticGraph::new(c);
        for i in 0..n {
            p.add_node(
                i as i64,
                g.node(i).kind,
                g.node(i).class,
                Some(g.log_values(i).to_vec()),
            )
            .unwrap();
        }
        for i in 1..n {
            p.add_edge(i - 1, i).unwrap();
        }
        p
    }

    /// A propagation round and the linear pool do their slots in parallel:
    /// one thread and three give the same bits, on a map with slots enough
    /// for several tasks. This guards against order-dependent arithmetic
    /// (a reduction split across tasks), not against wrong indexing, which
    /// both runs would share: that the parallel loops give the serial ones'
    /// bits was checked when they were made (ARCHITECTURE), and what the
    /// values are is checked by the exactness and propagation tests.
    #[test]
    fn pooling_and_propagation_give_the_same_bits_on_any_number_of_threads() {
        let model = trained_model(3, 4);
        let g = random_map(90, 3, 21, true);
        let inst = model.instantiate(&g, 12, 3).unwrap();
        assert!(inst.num_slots() > 2 * crate::instantiate::SLOTS_PER_TASK);
        let on = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let mut out = model
                    .propagated_at(&g, &inst, InferenceRequest::ALL, 0.0, 0.3, &[2, 5])
                    .unwrap();
                for t in [1.0, 0.3] {
                    out.push(
                        model
                            .infer_tempered(&g, &inst, InferenceRequest::ALL, t)
                            .unwrap(),
                    );
                }
                out
            })
        };
        let bits = |r: &[MapInference]| -> Vec<u64> {
            r.iter()
                .flat_map(|m| m.marginals.iter().map(|x| x.to_bits()))
                .collect()
        };
        let (one, three) = (on(1), on(3));
        assert_eq!(bits(&one), bits(&three));
        assert_ne!(one[0].marginals, one[1].marginals, "rounds change them");
    }

    /// One round of propagation is log-linear pooling; further rounds keep
    /// log P(x) and the MPE, give marginals that sum to 1, and carry a
    /// node's evidence further than its parts reach: on a path decomposed
    /// into pairs and singletons, node 0's place values do not touch node
    /// 3's marginal after one round, and do after three.
    #[test]
    fn propagation_rounds_reach_beyond_a_part() {
        let pairs = [Template::Pair];
        let model = trained_model_with(3, 2, &pairs);
        let g = path_map(7, 3, 9);
        let inst = model.instantiate(&g, 8, 5).unwrap();
        let ask = InferenceRequest::ALL;
        for t in [0.0, 1.0] {
            let pooled = model
                .infer_pooled(&g, &inst, ask, t, Pooling::LogLinear)
                .unwrap();
            let one = model
                .infer_propagated(&g, &inst, ask, t, Pooling::LogLinear, 1, 0.0)
                .unwrap();
            assert_eq!(one, pooled);
            let three = model
                .infer_propagated(&g, &inst, ask, t, Pooling::LogLinear, 3, 0.3)
                .unwrap();
            // One run answers for every round count at once.
            let each = model
                .propagated_at(&g, &inst, ask, t, 0.3, &[3, 1, 3])
                .unwrap();
            assert_eq!(each, vec![three.clone(), pooled.clone(), three.clone()]);
            assert_eq!(three.log_likelihood, pooled.log_likelihood);
            assert_eq!(three.mpe, pooled.mpe);
            for m in three.marginals.chunks(3) {
                assert!((m.iter().sum::<f64>() - 1.0).abs() < 1e-12);
                assert!(m.iter().all(|x| x.is_finite() && *x >= 0.0));
            }
        }
        // The propagation at one round equals log-linear pooling computed
        // from the parts, not only the shortcut taken for one round.
        let pooled = model
            .infer_pooled(&g, &inst, ask, 0.0, Pooling::LogLinear)
            .unwrap();
        let jobs = inst.jobs(&g, false, ask.part_outputs()).unwrap();
        let res: Vec<_> = jobs
            .iter()
            .map(|j| evaluate_parts(model.spn(j.batch.template).unwrap(), &j.batch).unwrap())
            .collect();
        let pairs_: Vec<_> = jobs.iter().zip(&res).collect();
        let mut p =
            Propagation::new(&inst, &g, &pooled.log_decomposition_weights, 0.0, 0.0).unwrap();
        p.absorb(&inst, &g, &pairs_).unwrap();
        assert_eq!(p.rounds(), 1);
        for (a, b) in p.marginals().iter().zip(&pooled.marginals) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
        // Reach: change node 0's evidence.
        let mut h = g.clone();
        h.set_log_values(0, Some(vec![0.0, -9.0, -9.0])).unwrap();
        let at = |g: &SemanticGraph, rounds: usize| {
            model
                .infer_propagated(
                    g,
                    &inst,
                    InferenceRequest::MARGINALS,
                    0.0,
                    Pooling::LogLinear,
                    rounds,
                    0.0,
                )
                .unwrap()
                .marginal(3)
                .to_vec()
        };
        assert_eq!(at(&g, 1), at(&h, 1));
        let (a, b) = (at(&g, 3), at(&h, 3));
        let moved: f64 = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).sum();
        assert!(moved > 1e-6, "node 0 did not reach node 3: {a:?} vs {b:?}");
        // Bad knobs are errors.
        let knobs = |pooling, rounds, damping| {
            model.infer_propagated(&g, &inst, ask, 0.0, pooling, rounds, damping)
        };
        assert!(knobs(Pooling::LogLinear, 0, 0.0).is_err());
        assert!(knobs(Pooling::LogLinear, 2, 1.0).is_err());
        assert!(knobs(Pooling::Linear, 2, 0.0).is_err());
        assert_eq!(
            knobs(Pooling::Linear, 1, 0.0).unwrap(),
            model
                .infer_pooled(&g, &inst, ask, 0.0, Pooling::Linear)
                .unwrap()
        );
    }
}
