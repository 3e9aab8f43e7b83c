//! Template SPNs and the part evaluation contract.
//!
//! A template SPN is a sum-product network over the `n` ordered slots of a
//! template: at the bottom, for each slot `i` and class `c`, the product of
//! the indicator `[Y_i = c]` and the place value `P(x_i | y_i = c)` (the
//! engine's soft-evidence leaf); above, a dense random SPN. It is trained
//! generatively by soft EM on template-shaped parts of training maps.
//!
//! [`evaluate_parts`] is the contract of DESIGN.md section 5: what a template
//! worker computes for a batch of parts so the aggregator can finish exact
//! inference without seeing any SPN. Its input and output are plain data.

use std::collections::HashMap;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use toponet_spn::generate::Dense;
use toponet_spn::learn::{EmConfig, soft_em_weighted};
use toponet_spn::{Evidence, MISSING, Network, NetworkBuilder, SoftLeaf, VarId};

use crate::error::ModelError;
use crate::template::Template;

/// The structure of a template SPN per template, chosen for what each must
/// express (the reasons sit beside each template below).
pub fn default_structure(t: Template) -> Dense {
    structure(t, crate::topo::STAR_MIXTURES)
}

/// [`default_structure`] with `mixtures` sums per region (at least 1) for
/// the templates too large for a full joint table: the stars and the long
/// paths. The others ignore it.
pub fn structure(t: Template, mixtures: usize) -> Dense {
    match t {
        // A single categorical class prior: the root sum over the C leaves.
        Template::Singleton => Dense {
            decompositions: 1,
            subsets: 2,
            mixtures: 1,
            input_mixtures: 0,
        },
        // The leaves feed the product directly: the root sum over the C x C
        // products is the full joint table of the pair's classes (exact
        // co-occurrence statistics, Dirichlet-smoothed by the EM prior).
        Template::Pair => Dense {
            decompositions: 1,
            subsets: 2,
            mixtures: 1,
            input_mixtures: 0,
        },
        // The full C^3 joint table likewise. The suggestion,
        // Dense {1, 3, 5, 5}, has five mixtures per slot: fewer than the
        // classes, it blurs "all three in one room" and lost 5 points of
        // placeholder accuracy on COLD (456-7, six classes).
        Template::Three => Dense {
            decompositions: 1,
            subsets: 3,
            mixtures: 1,
            input_mixtures: 0,
        },
        // Stars and the long paths (C^4 and C^5 would be too large: 10^5
        // products for ten classes): binary splits mixed over two random
        // decompositions, by default 12 sums per region (at least the
        // classes).
        Template::Star3 | Template::Star4 | Template::Four | Template::Five => Dense {
            decompositions: 2,
            subsets: 2,
            mixtures: mixtures.max(1),
            input_mixtures: 0,
        },
    }
}

/// A trained (or freshly built) SPN over one template's slots.
#[derive(Clone, Debug, PartialEq)]
pub struct TemplateSpn {
    template: Template,
    num_classes: usize,
    structure: Dense,
    net: Network,
}

/// One training or evaluation sample of a template: per slot the place
/// values and the hard class (or [`MISSING`]).
#[derive(Clone, Debug, PartialEq)]
pub struct PartSample {
    /// `[slot * C + c]`: `log P(x_slot | y_slot = c)` (0 where unobserved).
    pub log_values: Vec<f64>,
    /// Per slot: known class or [`MISSING`].
    pub classes: Vec<u32>,
}

/// Settings of template SPN training.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TemplateTrainConfig {
    /// EM rounds and Dirichlet smoothing of the counts (the prior that keeps
    /// unseen class combinations possible).
    pub em: EmConfig,
    /// Seed of the structure and of the initial weights.
    pub seed: u64,
}

/// The default Dirichlet smoothing of the template SPNs' EM counts. It was
/// 0.5 until measured: on the COLD splits every value from 0.1 down to
/// 0.001 beat it on the calibration's held-out floors, and 0.01 is in the
/// middle of that plateau (ARCHITECTURE.md, "Template SPNs keep their
/// tables sharp").
pub const EM_PRIOR: f64 = 0.01;

/// The default number of EM rounds of the template SPNs. It was 40 until
/// EM ran on distinct parts ([`TemplateSpn::train`]) and rounds became
/// cheap: the pairs, threes and singletons converge within 20, the stars
/// go on gaining, and on the calibration's held-out floors 100, 200 and
/// 1000 rounds all beat 40, with 200 and 1000 tied (ARCHITECTURE.md,
/// "Template SPNs keep their tables sharp").
pub const EM_ROUNDS: usize = 200;

impl Default for TemplateTrainConfig {
    fn default() -> Self {
        TemplateTrainConfig {
            em: EmConfig {
                iterations: EM_ROUNDS,
                prior: EM_PRIOR,
            },
            seed: 0,
        }
    }
}

impl TemplateSpn {
    /// A template SPN with uniform weights: `n = template.size()` soft
    /// variables of arity `num_classes`, one soft-evidence leaf each, and a
    /// dense SPN of `structure` above them with one root; the structure's
    /// random splits come from `seed`.
    pub fn new(
        template: Template,
        num_classes: usize,
        structure: Dense,
        seed: u64,
    ) -> Result<Self, ModelError> {
        if num_classes == 0 {
            return Err(ModelError::Mismatch("a template SPN needs classes".into()));
        }
        let mut b = NetworkBuilder::new();
        let mut leaves = Vec::with_capacity(template.size());
        for _ in 0..template.size() {
            let v = b.soft_variable(num_classes as u32);
            leaves.push(b.soft_evidence(v)?);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let root = structure.generate(&mut b, &leaves, 1, &mut rng)?;
        b.output(root, 0)?;
        let net = b.build()?;
        Ok(TemplateSpn {
            template,
            num_classes,
            structure,
            net,
        })
    }

    /// The template.
    pub fn template(&self) -> Template {
        self.template
    }

    /// Number of classes.
    pub fn num_classes(&self) -> usize {
        self.num_classes
    }

    /// The dense structure it was generated with.
    pub fn structure(&self) -> Dense {
        self.structure
    }

    /// The underlying network.
    pub fn network(&self) -> &Network {
        &self.net
    }

    /// Trains the weights generatively by soft EM (after a seeded random
    /// start) on `samples`; returns the mean training log-likelihood before
    /// each round and after the last, of the parts' classes and of the place
    /// values of their latent slots. The values of known classes are a
    /// constant factor of a part's value and are left out: EM runs on the
    /// distinct parts, each weighted by its count (`distinct_parts`).
    pub fn train(
        &mut self,
        samples: &[PartSample],
        cfg: &TemplateTrainConfig,
    ) -> Result<Vec<f64>, ModelError> {
        if samples.is_empty() {
            return Err(ModelError::Mismatch(format!(
                "no training parts for the {} template",
                self.template
            )));
        }
        // A malformed part stays a part of its own there, so `fill` refuses it.
        let (parts, weights) = distinct_parts(samples, self.num_classes);
        let mut ev = Evidence::new(&self.net, parts.len());
        for (i, p) in parts.iter().enumerate() {
            self.fill(&mut ev, i, &p.log_values, &p.classes)?;
        }
        self.random_start(cfg.seed);
        Ok(soft_em_weighted(&mut self.net, &ev, 0, &weights, &cfg.em)?)
    }

    /// The seeded random weights EM starts from.
    fn random_start(&mut self, seed: u64) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7e3a_11c5);
        self.net.randomize(&mut rng);
    }

    fn fill(
        &self,
        ev: &mut Evidence,
        sample: usize,
        log_values: &[f64],
        classes: &[u32],
    ) -> Result<(), ModelError> {
        let (n, c) = (self.template.size(), self.num_classes);
        if log_values.len() != n * c || (!classes.is_empty() && classes.len() != n) {
            return Err(ModelError::Mismatch(format!(
                "a {} part needs {} place values and {} or 0 clamps, got {} and {}",
                self.template,
                n * c,
                n,
                log_values.len(),
                classes.len()
            )));
        }
        for s in 0..n {
            let v = VarId(s as u32);
            ev.set_soft(sample, v, &log_values[s * c..(s + 1) * c])?;
            if let Some(&y) = classes.get(s) {
                ev.set(sample, v, y)?;
            }
        }
        Ok(())
    }

    /// Serialises the model: magic, template code, classes, structure, network.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = b"TPTS".to_vec();
        out.push(1);
        out.push(self.template.code());
        out.extend_from_slice(&(self.num_classes as u32).to_le_bytes());
        for x in [
            self.structure.decompositions,
            self.structure.subsets,
            self.structure.mixtures,
            self.structure.input_mixtures,
        ] {
            out.extend_from_slice(&(x as u32).to_le_bytes());
        }
        out.extend_from_slice(&toponet_spn::io::to_bytes(&self.net));
        out
    }

    /// Reads a model written by [`TemplateSpn::to_bytes`], checking that the
    /// network has the template's shape.
    pub fn from_bytes(b: &[u8]) -> Result<Self, ModelError> {
        let head = 4 + 1 + 1 + 4 + 16;
        if b.len() < head || &b[..4] != b"TPTS" {
            return Err(ModelError::Corrupt("not a template SPN".into()));
        }
        if b[4] != 1 {
            return Err(ModelError::Corrupt(format!("unknown version {}", b[4])));
        }
        let template = Template::from_code(b[5])
            .ok_or_else(|| ModelError::Corrupt(format!("unknown template code {}", b[5])))?;
        let u = |o: usize| u32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]) as usize;
        let num_classes = u(6);
        let structure = Dense {
            decompositions: u(10),
            subsets: u(14),
            mixtures: u(18),
            input_mixtures: u(22),
        };
        let net = toponet_spn::io::from_bytes(&b[head..])?;
        let shape_ok = net.variables().len() == template.size()
            && net
                .variables()
                .iter()
                .all(|v| v.soft && v.arity as usize == num_classes)
            && net.outputs().len() == 1;
        if !shape_ok {
            return Err(ModelError::Corrupt(format!(
                "network does not have the shape of a {template} template over {num_classes} classes"
            )));
        }
        Ok(TemplateSpn {
            template,
            num_classes,
            structure,
            net,
        })
    }
}

/// What a worker is asked to compute besides `log S`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct PartOutputs {
    /// The log value with each slot clamped to each class (a downward pass).
    pub clamped: bool,
    /// The max-product value and its assignment (a max pass and back-track).
    pub mpe: bool,
}

impl PartOutputs {
    /// Everything.
    pub const ALL: PartOutputs = PartOutputs {
        clamped: true,
        mpe: true,
    };
    /// `log S` only.
    pub const LOG_VALUE: PartOutputs = PartOutputs {
        clamped: false,
        mpe: false,
    };
}

/// A batch of parts of one template, as plain data.
#[derive(Clone, Debug, PartialEq)]
pub struct PartBatch {
    /// The template all parts are instances of.
    pub template: Template,
    /// Number of classes `C`.
    pub num_classes: u32,
    /// `[(part * n + slot) * C + c]`: `log P(x | y = c)` of the node in that
    /// slot (0 for every class where there is no observation).
    pub log_values: Vec<f64>,
    /// Empty (nothing clamped), or `[part * n + slot]`: the known class of
    /// that node or `u32::MAX` ([`MISSING`]) where unknown.
    pub clamps: Vec<u32>,
    /// What to compute besides `log S`.
    pub outputs: PartOutputs,
}

impl PartBatch {
    /// Number of parts.
    pub fn len(&self) -> usize {
        let per = self.template.size() * self.num_classes as usize;
        self.log_values.len() / per.max(1)
    }

    /// Whether the batch holds no part.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// What a worker returns for a [`PartBatch`], as plain data.
#[derive(Clone, Debug, PartialEq)]
pub struct PartResults {
    /// Per part: `log S_k`.
    pub log_value: Vec<f64>,
    /// Empty unless asked for, else `[(part * n + slot) * C + c]`: `log` of
    /// `S_k` with the slot's class clamped to `c` (`-inf` where that slot is
    /// clamped to another class). `log S_k` is the log-sum-exp over `c` of
    /// any one slot's values.
    pub log_clamped: Vec<f64>,
    /// Empty unless asked for, else per part the log max-product value.
    pub mpe_log_value: Vec<f64>,
    /// Empty unless asked for, else `[part * n + slot]`: the MPE class.
    pub mpe_assignment: Vec<u32>,
}

/// The part evaluation contract: `log S`, the clamped log values and the MPE
/// of every part of `batch` under `spn`. Pure: the same inputs give the same
/// outputs on any host.
pub fn evaluate_parts(spn: &TemplateSpn, batch: &PartBatch) -> Result<PartResults, ModelError> {
    evaluate_parts_impl(spn, batch, None::<fn(usize, usize) -> &'static SoftLeaf>)
}

/// [`evaluate_parts`] with the soft-evidence leaf of every slot made ahead:
/// `leaf(part, slot)` must be `SoftLeaf::new` of the slot's place values in
/// `batch` and its clamp (or [`MISSING`]). The same results, without the
/// `exp`s of every slot: a map node is in many parts, and its leaf is made
/// once (as [`crate::topo::TopoNet::infer`] does).
pub fn evaluate_parts_with_leaves<'a>(
    spn: &TemplateSpn,
    batch: &PartBatch,
    leaf: impl Fn(usize, usize) -> &'a SoftLeaf,
) -> Result<PartResults, ModelError> {
    evaluate_parts_impl(spn, batch, Some(leaf))
}

fn evaluate_parts_impl<'a>(
    spn: &TemplateSpn,
    batch: &PartBatch,
    leaf: Option<impl Fn(usize, usize) -> &'a SoftLeaf>,
) -> Result<PartResults, ModelError> {
    let n = spn.template.size();
    let c = spn.num_classes;
    if batch.template != spn.template || batch.num_classes as usize != c {
        return Err(ModelError::Mismatch(format!(
            "a batch of {} parts over {} classes sent to the {} template over {c}",
            batch.template, batch.num_classes, spn.template
        )));
    }
    let len = batch.len();
    if batch.log_values.len() != len * n * c {
        return Err(ModelError::Mismatch(format!(
            "{} place values is not a whole number of {} parts",
            batch.log_values.len(),
            batch.template
        )));
    }
    if !batch.clamps.is_empty() && batch.clamps.len() != len * n {
        return Err(ModelError::Mismatch(format!(
            "{} clamps for {len} parts of {n} slots",
            batch.clamps.len()
        )));
    }
    let mut ev = Evidence::new(&spn.net, len);
    for p in 0..len {
        let lv = &batch.log_values[p * n * c..(p + 1) * n * c];
        let cl: &[u32] = if batch.clamps.is_empty() {
            &[]
        } else {
            &batch.clamps[p * n..(p + 1) * n]
        };
        match &leaf {
            Some(leaf) => {
                for s in 0..n {
                    let l = leaf(p, s);
                    debug_assert_eq!(
                        (l.log_weights(), l.hard()),
                        (
                            &lv[s * c..(s + 1) * c],
                            cl.get(s).copied().unwrap_or(MISSING)
                        )
                    );
                    ev.set_soft_leaf(p, VarId(s as u32), l)?;
                }
            }
            None => spn.fill(&mut ev, p, lv, cl)?,
        }
    }
    let mut out = PartResults {
        log_value: Vec::new(),
        log_clamped: Vec::new(),
        mpe_log_value: Vec::new(),
        mpe_assignment: Vec::new(),
    };
    if batch.outputs.clamped {
        let (lv, d) = spn.net.leaf_derivatives(&ev, 0)?;
        out.log_value = lv.output(0).to_vec();
        out.log_clamped = vec![f64::NEG_INFINITY; len * n * c];
        for p in 0..len {
            let ls = out.log_value[p];
            if ls == f64::NEG_INFINITY {
                continue;
            }
            for s in 0..n {
                let clamp = batch.clamps.get(p * n + s).copied().unwrap_or(MISSING);
                for k in 0..c {
                    if clamp != MISSING && clamp as usize != k {
                        continue;
                    }
                    out.log_clamped[(p * n + s) * c + k] = ls + d.get(VarId(s as u32), k as u32, p);
                }
            }
        }
    } else {
        out.log_value = spn.net.log_values(&ev)?.output(0).to_vec();
    }
    if batch.outputs.mpe {
        let m = spn.net.mpe(&ev, 0)?;
        out.mpe_assignment = vec![MISSING; len * n];
        for p in 0..len {
            for s in 0..n {
                out.mpe_assignment[p * n + s] = m.value(VarId(s as u32), p);
            }
        }
        out.mpe_log_value = m.log_value;
    }
    Ok(out)
}

/// The training parts EM needs to see, each once, with how often it occurs.
///
/// A slot whose class is known has for its leaf the indicator of that class
/// times that class's place value, so the value is a constant factor of the
/// part's SPN value, and a constant factor drops out of EM's normalised
/// counts. So every known slot's values are set to 0 here, and parts that
/// are then equal (the same classes, and the same values on their latent
/// slots, those of unknown class) become one sample, weighted by how often
/// it occurs, in the order first seen. Equal parts are common: a part with
/// every class known is equal to every other with the same classes, and a
/// part with a latent slot recurs in several training decompositions (and
/// a latent placeholder's values are all 0). On split 456-7 the 33,068
/// star4 parts become 5,614 samples with six classes and 349 with ten, so
/// EM can run to convergence (ARCHITECTURE.md, "Template SPNs keep their
/// tables sharp").
fn distinct_parts(samples: &[PartSample], num_classes: usize) -> (Vec<PartSample>, Vec<f64>) {
    let mut parts: Vec<PartSample> = Vec::new();
    let mut weights: Vec<f64> = Vec::new();
    let mut seen: HashMap<(Vec<u32>, Vec<u64>), usize> = HashMap::new();
    for s in samples {
        let mut log_values = s.log_values.clone();
        for (slot, &y) in s.classes.iter().enumerate() {
            if y != MISSING {
                for v in log_values
                    .iter_mut()
                    .skip(slot * num_classes)
                    .take(num_classes)
                {
                    *v = 0.0;
                }
            }
        }
        // Keyed by the bits: equal parts come from the same nodes' values.
        let key = (
            s.classes.clone(),
            log_values.iter().map(|v| v.to_bits()).collect(),
        );
        match seen.get(&key) {
            Some(&i) => weights[i] += 1.0,
            None => {
                seen.insert(key, parts.len());
                parts.push(PartSample {
                    log_values,
                    classes: s.classes.clone(),
                });
                weights.push(1.0);
            }
        }
    }
    (parts, weights)
}

#[cfg(test)]
mod tests {
    use super::*;
    use toponet_spn::logspace::log_sum_exp;

    fn trained(t: Template, c: usize) -> TemplateSpn {
        let mut spn = TemplateSpn::new(t, c, default_structure(t), 3).unwrap();
        // Random weights stand in for training.
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        spn.net.randomize(&mut rng);
        spn
    }

    fn batch(t: Template, c: usize, parts: usize, clamps: bool) -> PartBatch {
        let n = t.size();
        let mut log_values = Vec::new();
        for i in 0..parts * n * c {
            log_values.push(-((i * 7919 % 13) as f64) * 0.7 - 3.0);
        }
        let clamps = if clamps {
            (0..parts * n)
                .map(|i| if i % 3 == 1 { (i % c) as u32 } else { MISSING })
                .collect()
        } else {
            Vec::new()
        };
        PartBatch {
            template: t,
            num_classes: c as u32,
            log_values,
            clamps,
            outputs: PartOutputs::ALL,
        }
    }

    /// Log value of the SPN with every slot hard-clamped (sum and max mode).
    fn clamped_value(spn: &TemplateSpn, lv: &[f64], y: &[u32], max: bool) -> f64 {
        let mut ev = Evidence::new(&spn.net, 1);
        spn.fill(&mut ev, 0, lv, y).unwrap();
        let r = if max {
            spn.net.log_max_values(&ev).unwrap()
        } else {
            spn.net.log_values(&ev).unwrap()
        };
        r.get(0, 0)
    }

    fn assignments(n: usize, c: usize) -> Vec<Vec<u32>> {
        let mut out = vec![vec![]];
        for _ in 0..n {
            out = out
                .into_iter()
                .flat_map(|a| {
                    (0..c as u32).map(move |k| {
                        let mut b = a.clone();
                        b.push(k);
                        b
                    })
                })
                .collect();
        }
        out
    }

    #[test]
    fn the_contract_matches_brute_force_enumeration() {
        let c = 3;
        for t in [
            Template::Singleton,
            Template::Pair,
            Template::Three,
            Template::Star3,
            Template::Four,
        ] {
            let spn = trained(t, c);
            let n = t.size();
            for with_clamps in [false, true] {
                let b = batch(t, c, 5, with_clamps);
                let r = evaluate_parts(&spn, &b).unwrap();
                for p in 0..5 {
                    let lv = &b.log_values[p * n * c..(p + 1) * n * c];
                    let cl = |s: usize| b.clamps.get(p * n + s).copied().unwrap_or(MISSING);
                    let consistent: Vec<Vec<u32>> = assignments(n, c)
                        .into_iter()
                        .filter(|y| (0..n).all(|s| cl(s) == MISSING || cl(s) == y[s]))
                        .collect();
                    let vals: Vec<f64> = consistent
                        .iter()
                        .map(|y| clamped_value(&spn, lv, y, false))
                        .collect();
                    let ls = log_sum_exp(&vals).unwrap();
                    assert!((r.log_value[p] - ls).abs() < 1e-9, "{t} log S");
                    for s in 0..n {
                        for k in 0..c as u32 {
                            let sel: Vec<f64> = consistent
                                .iter()
                                .zip(&vals)
                                .filter(|(y, _)| y[s] == k)
                                .map(|(_, v)| *v)
                                .collect();
                            let want = log_sum_exp(&sel).unwrap();
                            let got = r.log_clamped[(p * n + s) * c + k as usize];
                            if want == f64::NEG_INFINITY {
                                assert_eq!(got, f64::NEG_INFINITY);
                            } else {
                                assert!(
                                    (got - want).abs() < 1e-9,
                                    "{t} slot {s} class {k}: {got} vs {want}"
                                );
                            }
                        }
                    }
                    let (best, best_y) = consistent
                        .iter()
                        .map(|y| (clamped_value(&spn, lv, y, true), y))
                        .fold((f64::NEG_INFINITY, None), |a, (v, y)| {
                            if v > a.0 { (v, Some(y)) } else { a }
                        });
                    assert!((r.mpe_log_value[p] - best).abs() < 1e-9, "{t} MPE");
                    let got_y = &r.mpe_assignment[p * n..(p + 1) * n];
                    let got_v = clamped_value(&spn, lv, got_y, true);
                    assert!(
                        (got_v - best).abs() < 1e-9,
                        "{t} MPE assignment {got_y:?} vs {best_y:?}"
                    );
                }
            }
        }
    }

    /// Leaves made ahead per slot give the bits of the plain contract, with
    /// and without clamps.
    #[test]
    fn leaves_made_ahead_give_the_plain_bits() {
        let c = 3;
        for t in [
            Template::Singleton,
            Template::Pair,
            Template::Three,
            Template::Star4,
        ] {
            let spn = trained(t, c);
            let n = t.size();
            for with_clamps in [false, true] {
                let b = batch(t, c, 70, with_clamps);
                let leaves: Vec<SoftLeaf> = (0..70 * n)
                    .map(|ps| {
                        let clamp = b.clamps.get(ps).copied().unwrap_or(MISSING);
                        SoftLeaf::new(&b.log_values[ps * c..(ps + 1) * c], clamp).unwrap()
                    })
                    .collect();
                let plain = evaluate_parts(&spn, &b).unwrap();
                let ahead =
                    evaluate_parts_with_leaves(&spn, &b, |p, s| &leaves[p * n + s]).unwrap();
                let bits = |r: &PartResults| -> Vec<u64> {
                    r.log_value
                        .iter()
                        .chain(&r.log_clamped)
                        .chain(&r.mpe_log_value)
                        .map(|x| x.to_bits())
                        .chain(r.mpe_assignment.iter().map(|&a| a as u64))
                        .collect()
                };
                assert_eq!(bits(&plain), bits(&ahead), "{t} clamps {with_clamps}");
            }
        }
    }

    #[test]
    fn malformed_batches_are_errors() {
        let spn = trained(Template::Pair, 3);
        let mut b = batch(Template::Pair, 3, 2, false);
        b.log_values.pop();
        assert!(evaluate_parts(&spn, &b).is_err());
        let mut b = batch(Template::Pair, 3, 2, true);
        b.clamps.pop();
        assert!(evaluate_parts(&spn, &b).is_err());
        let b = batch(Template::Three, 3, 2, false);
        assert!(evaluate_parts(&spn, &b).is_err());
        let mut b = batch(Template::Pair, 3, 2, true);
        b.clamps[0] = 7;
        assert!(evaluate_parts(&spn, &b).is_err());
    }

    #[test]
    fn a_saved_template_spn_loads_back_equal() {
        let spn = trained(Template::Three, 4);
        let back = TemplateSpn::from_bytes(&spn.to_bytes()).unwrap();
        assert_eq!(back, spn);
        let mut bytes = spn.to_bytes();
        bytes[5] = 99;
        assert!(TemplateSpn::from_bytes(&bytes).is_err());
        assert!(TemplateSpn::from_bytes(b"nope").is_err());
    }

    /// EM on the distinct parts, weighted by their counts, gives the
    /// weights EM on every part gives.
    #[test]
    fn training_on_distinct_parts_is_training_on_every_part() {
        use rand::Rng;
        let (t, c) = (Template::Three, 3);
        let mut r = ChaCha8Rng::seed_from_u64(5);
        let samples: Vec<PartSample> = (0..400)
            .map(|i| PartSample {
                // Every seventh part has a latent middle slot.
                classes: (0..3)
                    .map(|s| {
                        if i % 7 == 0 && s == 1 {
                            MISSING
                        } else {
                            r.random_range(0..c) as u32
                        }
                    })
                    .collect(),
                log_values: (0..3 * c).map(|_| -5.0 * r.random::<f64>()).collect(),
            })
            .collect();
        // A part with a latent slot recurs, as in several decompositions.
        let latent: Vec<PartSample> = samples
            .iter()
            .filter(|s| s.classes.contains(&MISSING))
            .cloned()
            .collect();
        let mut samples = samples;
        samples.extend(latent.iter().cloned());
        let (parts, weights) = distinct_parts(&samples, c);
        assert!(
            parts.len() <= latent.len() + c * c * c,
            "{} distinct parts",
            parts.len()
        );
        assert_eq!(weights.iter().sum::<f64>(), samples.len() as f64);
        let cfg = TemplateTrainConfig {
            em: EmConfig {
                iterations: 15,
                prior: 0.01,
            },
            seed: 4,
        };
        let mut a = TemplateSpn::new(t, c, default_structure(t), 4).unwrap();
        let mut b = a.clone();
        a.train(&samples, &cfg).unwrap();
        let mut ev = Evidence::new(&b.net, samples.len());
        for (i, s) in samples.iter().enumerate() {
            b.fill(&mut ev, i, &s.log_values, &s.classes).unwrap();
        }
        b.random_start(cfg.seed);
        toponet_spn::learn::soft_em(&mut b.net, &ev, 0, &cfg.em).unwrap();
        let moved = a.net.params().iter().zip(b.net.params());
        let mut largest = 0.0f64;
        for (x, y) in moved {
            largest = largest.max((x - y).abs());
        }
        assert!(largest < 1e-9, "weights differ by {largest}");
        // A malformed part is refused, even beside well-formed ones.
        let mut bad = samples.clone();
        bad[3].log_values.pop();
        assert!(b.clone().train(&bad, &cfg).is_err());
        bad[3] = samples[3].clone();
        bad[5].classes.pop();
        assert!(b.clone().train(&bad, &cfg).is_err());
        // Not the start: EM moved the weights.
        let mut start = a.clone();
        start.random_start(cfg.seed);
        assert_ne!(start.net.params(), a.net.params());
    }

    #[test]
    fn training_learns_the_class_co_occurrence_of_pairs() {
        // Pairs of equal classes only: after EM, equal pairs must dominate.
        let c = 3;
        let samples: Vec<PartSample> = (0..300)
            .map(|i| PartSample {
                log_values: vec![0.0; 2 * c],
                classes: vec![(i % c) as u32, (i % c) as u32],
            })
            .collect();
        let mut spn =
            TemplateSpn::new(Template::Pair, c, default_structure(Template::Pair), 1).unwrap();
        let hist = spn
            .train(&samples, &TemplateTrainConfig::default())
            .unwrap();
        assert!(hist.last().unwrap() > hist.first().unwrap());
        let lv = vec![0.0; 2 * c];
        let same = clamped_value(&spn, &lv, &[1, 1], false);
        let diff = clamped_value(&spn, &lv, &[1, 2], false);
        assert!(same > diff + 3.0, "same {same} diff {diff}");
    }
}
