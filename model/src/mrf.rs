//! The baseline of the paper: local place SPNs plus a pairwise Markov random
//! field over the same graph, solved by loopy belief propagation.
//!
//! - Unary potentials: the local likelihoods `P(x_i | y_i = c)`; a
//!   placeholder's are uniform (1).
//! - Pairwise potential: symmetric class co-occurrence counts over the edges
//!   of the training maps whose two ends have known classes, with every
//!   unseen pair set to 1, normalised to sum to 1.
//! - Sum-product BP in the log domain, sequential random schedule (every
//!   iteration updates every directed message once, in a fresh random order,
//!   as libDAI's `SEQRND`), messages normalised, converged when no message
//!   moves by more than the tolerance (max absolute change of its normalised
//!   linear values), as libDAI's BP was run with `tol = 1e-9`.
//! - Novelty score: the Bethe approximation of `log Z`, the log partition
//!   function, which is `log P(x)` of the MRF up to the normalisation of the
//!   potentials; exact on trees.

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use crate::error::ModelError;
use crate::graph::{Adjacency, SemanticGraph};

/// Pairwise class co-occurrence potentials learned from training maps.
#[derive(Clone, Debug, PartialEq)]
pub struct CooccurrenceMrf {
    num_classes: usize,
    /// `[a * C + b]`: `log psi(a, b)`, symmetric.
    log_pairwise: Vec<f64>,
}

/// Settings of loopy belief propagation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BpConfig {
    /// Stop when no message changes by more than this.
    pub tolerance: f64,
    /// Iteration cap (one iteration updates every directed message once).
    pub max_iterations: usize,
    /// Seed of the random schedule.
    pub seed: u64,
}

impl Default for BpConfig {
    fn default() -> Self {
        BpConfig {
            tolerance: 1e-9,
            max_iterations: 1000,
            seed: 0,
        }
    }
}

/// What BP returns for one map.
#[derive(Clone, Debug, PartialEq)]
pub struct BpResult {
    /// `[node * C + c]`: the node beliefs (approximate marginals).
    pub marginals: Vec<f64>,
    /// Iterations run.
    pub iterations: usize,
    /// Whether the tolerance was reached before the cap.
    pub converged: bool,
    /// Bethe approximation of `log Z = log sum_y prod_i phi_i prod_ij psi_ij`.
    pub log_partition: f64,
}

impl BpResult {
    /// The belief of `node`.
    pub fn marginal(&self, node: usize, num_classes: usize) -> &[f64] {
        &self.marginals[node * num_classes..(node + 1) * num_classes]
    }

    /// The most probable class of every node by its belief.
    pub fn argmax(&self, num_classes: usize) -> Vec<usize> {
        self.marginals
            .chunks(num_classes.max(1))
            .map(crate::metrics::argmax)
            .collect()
    }
}

impl CooccurrenceMrf {
    /// Potentials from the edges of `graphs` whose two ends have known classes.
    pub fn train(graphs: &[SemanticGraph]) -> Result<Self, ModelError> {
        let c = graphs
            .first()
            .map(SemanticGraph::num_classes)
            .ok_or_else(|| ModelError::Mismatch("no training maps".into()))?;
        let mut counts = vec![0.0f64; c * c];
        for g in graphs {
            if g.num_classes() != c {
                return Err(ModelError::Mismatch(
                    "training maps with different class counts".into(),
                ));
            }
            for (a, b) in g.edges() {
                if let (Some(x), Some(y)) = (g.node(a).class, g.node(b).class) {
                    let (x, y) = (x as usize, y as usize);
                    counts[x * c + y] += 1.0;
                    counts[y * c + x] += 1.0;
                }
            }
        }
        Ok(Self::from_counts(c, &counts))
    }

    /// Potentials from symmetric co-occurrence counts `[a * C + b]`; zero
    /// counts become 1, then all are normalised to sum to 1.
    pub fn from_counts(num_classes: usize, counts: &[f64]) -> Self {
        let fixed: Vec<f64> = counts
            .iter()
            .map(|&x| if x > 0.0 { x } else { 1.0 })
            .collect();
        let z: f64 = fixed.iter().sum();
        CooccurrenceMrf {
            num_classes,
            log_pairwise: fixed.iter().map(|x| (x / z).ln()).collect(),
        }
    }

    /// Number of classes.
    pub fn num_classes(&self) -> usize {
        self.num_classes
    }

    /// `log psi(a, b)`.
    pub fn log_pairwise(&self, a: usize, b: usize) -> f64 {
        self.log_pairwise[a * self.num_classes + b]
    }

    /// Loopy BP on `g` with its place values as unaries.
    pub fn infer(&self, g: &SemanticGraph, cfg: &BpConfig) -> Result<BpResult, ModelError> {
        let c = self.num_classes;
        if g.num_classes() != c {
            return Err(ModelError::Mismatch(format!(
                "a map over {} classes for an MRF over {c}",
                g.num_classes()
            )));
        }
        let n = g.len();
        // Directed messages: index of (i -> j) for each neighbour slot.
        let mut msg_offset = Vec::with_capacity(n + 1);
        let mut off = 0;
        for i in 0..n {
            msg_offset.push(off);
            off += g.neighbours(i).len();
        }
        msg_offset.push(off);
        // reverse[m] = index of (j -> i) for m = (i -> j).
        let mut reverse = vec![0usize; off];
        for i in 0..n {
            for (s, &j) in g.neighbours(i).iter().enumerate() {
                let back = g
                    .neighbours(j)
                    .iter()
                    .position(|&x| x == i)
                    .ok_or_else(|| ModelError::Mismatch("adjacency is not symmetric".into()))?;
                reverse[msg_offset[i] + s] = msg_offset[j] + back;
            }
        }
        let uniform = -(c as f64).ln();
        let mut msgs = vec![uniform; off * c];
        let mut order: Vec<(usize, usize)> = (0..n)
            .flat_map(|i| (0..g.neighbours(i).len()).map(move |s| (i, s)))
            .collect();
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let mut buf = vec![0.0; c];
        let mut new = vec![0.0; c];
        let mut iterations = 0;
        let mut converged = off == 0;
        while !converged && iterations < cfg.max_iterations {
            iterations += 1;
            order.shuffle(&mut rng);
            let mut max_change = 0.0f64;
            for &(i, s) in &order {
                // m_{i->j}(y_j) = lse_{y_i} [phi_i(y_i) + psi(y_i, y_j) + sum_{k != j} m_{k->i}(y_i)]
                let m_ij = msg_offset[i] + s;
                let excluded = reverse[m_ij];
                buf.copy_from_slice(g.log_values(i));
                for t in 0..g.neighbours(i).len() {
                    let m_ki = reverse[msg_offset[i] + t];
                    if m_ki == excluded {
                        continue;
                    }
                    for (b, m) in buf.iter_mut().zip(&msgs[m_ki * c..(m_ki + 1) * c]) {
                        *b += m;
                    }
                }
                for (yj, nv) in new.iter_mut().enumerate() {
                    let col = self.log_pairwise[yj..].iter().step_by(c);
                    let mx = buf
                        .iter()
                        .zip(col.clone())
                        .map(|(b, p)| b + p)
                        .fold(f64::NEG_INFINITY, f64::max);
                    let sum: f64 = if mx > f64::NEG_INFINITY {
                        buf.iter().zip(col).map(|(b, p)| (b + p - mx).exp()).sum()
                    } else {
                        0.0
                    };
                    *nv = mx + sum.ln();
                }
                normalise_log(&mut new);
                let old = &mut msgs[m_ij * c..(m_ij + 1) * c];
                for (o, nv) in old.iter_mut().zip(&new) {
                    let d = (o.exp() - nv.exp()).abs();
                    max_change = max_change.max(d);
                    *o = *nv;
                }
            }
            converged = max_change <= cfg.tolerance;
        }

        // Node beliefs.
        let mut log_beliefs = vec![0.0; n * c];
        for i in 0..n {
            let b = &mut log_beliefs[i * c..(i + 1) * c];
            b.copy_from_slice(g.log_values(i));
            for t in 0..g.neighbours(i).len() {
                let m_ki = reverse[msg_offset[i] + t];
                for (x, m) in b.iter_mut().zip(&msgs[m_ki * c..(m_ki + 1) * c]) {
                    *x += m;
                }
            }
            normalise_log(b);
        }
        // Bethe: log Z ~ -F with
        //   -F = sum_ij sum b_ij (log psi_ij + log phi_i + log phi_j - log b_ij)
        //        - sum_i (d_i - 1) sum b_i (log phi_i - log b_i),
        // exact on trees (the tree factorisation p = prod b_ij / prod b_i^(d_i - 1)).
        let mut neg_f = 0.0;
        for i in 0..n {
            let b = &log_beliefs[i * c..(i + 1) * c];
            let phi = g.log_values(i);
            let d = g.neighbours(i).len() as f64;
            for k in 0..c {
                let p = b[k].exp();
                if p > 0.0 {
                    neg_f -= (d - 1.0) * p * (phi[k] - b[k]);
                }
            }
        }
        let mut cavity_i = vec![0.0; c];
        let mut cavity_j = vec![0.0; c];
        let mut pair = vec![0.0; c * c];
        for i in 0..n {
            for (s, &j) in g.neighbours(i).iter().enumerate() {
                if j < i {
                    continue;
                }
                let m_ij = msg_offset[i] + s;
                let m_ji = reverse[m_ij];
                // Cavity: belief of i without j's message, and of j without i's.
                for k in 0..c {
                    cavity_i[k] = log_beliefs[i * c + k] - msgs[m_ji * c + k];
                    cavity_j[k] = log_beliefs[j * c + k] - msgs[m_ij * c + k];
                }
                for a in 0..c {
                    for b in 0..c {
                        pair[a * c + b] = cavity_i[a] + cavity_j[b] + self.log_pairwise[a * c + b];
                    }
                }
                normalise_log(&mut pair);
                let (phi_i, phi_j) = (g.log_values(i), g.log_values(j));
                for a in 0..c {
                    for b in 0..c {
                        let lp = pair[a * c + b];
                        let p = lp.exp();
                        if p > 0.0 {
                            neg_f += p * (self.log_pairwise[a * c + b] + phi_i[a] + phi_j[b] - lp);
                        }
                    }
                }
            }
        }
        let marginals = log_beliefs.iter().map(|x| x.exp()).collect();
        Ok(BpResult {
            marginals,
            iterations,
            converged,
            log_partition: neg_f,
        })
    }
}

fn normalise_log(xs: &mut [f64]) {
    let z = toponet_spn::logspace::log_sum_exp(xs).unwrap_or(f64::NAN);
    if z.is_finite() {
        xs.iter_mut().for_each(|x| *x -= z);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::NodeKind;
    use proptest::prelude::*;
    use rand::Rng;
    use toponet_spn::logspace::log_sum_exp;

    /// A random tree plus `extra_edges` chords; every fourth node a placeholder.
    fn random_tree(n: usize, c: usize, seed: u64, extra_edges: usize) -> SemanticGraph {
        crate::graph::random_graph(n, c, seed, (4.0, -2.0), |i| i % 4 == 3, extra_edges)
    }

    fn random_mrf(c: usize, seed: u64) -> CooccurrenceMrf {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut counts = vec![0.0; c * c];
        for a in 0..c {
            for b in a..c {
                let x = if rng.random_bool(0.3) {
                    0.0
                } else {
                    rng.random_range(1..50) as f64
                };
                counts[a * c + b] = x;
                counts[b * c + a] = x;
            }
        }
        CooccurrenceMrf::from_counts(c, &counts)
    }

    /// Exact log Z and marginals by enumeration.
    fn exact(mrf: &CooccurrenceMrf, g: &SemanticGraph) -> (f64, Vec<f64>) {
        let (n, c) = (g.len(), g.num_classes());
        let edges = g.edges();
        let mut logs = Vec::new();
        let mut ys = Vec::new();
        for mut k in 0..c.pow(n as u32) {
            let y: Vec<usize> = (0..n)
                .map(|_| {
                    let v = k % c;
                    k /= c;
                    v
                })
                .collect();
            let mut l: f64 = (0..n).map(|i| g.log_values(i)[y[i]]).sum();
            l += edges
                .iter()
                .map(|&(a, b)| mrf.log_pairwise(y[a], y[b]))
                .sum::<f64>();
            logs.push(l);
            ys.push(y);
        }
        let z = log_sum_exp(&logs).unwrap();
        let mut m = vec![0.0; n * c];
        for (y, l) in ys.iter().zip(&logs) {
            for i in 0..n {
                m[i * c + y[i]] += (l - z).exp();
            }
        }
        (z, m)
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]

        #[test]
        fn on_trees_bp_is_exact(n in 1usize..8, c in 2usize..4, seed in any::<u64>()) {
            let g = random_tree(n, c, seed, 0);
            let mrf = random_mrf(c, seed ^ 1);
            let r = mrf.infer(&g, &BpConfig { seed, ..BpConfig::default() }).unwrap();
            prop_assert!(r.converged);
            let (z, m) = exact(&mrf, &g);
            for (a, b) in r.marginals.iter().zip(&m) {
                prop_assert!((a - b).abs() < 1e-6, "{} vs {}", a, b);
            }
            prop_assert!((r.log_partition - z).abs() < 1e-6, "log Z {} vs {}", r.log_partition, z);
        }
    }

    #[test]
    fn on_a_loopy_graph_bp_converges_near_the_truth() {
        let g = random_tree(8, 3, 11, 4);
        let mrf = random_mrf(3, 5);
        let r = mrf.infer(&g, &BpConfig::default()).unwrap();
        assert!(r.converged, "{} iterations", r.iterations);
        let (z, m) = exact(&mrf, &g);
        for (a, b) in r.marginals.iter().zip(&m) {
            assert!((a - b).abs() < 0.1);
        }
        assert!((r.log_partition - z).abs() < 1.0);
    }

    #[test]
    fn cooccurrence_counts_are_symmetric_and_unseen_pairs_possible() {
        let mut g = SemanticGraph::new(3);
        for (i, c) in [0u32, 0, 1].into_iter().enumerate() {
            g.add_node(i as i64, NodeKind::Place, Some(c), None)
                .unwrap();
        }
        g.add_edge(0, 1).unwrap();
        g.add_edge(1, 2).unwrap();
        let mrf = CooccurrenceMrf::train(&[g]).unwrap();
        // counts: (0,0) 2 (both directions), (0,1) 1, (1,0) 1, the other six 1: total 10.
        assert!((mrf.log_pairwise(0, 0) - (2.0f64 / 10.0).ln()).abs() < 1e-12);
        assert_eq!(mrf.log_pairwise(0, 1), mrf.log_pairwise(1, 0));
        assert!((mrf.log_pairwise(2, 2) - (1.0f64 / 10.0).ln()).abs() < 1e-12);
    }
}
