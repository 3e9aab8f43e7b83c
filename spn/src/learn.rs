//! Learning, seeded and reproducible: soft EM (expected counts from the
//! derivative pass), hard EM (counts of MPE back-tracks), and Adam on
//! softmax-parametrised weights, for a generative log-likelihood or a
//! discriminative cross-entropy over a set of class roots.
//!
//! Weights stay normalised: EM normalises counts, Adam keeps logits and
//! writes back their softmax after every step.

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::Error;
use crate::eval::{self, Mode};
use crate::evidence::{Evidence, MISSING};
use crate::infer::DEFAULT_CHUNK;
use crate::network::Network;
use crate::pool;

/// What the learner maximises.
#[derive(Clone, Debug, PartialEq)]
pub enum Objective {
    /// `sum_b log R_o(x_b)` for one output `o`.
    Generative {
        /// The output (root) modelled.
        output: usize,
    },
    /// `sum_b w_b log R_o(x_b)`: [`Objective::Generative`] with sample `b`
    /// counted `w_b` times, so identical samples can be evaluated once.
    WeightedGenerative {
        /// The output (root) modelled.
        output: usize,
        /// One finite, non-negative weight per sample.
        weights: Vec<f64>,
    },
    /// `sum_b sum_c q_b(c) log P(c | x_b)` with `P(c | x)` proportional to
    /// `R_c(x)` (uniform class prior), the classes being the outputs
    /// `classes`, and the target `q_b` the label `y_b` smoothed:
    /// `(1 - smoothing) [c = y_b] + smoothing / C`. With `smoothing` 0 it is
    /// the log-likelihood `sum_b log P(y_b | x_b)`. Samples labelled
    /// `MISSING` are ignored.
    Discriminative {
        /// The class roots, one output index per class.
        classes: Vec<usize>,
        /// The class of each sample (an index into `classes`) or `MISSING`.
        labels: Vec<u32>,
        /// Label smoothing, in `[0, 1)`.
        smoothing: f64,
    },
}

/// Objective value and parameter gradient `dF/dW` (linear weights) summed
/// over the batch.
pub fn gradient(net: &Network, ev: &Evidence, obj: &Objective) -> Result<(f64, Vec<f64>), Error> {
    gradient_fused(net, ev, obj, true)
}

/// One finite, non-negative weight per sample.
fn check_weights(weights: &[f64], samples: usize) -> Result<(), Error> {
    if weights.len() != samples {
        return Err(Error::Mismatch(format!(
            "{} weights for {samples} samples",
            weights.len()
        )));
    }
    match weights.iter().find(|w| !(w.is_finite() && **w >= 0.0)) {
        Some(w) => Err(Error::Mismatch(format!(
            "sample weight {w} is not finite and non-negative"
        ))),
        None => Ok(()),
    }
}

/// [`gradient`] with products fused into their sums (see
/// `LiveLayout::stored`) or every block stored; both give the same bits.
fn gradient_fused(
    net: &Network,
    ev: &Evidence,
    obj: &Objective,
    fuse: bool,
) -> Result<(f64, Vec<f64>), Error> {
    if !ev.matches(net) {
        return Err(Error::Mismatch(
            "evidence was made for a different network".into(),
        ));
    }
    match obj {
        Objective::Generative { output } | Objective::WeightedGenerative { output, .. }
            if *output >= net.outputs.len() =>
        {
            return Err(Error::Mismatch(format!("no output {output}")));
        }
        Objective::WeightedGenerative { weights, .. } => check_weights(weights, ev.len())?,
        Objective::Discriminative {
            classes,
            labels,
            smoothing,
        } => {
            if !(0.0..1.0).contains(smoothing) {
                return Err(Error::Mismatch(format!(
                    "label smoothing {smoothing} is outside [0, 1)"
                )));
            }
            if labels.len() != ev.len() {
                return Err(Error::Mismatch(format!(
                    "{} labels for {} samples",
                    labels.len(),
                    ev.len()
                )));
            }
            if let Some(c) = classes.iter().find(|&&c| c >= net.outputs.len()) {
                return Err(Error::Mismatch(format!("no output {c}")));
            }
            if let Some(l) = labels
                .iter()
                .find(|&&l| l != MISSING && l as usize >= classes.len())
            {
                return Err(Error::Mismatch(format!("label {l} out of range")));
            }
        }
        _ => {}
    }
    let len = ev.len();
    let chunk_list: Vec<(usize, usize)> = (0..len.div_ceil(DEFAULT_CHUNK))
        .map(|c| {
            (
                c * DEFAULT_CHUNK,
                DEFAULT_CHUNK.min(len - c * DEFAULT_CHUNK),
            )
        })
        .collect();
    let layout = eval::LiveLayout::stored(net, fuse);
    // Each chunk's gradient goes to its own row of one buffer kept by this
    // thread's pool (a fresh one per call would fault in every page), and
    // the rows are added in chunk order, so the result does not depend on
    // which thread ran which chunk.
    let np = net.params.len();
    let stride = np.max(1);
    let mut rows = pool::take(chunk_list.len() * stride);
    let fs: Vec<f64> = chunk_list
        .into_par_iter()
        .zip(rows.par_chunks_mut(stride))
        .map(|((start, n), g)| {
            let g = &mut g[..np];
            let pass = eval::forward(net, ev, &layout, start, n, Mode::Sum);
            let lv = |o: usize, i: usize| {
                let out = net.outputs[o];
                pass.log_value(out.block.index(), out.channel as usize, i)
            };
            match obj {
                Objective::Generative { output } => {
                    let f: f64 = (0..n).map(|i| lv(*output, i)).sum();
                    let o = *output;
                    eval::backward(
                        net,
                        ev,
                        &pass,
                        &|oo, _| if oo == o { 1.0 } else { 0.0 },
                        Some(g),
                        false,
                    );
                    f
                }
                Objective::WeightedGenerative { output, weights } => {
                    let w = &weights[start..start + n];
                    // A zero weight must not turn a zero-probability
                    // sample's -inf into NaN.
                    let f: f64 = (0..n)
                        .filter(|&i| w[i] > 0.0)
                        .map(|i| w[i] * lv(*output, i))
                        .sum();
                    let o = *output;
                    eval::backward(
                        net,
                        ev,
                        &pass,
                        &|oo, i| if oo == o { w[i] } else { 0.0 },
                        Some(g),
                        false,
                    );
                    f
                }
                Objective::Discriminative {
                    classes,
                    labels,
                    smoothing,
                } => {
                    // seeds[i][c] = q(c) - P(c | x), q the smoothed target.
                    let nc = classes.len();
                    let (keep, spread) = (1.0 - smoothing, smoothing / nc as f64);
                    let mut seeds = vec![0.0; n * net.outputs.len()];
                    let mut f = 0.0;
                    for i in 0..n {
                        let y = labels[start + i];
                        if y == MISSING {
                            continue;
                        }
                        let l: Vec<f64> = classes.iter().map(|&c| lv(c, i)).collect();
                        let m = l.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                        if !m.is_finite() {
                            continue;
                        }
                        let z: f64 = l.iter().map(|x| (x - m).exp()).sum::<f64>().ln() + m;
                        if *smoothing > 0.0 {
                            // A class far below the others has log P = -inf
                            // and takes the objective with it: the smoothed
                            // target asks for every class to stay possible.
                            f += keep * (l[y as usize] - z)
                                + spread * l.iter().map(|x| x - z).sum::<f64>();
                        } else {
                            f += l[y as usize] - z;
                        }
                        for c in 0..nc {
                            let p = (l[c] - z).exp();
                            let q = if c == y as usize {
                                keep + spread
                            } else {
                                spread
                            };
                            seeds[i * net.outputs.len() + classes[c]] += q - p;
                        }
                    }
                    let no = net.outputs.len();
                    eval::backward(net, ev, &pass, &|oo, i| seeds[i * no + oo], Some(g), false);
                    f
                }
            }
        })
        .collect();
    let total = fs.iter().fold(0.0, |a, &f| a + f);
    // grad = ((0 + g_0) + g_1) + ..., in slices on the pool.
    const SLICE: usize = 1 << 14;
    let mut grad = vec![0.0; np];
    grad.par_chunks_mut(SLICE).enumerate().for_each(|(s, out)| {
        for c in 0..fs.len() {
            let g = &rows[c * stride + s * SLICE..][..out.len()];
            for (a, &b) in out.iter_mut().zip(g) {
                *a += b;
            }
        }
    });
    pool::give(rows);
    Ok((total, grad))
}

/// Settings of EM.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EmConfig {
    /// Number of E+M rounds.
    pub iterations: usize,
    /// Additive (Dirichlet) smoothing of the counts of every row that some
    /// sample reached. With 0 the training log-likelihood never decreases.
    /// A row no sample reached (all counts 0) keeps its weights, whatever
    /// the prior.
    pub prior: f64,
}

impl Default for EmConfig {
    fn default() -> Self {
        EmConfig {
            iterations: 20,
            prior: 0.0,
        }
    }
}

/// Soft EM on `sum_b log R_output(x_b)`; returns the mean training
/// log-likelihood before each iteration and after the last one.
pub fn soft_em(
    net: &mut Network,
    ev: &Evidence,
    output: usize,
    cfg: &EmConfig,
) -> Result<Vec<f64>, Error> {
    em_rounds(net, ev, output, None, cfg)
}

/// [`soft_em`] with sample `b` counted `weights[b]` times
/// ([`Objective::WeightedGenerative`]): the same rounds as on the samples
/// repeated, in one evaluation of each. The history is the weighted mean.
pub fn soft_em_weighted(
    net: &mut Network,
    ev: &Evidence,
    output: usize,
    weights: &[f64],
    cfg: &EmConfig,
) -> Result<Vec<f64>, Error> {
    em_rounds(net, ev, output, Some(weights), cfg)
}

/// The rounds of [`soft_em`] (no weights) and [`soft_em_weighted`].
fn em_rounds(
    net: &mut Network,
    ev: &Evidence,
    output: usize,
    weights: Option<&[f64]>,
    cfg: &EmConfig,
) -> Result<Vec<f64>, Error> {
    let obj = match weights {
        Some(w) => Objective::WeightedGenerative {
            output,
            weights: w.to_vec(),
        },
        None => Objective::Generative { output },
    };
    if output >= net.outputs.len() {
        return Err(Error::Mismatch(format!("no output {output}")));
    }
    if let Some(w) = weights {
        check_weights(w, ev.len())?;
    }
    let mut history = Vec::with_capacity(cfg.iterations + 1);
    let n = match weights {
        Some(w) => w.iter().sum::<f64>(),
        None => ev.len() as f64,
    };
    let n = if n > 0.0 { n } else { 1.0 };
    for _ in 0..cfg.iterations {
        let (f, g) = gradient(net, ev, &obj)?;
        history.push(f / n);
        // Expected counts: W * dF/dW.
        let counts: Vec<f64> = net.params.iter().zip(&g).map(|(w, d)| w * d).collect();
        m_step(net, &counts, cfg.prior);
    }
    let ll = net.log_values(ev)?;
    let f: f64 = match weights {
        Some(w) => ll
            .output(output)
            .iter()
            .zip(w)
            .filter(|(_, w)| **w > 0.0)
            .map(|(l, w)| w * l)
            .sum(),
        None => ll.output(output).iter().sum(),
    };
    history.push(f / n);
    Ok(history)
}

/// Hard (Viterbi) EM: counts of the edges and leaf values on each sample's
/// MPE back-track; `prior` should be positive so unused weights survive.
/// Returns the mean training log-likelihood before each iteration and after the last.
pub fn hard_em(
    net: &mut Network,
    ev: &Evidence,
    output: usize,
    cfg: &EmConfig,
) -> Result<Vec<f64>, Error> {
    if output >= net.outputs.len() {
        return Err(Error::Mismatch(format!("no output {output}")));
    }
    let mut history = Vec::with_capacity(cfg.iterations + 1);
    let len = ev.len();
    let n = len.max(1) as f64;
    for _ in 0..cfg.iterations {
        let ll = net.log_values(ev)?;
        history.push(ll.output(output).iter().sum::<f64>() / n);
        let chunk_list: Vec<(usize, usize)> = (0..len.div_ceil(DEFAULT_CHUNK))
            .map(|c| {
                (
                    c * DEFAULT_CHUNK,
                    DEFAULT_CHUNK.min(len - c * DEFAULT_CHUNK),
                )
            })
            .collect();
        let net_ref: &Network = net;
        let layout = eval::LiveLayout::stored(net_ref, false);
        let parts: Vec<Vec<f64>> = chunk_list
            .into_par_iter()
            .map(|(start, k)| {
                let pass = eval::forward(net_ref, ev, &layout, start, k, Mode::Max);
                let mut assign = vec![MISSING; net_ref.vars.len() * k];
                let mut counts = vec![0.0; net_ref.params.len()];
                eval::traceback(net_ref, ev, &pass, output, &mut assign, &mut |p| {
                    counts[p] += 1.0
                });
                counts
            })
            .collect();
        let mut counts = vec![0.0; net.params.len()];
        for c in parts {
            for (a, b) in counts.iter_mut().zip(&c) {
                *a += b;
            }
        }
        m_step(net, &counts, cfg.prior);
    }
    let ll = net.log_values(ev)?;
    history.push(ll.output(output).iter().sum::<f64>() / n);
    Ok(history)
}

fn m_step(net: &mut Network, counts: &[f64], prior: f64) {
    // Disjoint field borrows: no copy of the structure per M-step.
    let Network { blocks, params, .. } = net;
    for b in blocks.iter() {
        let cols = b.inputs as usize;
        if b.num_params() == 0 {
            continue;
        }
        for r in 0..b.channels as usize {
            let o = b.param_offset + r * cols;
            let c = &counts[o..o + cols];
            // A row no sample reached keeps its weights: EM on one class's
            // data must not reset the rows of the other classes' sub-networks.
            let reached: f64 = c.iter().map(|x| x.max(0.0)).sum();
            let total: f64 = c.iter().map(|x| x.max(0.0) + prior).sum();
            if reached > 0.0 && total.is_finite() {
                for j in 0..cols {
                    params[o + j] = (c[j].max(0.0) + prior) / total;
                }
            }
        }
    }
}

/// Settings of Adam.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamConfig {
    /// Step size.
    pub learning_rate: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator guard.
    pub epsilon: f64,
    /// Passes over the data.
    pub epochs: usize,
    /// Samples per step.
    pub batch_size: usize,
    /// Seed of the mini-batch shuffling.
    pub seed: u64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            learning_rate: 0.05,
            beta1: 0.9,
            beta2: 0.999,
            epsilon: 1e-8,
            epochs: 10,
            batch_size: 128,
            seed: 0,
        }
    }
}

/// Adam state over the logits of every parameter row.
#[derive(Clone, Debug)]
pub struct Adam {
    cfg: AdamConfig,
    logits: Vec<f64>,
    m: Vec<f64>,
    v: Vec<f64>,
    step: u64,
}

impl Adam {
    /// Starts from the network's current weights.
    pub fn new(net: &Network, cfg: AdamConfig) -> Self {
        let logits = net.params.iter().map(|w| w.max(1e-300).ln()).collect();
        let n = net.params.len();
        Adam {
            cfg,
            logits,
            m: vec![0.0; n],
            v: vec![0.0; n],
            step: 0,
        }
    }

    /// One ascent step on `obj` over the batch `ev`; returns the objective
    /// (before the step) per sample, a weighted objective's per unit of
    /// weight (so a sample of weight 2 counts as that sample twice).
    pub fn step(
        &mut self,
        net: &mut Network,
        ev: &Evidence,
        obj: &Objective,
    ) -> Result<f64, Error> {
        let (f, g) = gradient(net, ev, obj)?;
        self.step += 1;
        let c = self.cfg;
        let scale = match batch_mass(obj, ev) {
            m if m > 0.0 => 1.0 / m,
            _ => 1.0,
        };
        let bc1 = 1.0 - c.beta1.powi(self.step as i32);
        let bc2 = 1.0 - c.beta2.powi(self.step as i32);
        // Disjoint field borrows: no copy of the structure per step.
        let Network { blocks, params, .. } = net;
        for b in blocks.iter() {
            let cols = b.inputs as usize;
            if b.num_params() == 0 {
                continue;
            }
            for r in 0..b.channels as usize {
                let o = b.param_offset + r * cols;
                // d/d logit_j = W_j G_j - W_j sum_k W_k G_k
                let flow: f64 = (0..cols).map(|j| params[o + j] * g[o + j]).sum();
                for j in 0..cols {
                    let w = params[o + j];
                    let d = scale * (w * g[o + j] - w * flow);
                    self.m[o + j] = c.beta1 * self.m[o + j] + (1.0 - c.beta1) * d;
                    self.v[o + j] = c.beta2 * self.v[o + j] + (1.0 - c.beta2) * d * d;
                    let mh = self.m[o + j] / bc1;
                    let vh = self.v[o + j] / bc2;
                    self.logits[o + j] += c.learning_rate * mh / (vh.sqrt() + c.epsilon);
                }
                let row = &self.logits[o..o + cols];
                let mx = row.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let z: f64 = row.iter().map(|x| (x - mx).exp()).sum();
                for j in 0..cols {
                    params[o + j] = (self.logits[o + j] - mx).exp() / z;
                }
            }
        }
        Ok(f * scale)
    }

    /// Runs `epochs` passes of shuffled mini-batches (seeded), calling
    /// `on_epoch(epoch, mean objective)` after each; returns the history.
    pub fn fit(
        &mut self,
        net: &mut Network,
        ev: &Evidence,
        obj: &Objective,
        on_epoch: &mut dyn FnMut(usize, f64),
    ) -> Result<Vec<f64>, Error> {
        let mut rng = ChaCha8Rng::seed_from_u64(self.cfg.seed);
        let mut order: Vec<usize> = (0..ev.len()).collect();
        let mut history = Vec::new();
        for epoch in 0..self.cfg.epochs {
            order.shuffle(&mut rng);
            let mut total = 0.0;
            let mut count = 0.0;
            for batch in order.chunks(self.cfg.batch_size.max(1)) {
                let sub = subset(net, ev, batch)?;
                let sub_obj = match obj {
                    Objective::Generative { output } => Objective::Generative { output: *output },
                    Objective::WeightedGenerative { output, weights } => {
                        Objective::WeightedGenerative {
                            output: *output,
                            weights: batch.iter().map(|&i| weights[i]).collect(),
                        }
                    }
                    Objective::Discriminative {
                        classes,
                        labels,
                        smoothing,
                    } => Objective::Discriminative {
                        classes: classes.clone(),
                        labels: batch.iter().map(|&i| labels[i]).collect(),
                        smoothing: *smoothing,
                    },
                };
                let f = self.step(net, &sub, &sub_obj)?;
                let mass = batch_mass(&sub_obj, &sub);
                total += f * mass;
                count += mass;
            }
            let mean = if count > 0.0 { total / count } else { 0.0 };
            history.push(mean);
            on_epoch(epoch, mean);
        }
        Ok(history)
    }
}

/// How much a batch counts: its total weight under a weighted objective,
/// else its number of samples.
fn batch_mass(obj: &Objective, ev: &Evidence) -> f64 {
    match obj {
        Objective::WeightedGenerative { weights, .. } => weights.iter().sum(),
        _ => ev.len() as f64,
    }
}

/// The samples `idx` of `ev`, as a new batch.
pub fn subset(net: &Network, ev: &Evidence, idx: &[usize]) -> Result<Evidence, Error> {
    let mut out = Evidence::new(net, idx.len());
    for (to, &from) in idx.iter().enumerate() {
        out.copy_sample(to, ev, from)?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::generate::Dense;
    use crate::{NetworkBuilder, VarId};
    use rand::Rng;

    /// Fusing a product into its sum changes where values live, not what
    /// is computed: the gradient is the same to the bit.
    #[test]
    fn fused_and_stored_gradients_are_identical() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut b = NetworkBuilder::new();
        let vars: Vec<VarId> = (0..24).map(|_| b.variable(3)).collect();
        let leaves: Vec<_> = vars.iter().map(|&v| b.indicator(v).unwrap()).collect();
        let g = Dense {
            decompositions: 2,
            subsets: 2,
            mixtures: 3,
            input_mixtures: 2,
        };
        let mut roots = Vec::new();
        for _ in 0..3 {
            roots.push(g.generate(&mut b, &leaves, 1, &mut rng).unwrap());
        }
        for r in roots {
            b.output(r, 0).unwrap();
        }
        let mut net = b.build().unwrap();
        net.randomize(&mut rng);
        let n = 150;
        let mut ev = Evidence::new(&net, n);
        for i in 0..n {
            for &v in &vars {
                let x = if rng.random::<f64>() < 0.2 {
                    MISSING
                } else {
                    rng.random_range(0..3)
                };
                ev.set(i, v, x).unwrap();
            }
        }
        let layout = eval::LiveLayout::stored(&net, true);
        assert!(
            layout.fused_count() > 0 && layout.fused_in_wide_sums(&net) > 0,
            "the test network must have fusable products, some under sums of several children"
        );
        let objs = [
            Objective::Generative { output: 1 },
            Objective::Discriminative {
                classes: vec![0, 1, 2],
                labels: (0..n).map(|i| (i % 3) as u32).collect(),
                smoothing: 0.0,
            },
        ];
        for obj in &objs {
            let (f1, g1) = gradient_fused(&net, &ev, obj, true).unwrap();
            let (f0, g0) = gradient_fused(&net, &ev, obj, false).unwrap();
            assert_eq!(f1.to_bits(), f0.to_bits());
            assert_eq!(g1.len(), g0.len());
            for (k, (a, b)) in g1.iter().zip(&g0).enumerate() {
                assert_eq!(a.to_bits(), b.to_bits(), "weight {k}: {a} vs {b}");
            }
        }
    }
}
