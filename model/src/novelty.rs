//! Novelty detection: per-node map likelihood scores, the class-swap
//! protocol that makes out-of-distribution maps, and ROC curves with AUC.
//!
//! Two scores, higher meaning more familiar (novelty detectors threshold
//! the negation):
//!
//! - [`per_node_score`]: `log P(x_explored) / n_observed`, the raw log
//!   likelihood of the explored places' observations (placeholders
//!   marginalised) per observed place, so maps of different sizes compare.
//! - [`structure_score`]: the same after subtracting the log likelihood of a
//!   reference model that treats every place as independent with a uniform
//!   class prior (`SemanticGraph::log_reference_likelihood`): a per-place log
//!   likelihood *ratio*. The place values are the outputs of a
//!   discriminatively trained place model, so `sum_i log max_c P(x_i | c)`
//!   varies from map to map by far more than the structure term
//!   `log P(y)` does; the raw score then ranks maps by how sharp their
//!   place values are, not by how plausible their semantic layout is. The
//!   ratio removes that per-map term exactly (it is invariant under a class
//!   swap, so it changes no comparison of a map with its swapped copy) and
//!   leaves only what the structure model says about the layout.

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use crate::error::ModelError;

/// The paper's number of swapped class pairs for `num_classes` classes (10
/// for 6 classes, 30 for 10), or all pairs if there are fewer.
pub fn paper_swap_count(num_classes: usize) -> usize {
    let all = num_classes * num_classes.saturating_sub(1) / 2;
    let n = if num_classes >= 10 { 30 } else { 10 };
    n.min(all)
}

/// `count` distinct unordered class pairs `(a, b)`, `a < b`, drawn at
/// random reproducibly from `seed`.
pub fn swap_pairs(
    num_classes: usize,
    count: usize,
    seed: u64,
) -> Result<Vec<(usize, usize)>, ModelError> {
    let mut all: Vec<(usize, usize)> = (0..num_classes)
        .flat_map(|a| (a + 1..num_classes).map(move |b| (a, b)))
        .collect();
    if count > all.len() {
        return Err(ModelError::Mismatch(format!(
            "{count} distinct class pairs requested of {} classes ({} exist)",
            num_classes,
            all.len()
        )));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    all.shuffle(&mut rng);
    all.truncate(count);
    Ok(all)
}

/// The novelty score `log P(x) / n` (see the module docs); `NaN` for `n = 0`.
pub fn per_node_score(log_likelihood: f64, observed_nodes: usize) -> f64 {
    if observed_nodes == 0 {
        return f64::NAN;
    }
    log_likelihood / observed_nodes as f64
}

/// The structure score `(log P(x) - log P_ref(x)) / n` of a map `g` whose
/// model gave `log_likelihood` (see the module docs); `NaN` for a map with no
/// observed place.
pub fn structure_score(log_likelihood: f64, g: &crate::graph::SemanticGraph) -> f64 {
    per_node_score(
        log_likelihood - g.log_reference_likelihood(),
        g.num_observed(),
    )
}

/// A receiver operating characteristic.
#[derive(Clone, Debug, PartialEq)]
pub struct Roc {
    /// `(false positive rate, true positive rate)` from (0, 0) to (1, 1).
    pub points: Vec<(f64, f64)>,
    /// Area under the curve: the probability that a random novel map scores
    /// as more novel than a random familiar one (ties count half).
    pub auc: f64,
}

/// The ROC of detecting `novel` maps among `familiar` ones by a *novelty*
/// score (higher = more novel; pass the negated likelihood score).
pub fn roc(familiar: &[f64], novel: &[f64]) -> Result<Roc, ModelError> {
    if familiar.is_empty() || novel.is_empty() {
        return Err(ModelError::Mismatch(
            "a ROC needs both classes of maps".into(),
        ));
    }
    if familiar.iter().chain(novel).any(|x| x.is_nan()) {
        return Err(ModelError::Mismatch("NaN novelty score".into()));
    }
    let mut all: Vec<(f64, bool)> = familiar
        .iter()
        .map(|&s| (s, false))
        .chain(novel.iter().map(|&s| (s, true)))
        .collect();
    // Descending score: lowering the threshold admits more maps as novel.
    all.sort_by(|a, b| b.0.total_cmp(&a.0));
    let (np, nn) = (novel.len() as f64, familiar.len() as f64);
    let mut points = vec![(0.0, 0.0)];
    let (mut tp, mut fp) = (0.0, 0.0);
    let mut auc = 0.0;
    let mut i = 0;
    while i < all.len() {
        let (mut dtp, mut dfp) = (0.0, 0.0);
        let s = all[i].0;
        while i < all.len() && all[i].0 == s {
            if all[i].1 {
                dtp += 1.0;
            } else {
                dfp += 1.0;
            }
            i += 1;
        }
        // Trapezoid: ties between the classes count half.
        auc += dfp / nn * (tp + dtp / 2.0) / np;
        tp += dtp;
        fp += dfp;
        points.push((fp / nn, tp / np));
    }
    Ok(Roc { points, auc })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn swap_pairs_are_distinct_ordered_and_reproducible() {
        let p = swap_pairs(6, paper_swap_count(6), 3).unwrap();
        assert_eq!(p.len(), 10);
        let mut q = p.clone();
        q.sort();
        q.dedup();
        assert_eq!(q.len(), 10);
        assert!(p.iter().all(|&(a, b)| a < b && b < 6));
        assert_eq!(p, swap_pairs(6, 10, 3).unwrap());
        assert_eq!(swap_pairs(10, paper_swap_count(10), 1).unwrap().len(), 30);
        assert!(swap_pairs(3, 4, 0).is_err());
    }

    #[test]
    fn structure_score_removes_the_reference_model() {
        use crate::graph::{NodeKind, SemanticGraph};
        let mut g = SemanticGraph::new(2);
        g.add_node(1, NodeKind::Place, None, Some(vec![-1.0, -3.0]))
            .unwrap();
        g.add_node(2, NodeKind::Place, None, Some(vec![-2.0, -2.0]))
            .unwrap();
        g.add_node(3, NodeKind::Placeholder, None, None).unwrap();
        // A model with a uniform prior over independent nodes scores 0.
        let ll = g.log_reference_likelihood();
        assert!(structure_score(ll, &g).abs() < 1e-12);
        // Otherwise the score is the per-place log ratio.
        assert!((structure_score(ll - 1.0, &g) + 0.5).abs() < 1e-12);
        assert!(structure_score(0.0, &SemanticGraph::new(2)).is_nan());
    }

    #[test]
    fn auc_is_the_mann_whitney_probability() {
        // Perfect separation.
        assert_eq!(roc(&[0.0, 1.0], &[2.0, 3.0]).unwrap().auc, 1.0);
        // Reversed.
        assert_eq!(roc(&[2.0, 3.0], &[0.0, 1.0]).unwrap().auc, 0.0);
        // All tied: chance.
        assert_eq!(roc(&[1.0, 1.0], &[1.0]).unwrap().auc, 0.5);
        // Brute-force pair counting on a mixed case.
        let f = [0.1, 0.5, 0.5, 0.9, 0.3];
        let n = [0.5, 0.8, 0.2, 1.0];
        let mut want = 0.0;
        for &a in &n {
            for &b in &f {
                want += if a > b {
                    1.0
                } else if a == b {
                    0.5
                } else {
                    0.0
                };
            }
        }
        want /= (f.len() * n.len()) as f64;
        let r = roc(&f, &n).unwrap();
        assert!((r.auc - want).abs() < 1e-12);
        assert_eq!(*r.points.last().unwrap(), (1.0, 1.0));
        assert!(roc(&[], &[1.0]).is_err());
    }
}
