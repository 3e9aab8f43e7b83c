//! Decompositions of a graph into disjoint template-shaped parts, by the
//! randomised greedy algorithm of GraphSPN (DESIGN.md section 5).
//!
//! Templates are matched largest first, and of two templates of one size
//! the star first ([`Template::matching_order`]; the order in which the
//! caller lists them does not matter). For each template, the unused edges
//! are visited in random order; for an edge with both ends unused, a random
//! endpoint is the pivot and the template is matched around it through unused
//! neighbours in random order (if that fails, around the other endpoint). The
//! paths of four and five nodes are instead grown from the edge, one unused
//! node at either end at a time, by a depth-first search over the extensions
//! in random order, which finds a path through the edge if there is one (up
//! to a cap on the work that graphs of degree at most 8 never reach).
//! Matched nodes are marked used. When no edge is left for a template, the
//! next smaller one is tried; singletons cover whatever remains. Visiting
//! every edge once per template is enough: an edge that fails to match a
//! template can only fail again later, since used nodes stay used.
//!
//! A graph that grows (the robot explores) keeps its decompositions:
//! [`Decomposition::extend`] covers the new nodes and re-matches only the
//! parts next to them, leaving every other part as it was.

use std::collections::{HashSet, VecDeque};

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::ModelError;
use crate::graph::Adjacency;
use crate::template::{Part, Template};

/// Default number of decompositions of a test map (the paper's 40).
pub const DEFAULT_DECOMPOSITIONS: usize = 40;

/// Version of the decomposition algorithm, raised whenever one seed starts
/// to decompose a graph differently (a trained TopoNet depends on the
/// decompositions of its training maps, so caches of models key on it).
/// 1: the GraphSPN greedy as described above.
pub const ALGORITHM_VERSION: u32 = 1;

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

    /// Number of parts of each template, indexed by [`Template::code`].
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
    /// Every existing part stays, except those with a node adjacent to a
    /// new node, which are freed so their nodes can join larger parts with
    /// the new ones; the new and freed nodes are then decomposed greedily
    /// among themselves. Kept parts keep their relative order; new parts
    /// come after them.
    ///
    /// Freeing only the singletons next to new nodes (as this did first)
    /// left a place that joined a part while it was a placeholder in that
    /// part for good, so the frontier a robot keeps pushing grew into
    /// singletons and pairs: on `floor7_cloudy_a1`, calibrated, the online
    /// TopoNet got 87.9% of the places where fresh decompositions of the
    /// same final graph and values get 92.2% (ARCHITECTURE.md,
    /// "Decompositions grow with the map").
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
            let near_new = p
                .nodes
                .iter()
                .any(|&n| g.neighbours(n).iter().any(|&m| m >= old));
            if near_new {
                p.nodes.iter().for_each(|&n| free[n] = true);
            } else {
                parts.push(p.clone());
            }
        }
        greedy(g, templates, &mut free, rng, &mut parts);
        Decomposition::from_parts(parts, g)
    }
}

/// One random decomposition of `g` with `templates` (any order, repeats
/// ignored; matched in [`Template::matching_order`], singletons always added
/// last).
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
    // A fixed order, not the caller's: the same set always decomposes alike.
    let order: Vec<Template> = Template::matching_order(templates)
        .into_iter()
        .filter(|t| t.size() > 1)
        .collect();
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
            if let Some(nodes) = match_edge(g, t, p, q, free, rng, &mut scratch) {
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

/// Matches `t` through the edge `p - q`: a pair is the edge; a long path
/// is grown from it at both ends; the others are matched around `p` as the
/// pivot, or if that fails around `q`.
fn match_edge(
    g: &impl Adjacency,
    t: Template,
    p: usize,
    q: usize,
    free: &[bool],
    rng: &mut impl Rng,
    scratch: &mut Vec<usize>,
) -> Option<Vec<usize>> {
    match t {
        Template::Singleton => None,
        Template::Pair => Some(vec![p, q]),
        Template::Four | Template::Five => {
            let mut path = VecDeque::with_capacity(t.size());
            path.extend([p, q]);
            let mut budget = PATH_SEARCH_BUDGET;
            grow_path(g, t.size(), free, rng, &mut path, &mut budget)
                .then(|| path.into_iter().collect())
        }
        Template::Three | Template::Star3 | Template::Star4 => {
            around_pivot(g, t, p, q, free, rng, scratch)
                .or_else(|| around_pivot(g, t, q, p, free, rng, scratch))
        }
    }
}

/// Matches `t` (three or a star) around `pivot` through the edge `pivot - q`
/// and the `size - 2` further unused neighbours of the pivot it needs, in
/// random order.
fn around_pivot(
    g: &impl Adjacency,
    t: Template,
    pivot: usize,
    q: usize,
    free: &[bool],
    rng: &mut impl Rng,
    scratch: &mut Vec<usize>,
) -> Option<Vec<usize>> {
    let extra = t.size() - 2;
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

/// Extensions a path search may try before it gives up on an edge. With at
/// most 8 neighbours per node (the place lattice's) a five-node search tries
/// at most 14 + 14^2 + 14^3 = 2954, so there it is exhaustive; the cap only
/// bounds the work on graphs of much higher degree, where a path may then be
/// missed (the edge is left to smaller templates).
const PATH_SEARCH_BUDGET: usize = 4096;

/// Grows the simple path `path` (consecutive nodes adjacent) to `n` nodes by
/// free nodes not yet on it, one at either end at a time, depth first over
/// the extensions in random order. Returns whether it reached `n` nodes
/// (`path` then holds them in path order; otherwise it is left as given).
/// `budget` counts down the extensions tried.
fn grow_path(
    g: &impl Adjacency,
    n: usize,
    free: &[bool],
    rng: &mut impl Rng,
    path: &mut VecDeque<usize>,
    budget: &mut usize,
) -> bool {
    if path.len() >= n {
        return true;
    }
    let (Some(&front), Some(&back)) = (path.front(), path.back()) else {
        return false;
    };
    // (at the front?, node): every way to lengthen the path by one node.
    let mut next: Vec<(bool, usize)> = Vec::new();
    for (at_front, end) in [(true, front), (false, back)] {
        next.extend(
            g.neighbours(end)
                .iter()
                .filter(|&&m| free[m] && !path.contains(&m))
                .map(|&m| (at_front, m)),
        );
    }
    next.shuffle(rng);
    for (at_front, m) in next {
        if *budget == 0 {
            return false;
        }
        *budget -= 1;
        if at_front {
            path.push_front(m);
        } else {
            path.push_back(m);
        }
        if grow_path(g, n, free, rng, path, budget) {
            return true;
        }
        if at_front {
            path.pop_front();
        } else {
            path.pop_back();
        }
    }
    false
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

    const TEMPLATE_SETS: [&[Template]; 5] = [
        &Template::PAPER,
        &[Template::Pair],
        &[
            Template::Star4,
            Template::Star3,
            Template::Three,
            Template::Pair,
        ],
        &[
            Template::Five,
            Template::Four,
            Template::Three,
            Template::Pair,
        ],
        &Template::ALL,
    ];

    /// Whether the nodes marked in `allowed` hold a simple path of `n` nodes
    /// of `g` (brute force over every path from every node).
    fn has_path(g: &[Vec<usize>], allowed: &[bool], n: usize) -> bool {
        fn grow(g: &[Vec<usize>], allowed: &[bool], n: usize, path: &mut Vec<usize>) -> bool {
            if path.len() == n {
                return true;
            }
            let last = path[path.len() - 1];
            for &m in &g[last] {
                if allowed[m] && !path.contains(&m) {
                    path.push(m);
                    if grow(g, allowed, n, path) {
                        return true;
                    }
                    path.pop();
                }
            }
            false
        }
        (0..g.len()).any(|a| allowed[a] && grow(g, allowed, n, &mut vec![a]))
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        #[test]
        fn every_node_is_covered_once_by_parts_that_fit(g in graph_strategy(), seed in any::<u64>(), set in 0..TEMPLATE_SETS.len()) {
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
        fn decompositions_are_reproducible_from_the_seed(g in graph_strategy(), seed in any::<u64>(), set in 0..TEMPLATE_SETS.len()) {
            let templates = TEMPLATE_SETS[set];
            let ds = decompositions(&g, templates, 4, seed);
            prop_assert_eq!(&ds, &decompositions(&g, templates, 4, seed));
            // The set decides, not the order it is listed in.
            let reversed: Vec<Template> = templates.iter().rev().copied().collect();
            prop_assert_eq!(&ds, &decompositions(&g, &reversed, 4, seed));
        }

        #[test]
        fn no_long_path_remains_among_the_singletons(g in graph_strategy(), seed in any::<u64>(), five in any::<bool>()) {
            // Greedy maximality for the path search: every edge between
            // nodes left over was tried, so a path there means one was missed.
            // Degree at most 8, where the search is exhaustive.
            let g: Vec<Vec<usize>> = {
                let mut h = vec![Vec::new(); g.len()];
                for (a, ns) in g.iter().enumerate() {
                    for &b in ns {
                        if a < b && h[a].len() < 8 && h[b].len() < 8 {
                            h[a].push(b);
                            h[b].push(a);
                        }
                    }
                }
                h
            };
            let t = if five { Template::Five } else { Template::Four };
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let d = decompose(&g, &[t], &mut rng);
            let mut left = vec![false; g.len()];
            for p in d.parts().iter().filter(|p| p.template == Template::Singleton) {
                left[p.nodes[0]] = true;
            }
            prop_assert!(!has_path(&g, &left, t.size()));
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
        fn extending_keeps_parts_away_from_new_nodes(g in graph_strategy(), extra in prop::collection::vec((0usize..60, 0usize..60), 1..30), seed in any::<u64>(), set in 0..TEMPLATE_SETS.len()) {
            let templates = TEMPLATE_SETS[set];
            let n0 = g.len();
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let d0 = decompose(&g, templates, &mut rng);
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
            let d1 = d0.extend(&big, templates, &mut rng).unwrap();
            prop_assert!(Decomposition::from_parts(d1.parts().to_vec(), &big).is_ok());
            for p in d0.parts() {
                let near = p.nodes.iter().any(|&n| big[n].iter().any(|&m| m >= n0));
                if !near {
                    prop_assert!(d1.parts().contains(p), "part {:?} was changed", p);
                }
            }
        }
    }

    #[test]
    fn a_part_next_to_a_new_node_is_matched_again() {
        // A pair 0 - 1 grows a node 2 beside 1: the pair is freed and the
        // three nodes become one path of three, not a pair and a singleton.
        let small: Vec<Vec<usize>> = vec![vec![1], vec![0]];
        let grown: Vec<Vec<usize>> = vec![vec![1], vec![0, 2], vec![1]];
        for seed in 0..10 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let d0 = decompose(&small, &Template::PAPER, &mut rng);
            assert_eq!(d0.parts()[0].template, Template::Pair);
            let d1 = d0.extend(&grown, &Template::PAPER, &mut rng).unwrap();
            assert_eq!(d1.parts().len(), 1, "{:?}", d1.parts());
            assert_eq!(d1.parts()[0].template, Template::Three);
        }
        // A part with no new neighbour stays: 0 - 1 and 2 - 3, node 4 joins 3.
        let small: Vec<Vec<usize>> = vec![vec![1], vec![0], vec![3], vec![2]];
        let grown: Vec<Vec<usize>> = vec![vec![1], vec![0], vec![3], vec![2, 4], vec![3]];
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let d0 = decompose(&small, &Template::PAPER, &mut rng);
        let d1 = d0.extend(&grown, &Template::PAPER, &mut rng).unwrap();
        let kept = d0.parts().iter().find(|p| p.nodes.contains(&0)).unwrap();
        assert!(d1.parts().contains(kept));
        assert!(d1.parts().iter().any(|p| p.template == Template::Three));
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

    /// The path graph `0 - 1 - ... - (n - 1)`.
    fn path_graph(n: usize) -> Vec<Vec<usize>> {
        (0..n)
            .map(|i| {
                (i.saturating_sub(1)..(i + 2).min(n))
                    .filter(|&j| j != i)
                    .collect()
            })
            .collect()
    }

    #[test]
    fn long_paths_along_a_path_graph_are_runs_of_consecutive_nodes() {
        let g = path_graph(10);
        for seed in 0..50 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let d = decompose(&g, &[Template::Five], &mut rng);
            let long: Vec<&Part> = d
                .parts()
                .iter()
                .filter(|p| p.template != Template::Singleton)
                .collect();
            assert!(!long.is_empty(), "seed {seed}: 10 nodes hold a five");
            for p in long {
                assert_eq!(p.template, Template::Five);
                let step = p.nodes[1] as isize - p.nodes[0] as isize;
                assert!(step == 1 || step == -1, "seed {seed}: {:?}", p.nodes);
                for w in p.nodes.windows(2) {
                    assert_eq!(
                        w[1] as isize - w[0] as isize,
                        step,
                        "seed {seed}: {:?}",
                        p.nodes
                    );
                }
            }
        }
    }

    #[test]
    fn a_path_of_five_is_one_part_in_either_orientation() {
        let g = path_graph(5);
        for seed in 0..20 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let d = decompose(&g, &[Template::Five], &mut rng);
            assert_eq!(d.parts().len(), 1);
            let nodes = &d.parts()[0].nodes;
            assert!(
                nodes == &[0, 1, 2, 3, 4] || nodes == &[4, 3, 2, 1, 0],
                "{nodes:?}"
            );
        }
        assert_eq!(decompositions(&g, &[Template::Five], 40, 1).len(), 2);
        // A 5-cycle: five paths (one edge left out each), two orientations.
        let mut cycle = path_graph(5);
        cycle[0].push(4);
        cycle[4].push(0);
        let ds = decompositions(&cycle, &[Template::Five], 40, 1);
        assert_eq!(ds.len(), 10);
        assert!(ds.iter().all(|d| d.parts().len() == 1));
    }

    #[test]
    fn a_star_holds_no_path_of_four() {
        // K_{1,4}: the longest path is leaf - centre - leaf.
        let g: Vec<Vec<usize>> = vec![vec![1, 2, 3, 4], vec![0], vec![0], vec![0], vec![0]];
        for seed in 0..20 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let d = decompose(&g, &[Template::Four], &mut rng);
            assert!(d.parts().iter().all(|p| p.template == Template::Singleton));
            let d = decompose(&g, &[Template::Four, Template::Pair], &mut rng);
            assert_eq!(d.template_counts()[Template::Pair.code() as usize], 1);
            assert_eq!(d.template_counts()[Template::Singleton.code() as usize], 3);
        }
    }

    #[test]
    fn stars_are_matched_before_paths_of_their_size() {
        // K_{1,4} with a tail 4 - 5 - 6: a five (1 - 0 - 4 - 5 - 6) fits, but
        // the star goes first and takes the centre, whatever the listed order.
        let g: Vec<Vec<usize>> = vec![
            vec![1, 2, 3, 4],
            vec![0],
            vec![0],
            vec![0],
            vec![0, 5],
            vec![4, 6],
            vec![5],
        ];
        for seed in 0..20 {
            for set in [
                [Template::Five, Template::Star4],
                [Template::Star4, Template::Five],
            ] {
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                let d = decompose(&g, &set, &mut rng);
                let c = d.template_counts();
                assert_eq!(c[Template::Star4.code() as usize], 1, "{set:?}");
                assert_eq!(c[Template::Five.code() as usize], 0, "{set:?}");
                assert_eq!(d.part_of(0).1, 0, "the centre is in slot 0");
            }
        }
        // Paths alone take the tail.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let d = decompose(&g, &[Template::Five], &mut rng);
        assert_eq!(d.template_counts()[Template::Five.code() as usize], 1);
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
