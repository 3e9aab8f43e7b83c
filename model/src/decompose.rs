//! Decompositions of a graph into disjoint template-shaped parts, by the
//! randomised greedy algorithm of GraphSPN (DESIGN.md section 5).
//!
//! Templates are matched largest first. For each template, the unused edges
//! are visited in random order; for an edge with both ends unused, a random
//! endpoint is the pivot and the template is matched around it through unused
//! neighbours in random order (if that fails, around the other endpoint).
//! Matched nodes are marked used. When no edge is left for a template, the
//! next smaller one is tried; singletons cover whatever remains. Visiting
//! every edge once per template is enough: an edge that fails to match a
//! template can only fail again later, since used nodes stay used.
//!
//! A graph that grows (the robot explores) keeps its decompositions:
//! [`Decomposition::extend`] covers the new nodes and re-matches only the
//! singletons next to them, leaving every other part as it was.

use std::collections::HashSet;

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::ModelError;
use crate::graph::Adjacency;
use crate::template::{Part, Template};

/// Default number of decompositions of a test map (the paper's 40).
pub const DEFAULT_DECOMPOSITIONS: usize = 40;

/// A partition of a graph's nodes into template-shaped parts.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Decomposition {
    parts: Vec<Part>,
    /// Per node: (part index, slot).
    slot_of: Vec<(u32, u32)>,
}

impl Decomposition {
    /// A decomposition from its parts, checked against `g`: every part fits
    /// its template and every node of `g` is covered exactly once.
    pub fn from_parts(parts: Vec<Part>, g: &impl Adjacency) -> Result<Self, ModelError> {
        let mut slot_of = vec![(u32::MAX, u32::MAX); g.len()];
        for (k, p) in parts.iter().enumerate() {
            if !p.fits(g) {
                return Err(ModelError::Decomposition(format!(
                    "part {k} ({} over {:?}) is not an instance of its template",
                    p.template, p.nodes
                )));
            }
            for (s, &n) in p.nodes.iter().enumerate() {
                if slot_of[n].0 != u32::MAX {
                    return Err(ModelError::Decomposition(format!(
                        "node {n} is in parts {} and {k}",
                        slot_of[n].0
                    )));
                }
                slot_of[n] = (k as u32, s as u32);
            }
        }
        if let Some(n) = slot_of.iter().position(|s| s.0 == u32::MAX) {
            return Err(ModelError::Decomposition(format!("node {n} is in no part")));
        }
        Ok(Decomposition { parts, slot_of })
    }

    /// The parts.
    pub fn parts(&self) -> &[Part] {
        &self.parts
    }

    /// Number of nodes covered.
    pub fn num_nodes(&self) -> usize {
        self.slot_of.len()
    }

    /// The part holding node `n` and the node's slot in it.
    pub fn part_of(&self, n: usize) -> (usize, usize) {
        let (k, s) = self.slot_of[n];
        (k as usize, s as usize)
    }

    /// Number of parts of each template, in [`Template::ALL`] order.
    pub fn template_counts(&self) -> [usize; Template::ALL.len()] {
        let mut c = [0; Template::ALL.len()];
        for p in &self.parts {
            c[p.template.code() as usize] += 1;
        }
        c
    }

    /// This decomposition extended to `g`, a grown version of the graph it
    /// was made for (the same nodes first, possibly new nodes and edges).
    ///
    /// Every existing part stays, except singletons adjacent to a new node,
    /// which are freed so they can join larger parts with it; the new and
    /// freed nodes are then decomposed greedily among themselves. Kept parts
    /// keep their relative order; new parts come after them.
    pub fn extend(
        &self,
        g: &impl Adjacency,
        templates: &[Template],
        rng: &mut impl Rng,
    ) -> Result<Decomposition, ModelError> {
        let old = self.num_nodes();
        if g.len() < old {
            return Err(ModelError::Decomposition(format!(
                "the graph shrank from {old} to {} nodes",
                g.len()
            )));
        }
        let mut free = vec![false; g.len()];
        free[old..].iter_mut().for_each(|f| *f = true);
        let mut parts = Vec::with_capacity(self.parts.len());
        for p in &self.parts {
            if !p.fits(g) {
                return Err(ModelError::Decomposition(format!(
                    "part {} over {:?} no longer fits the graph",
                    p.template, p.nodes
                )));
            }
            let near_new = p.template == Template::Singleton
                && g.neighbours(p.nodes[0]).iter().any(|&m| m >= old);
            if near_new {
                free[p.nodes[0]] = true;
            } else {
                parts.push(p.clone());
            }
        }
        greedy(g, templates, &mut free, rng, &mut parts);
        Decomposition::from_parts(parts, g)
    }
}

/// One random decomposition of `g` with `templates` (any order; matched
/// largest first, singletons always added last).
pub fn decompose(g: &impl Adjacency, templates: &[Template], rng: &mut impl Rng) -> Decomposition {
    let mut free = vec![true; g.len()];
    let mut parts = Vec::new();
    greedy(g, templates, &mut free, rng, &mut parts);
    let mut slot_of = vec![(0, 0); g.len()];
    for (k, p) in parts.iter().enumerate() {
        for (s, &n) in p.nodes.iter().enumerate() {
            slot_of[n] = (k as u32, s as u32);
        }
    }
    Decomposition { parts, slot_of }
}

/// Up to `n` distinct decompositions of `g`, reproducibly from `seed`.
///
/// Small graphs may have fewer than `n` distinct decompositions; after
/// `8 n` attempts the ones found are returned (at least one).
pub fn decompositions(
    g: &impl Adjacency,
    templates: &[Template],
    n: usize,
    seed: u64,
) -> Vec<Decomposition> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut seen: HashSet<Vec<Part>> = HashSet::new();
    let mut out = Vec::with_capacity(n);
    let mut attempts = 0;
    while out.len() < n.max(1) && attempts < 8 * n.max(1) {
        attempts += 1;
        let d = decompose(g, templates, &mut rng);
        let mut key = d.parts.clone();
        key.sort_unstable();
        if seen.insert(key) {
            out.push(d);
        }
    }
    out
}

/// Greedy matching over the `free` nodes, appending parts.
fn greedy(
    g: &impl Adjacency,
    templates: &[Template],
    free: &mut [bool],
    rng: &mut impl Rng,
    parts: &mut Vec<Part>,
) {
    let mut order: Vec<Template> = templates.iter().copied().filter(|t| t.size() > 1).collect();
    order.sort_by_key(|t| std::cmp::Reverse(t.size()));
    order.dedup();
    let mut edges: Vec<(usize, usize)> = (0..g.len())
        .filter(|&a| free[a])
        .flat_map(|a| {
            g.neighbours(a)
                .iter()
                .filter(move |&&b| b > a)
                .map(move |&b| (a, b))
        })
        .filter(|&(_, b)| free[b])
        .collect();
    edges.sort_unstable();
    let mut scratch = Vec::new();
    for t in order {
        edges.retain(|&(a, b)| free[a] && free[b]);
        edges.shuffle(rng);
        for &(a, b) in &edges {
            if !free[a] || !free[b] {
                continue;
            }
            let (p, q) = if rng.random_bool(0.5) { (a, b) } else { (b, a) };
            let found = match_at(g, t, p, q, free, rng, &mut scratch)
                .or_else(|| match_at(g, t, q, p, free, rng, &mut scratch));
            if let Some(nodes) = found {
                for &n in &nodes {
                    free[n] = false;
                }
                parts.push(Part { template: t, nodes });
            }
        }
    }
    for (n, f) in free.iter_mut().enumerate() {
        if *f {
            *f = false;
            parts.push(Part {
                template: Template::Singleton,
                nodes: vec![n],
            });
        }
    }
}

/// Matches `t` around `pivot` through the edge `pivot - q` and further unused
/// neighbours of the pivot in random order.
fn match_at(
    g: &impl Adjacency,
    t: Template,
    pivot: usize,
    q: usize,
    free: &[bool],
    rng: &mut impl Rng,
    scratch: &mut Vec<usize>,
) -> Option<Vec<usize>> {
    let extra = match t {
        Template::Singleton => return None,
        Template::Pair => return Some(vec![pivot, q]),
        Template::Three => 1,
        Template::Star3 => 2,
        Template::Star4 => 3,
    };
    scratch.clear();
    scratch.extend(
        g.neighbours(pivot)
            .iter()
            .copied()
            .filter(|&m| m != q && free[m]),
    );
    if scratch.len() < extra {
        return None;
    }
    scratch.shuffle(rng);
    match t {
        // Path q - pivot - r: the pivot is the middle slot.
        Template::Three => Some(vec![q, pivot, scratch[0]]),
        _ => {
            let mut nodes = vec![pivot, q];
            nodes.extend_from_slice(&scratch[..extra]);
            Some(nodes)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn random_graph(n: usize, edges: &[(usize, usize)]) -> Vec<Vec<usize>> {
        let mut adj = vec![Vec::new(); n];
        for &(a, b) in edges {
            let (a, b) = (a % n, b % n);
            if a != b && !adj[a].contains(&b) {
                adj[a].push(b);
                adj[b].push(a);
            }
        }
        adj
    }

    fn graph_strategy() -> impl Strategy<Value = Vec<Vec<usize>>> {
        (1usize..40).prop_flat_map(|n| {
            prop::collection::vec((0..n, 0..n), 0..3 * n).prop_map(move |e| random_graph(n, &e))
        })
    }

    const TEMPLATE_SETS: [&[Template]; 3] = [
        &Template::PAPER,
        &[Template::Pair],
        &[
            Template::Star4,
            Template::Star3,
            Template::Three,
            Template::Pair,
        ],
    ];

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        #[test]
        fn every_node_is_covered_once_by_parts_that_fit(g in graph_strategy(), seed in any::<u64>(), set in 0usize..3) {
            let ds = decompositions(&g, TEMPLATE_SETS[set], 5, seed);
            prop_assert!(!ds.is_empty());
            for d in &ds {
                // from_parts re-checks coverage and fit from scratch.
                let checked = Decomposition::from_parts(d.parts().to_vec(), &g);
                prop_assert!(checked.is_ok(), "{:?}", checked.err());
                prop_assert_eq!(&checked.unwrap(), d);
                for p in d.parts() {
                    prop_assert!(p.template == Template::Singleton || TEMPLATE_SETS[set].contains(&p.template));
                }
            }
            let mut keys: Vec<Vec<Part>> = ds.iter().map(|d| { let mut k = d.parts().to_vec(); k.sort(); k }).collect();
            keys.sort();
            keys.dedup();
            prop_assert_eq!(keys.len(), ds.len(), "decompositions are distinct");
        }

        #[test]
        fn decompositions_are_reproducible_from_the_seed(g in graph_strategy(), seed in any::<u64>()) {
            prop_assert_eq!(decompositions(&g, &Template::PAPER, 4, seed), decompositions(&g, &Template::PAPER, 4, seed));
        }

        #[test]
        fn no_two_adjacent_free_nodes_remain_as_singletons(g in graph_strategy(), seed in any::<u64>()) {
            // Greedy maximality: pairs are always tried, so two adjacent
            // singletons would mean an edge was skipped.
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let d = decompose(&g, &Template::PAPER, &mut rng);
            for p in d.parts().iter().filter(|p| p.template == Template::Singleton) {
                for &m in g.neighbours(p.nodes[0]) {
                    let (k, _) = d.part_of(m);
                    prop_assert_ne!(d.parts()[k].template, Template::Singleton);
                }
            }
        }

        #[test]
        fn extending_keeps_parts_away_from_new_nodes(g in graph_strategy(), extra in prop::collection::vec((0usize..60, 0usize..60), 1..30), seed in any::<u64>()) {
            let n0 = g.len();
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let d0 = decompose(&g, &Template::PAPER, &mut rng);
            // Grow: up to 10 new nodes, edges among old and new nodes.
            let n1 = n0 + 1 + (seed % 10) as usize;
            let mut big = g.clone();
            big.resize(n1, Vec::new());
            for &(a, b) in &extra {
                let (a, b) = (a % n1, n0 + b % (n1 - n0));
                if a != b && !big[a].contains(&b) {
                    big[a].push(b);
                    big[b].push(a);
                }
            }
            let d1 = d0.extend(&big, &Template::PAPER, &mut rng).unwrap();
            prop_assert!(Decomposition::from_parts(d1.parts().to_vec(), &big).is_ok());
            for p in d0.parts() {
                let near = p.template == Template::Singleton && big[p.nodes[0]].iter().any(|&m| m >= n0);
                if !near {
                    prop_assert!(d1.parts().contains(p), "part {:?} was changed", p);
                }
            }
        }
    }

    #[test]
    fn a_path_of_three_is_one_part() {
        let g: Vec<Vec<usize>> = vec![vec![1], vec![0, 2], vec![1]];
        for seed in 0..20 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let d = decompose(&g, &Template::PAPER, &mut rng);
            assert_eq!(d.parts().len(), 1);
            assert_eq!(d.parts()[0].template, Template::Three);
            assert_eq!(d.parts()[0].nodes[1], 1, "the middle node sits in slot 1");
        }
        // Only two distinct decompositions exist (two orientations).
        assert_eq!(decompositions(&g, &Template::PAPER, 40, 1).len(), 2);
    }

    #[test]
    fn broken_decompositions_are_rejected() {
        let g: Vec<Vec<usize>> = vec![vec![1], vec![0], vec![]];
        let s = |n| Part {
            template: Template::Singleton,
            nodes: vec![n],
        };
        assert!(Decomposition::from_parts(vec![s(0), s(1)], &g).is_err());
        assert!(Decomposition::from_parts(vec![s(0), s(1), s(1), s(2)], &g).is_err());
        let bad_pair = Part {
            template: Template::Pair,
            nodes: vec![1, 2],
        };
        assert!(Decomposition::from_parts(vec![s(0), bad_pair], &g).is_err());
    }
}
