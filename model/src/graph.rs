//! The semantic graph the model reasons over: places and placeholders, their
//! known classes and place values, and undirected adjacency.
//!
//! A *place value* of a node is the vector `log P(x_i | y_i = c)` over the
//! classes `c`, from the local place model. A placeholder has no observation,
//! so its place value is 1 for every class (log 0); a place whose grid has
//! not been evaluated yet is treated the same way.

use toponet_mapping::{ClassSetup, TopoMap};

use crate::error::ModelError;

/// What a node of the semantic graph is in the robot's world.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum NodeKind {
    /// A place the robot has visited and observed.
    Place,
    /// An unexplored frontier point next to known free space (no observation).
    Placeholder,
}

/// One node of a [`SemanticGraph`].
#[derive(Clone, Debug, PartialEq)]
pub struct SemanticNode {
    /// The caller's id of the node (the topological map's node id).
    pub id: i64,
    /// Place or placeholder.
    pub kind: NodeKind,
    /// The class, when known (ground truth in training, or a clamp).
    pub class: Option<u32>,
    /// `log P(x_i | y_i = c)` per class; `None` means 0 for every class.
    pub log_values: Option<Vec<f64>>,
}

/// An undirected graph of places and placeholders with per-node evidence.
#[derive(Clone, Debug, PartialEq)]
pub struct SemanticGraph {
    num_classes: usize,
    nodes: Vec<SemanticNode>,
    adjacency: Vec<Vec<usize>>,
    zeros: Vec<f64>,
}

/// Read access to an undirected graph: what decompositions need.
pub trait Adjacency {
    /// Number of nodes; nodes are `0..len()`.
    fn len(&self) -> usize;
    /// Neighbours of node `i` (no self loops, no duplicates).
    fn neighbours(&self, i: usize) -> &[usize];
    /// Whether the graph has no node.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Whether `a` and `b` are adjacent.
    fn has_edge(&self, a: usize, b: usize) -> bool {
        a < self.len() && self.neighbours(a).contains(&b)
    }
}

impl Adjacency for Vec<Vec<usize>> {
    fn len(&self) -> usize {
        <[Vec<usize>]>::len(self)
    }
    fn neighbours(&self, i: usize) -> &[usize] {
        &self[i]
    }
}

impl SemanticGraph {
    /// An empty graph over `num_classes` classes.
    pub fn new(num_classes: usize) -> Self {
        SemanticGraph {
            num_classes,
            nodes: Vec::new(),
            adjacency: Vec::new(),
            zeros: vec![0.0; num_classes],
        }
    }

    /// The semantic graph of a topological map: every node with its kind,
    /// its ground-truth class under `setup` (None where the room code has no
    /// class), and the place values `log_values[i]` of node `i` (`None`:
    /// no observation). Edges are the map's.
    pub fn from_topo(
        topo: &TopoMap,
        setup: ClassSetup,
        log_values: &[Option<Vec<f64>>],
    ) -> Result<Self, ModelError> {
        if log_values.len() != topo.len() {
            return Err(ModelError::Mismatch(format!(
                "{} place-value vectors for {} nodes",
                log_values.len(),
                topo.len()
            )));
        }
        let mut g = SemanticGraph::new(setup.num_classes());
        for (n, lv) in topo.nodes().iter().zip(log_values) {
            let kind = if n.placeholder {
                NodeKind::Placeholder
            } else {
                NodeKind::Place
            };
            let class = setup.class_of_code(&n.class_code).map(|c| c as u32);
            g.add_node(n.id, kind, class, lv.clone())?;
        }
        for &(a, b) in topo.edges() {
            g.add_edge(a, b)?;
        }
        Ok(g)
    }

    /// Adds a node and returns its index.
    pub fn add_node(
        &mut self,
        id: i64,
        kind: NodeKind,
        class: Option<u32>,
        log_values: Option<Vec<f64>>,
    ) -> Result<usize, ModelError> {
        if let Some(c) = class
            && c as usize >= self.num_classes
        {
            return Err(ModelError::Mismatch(format!(
                "class {c} of node {id} out of range for {} classes",
                self.num_classes
            )));
        }
        if let Some(lv) = &log_values {
            check_values(lv, self.num_classes, id)?;
        }
        self.nodes.push(SemanticNode {
            id,
            kind,
            class,
            log_values,
        });
        self.adjacency.push(Vec::new());
        Ok(self.nodes.len() - 1)
    }

    /// Adds the undirected edge `a - b` (a repeated edge is ignored).
    pub fn add_edge(&mut self, a: usize, b: usize) -> Result<(), ModelError> {
        let n = self.nodes.len();
        if a >= n || b >= n || a == b {
            return Err(ModelError::Mismatch(format!(
                "edge {a}-{b} in a graph of {n} nodes"
            )));
        }
        if !self.adjacency[a].contains(&b) {
            self.adjacency[a].push(b);
            self.adjacency[b].push(a);
        }
        Ok(())
    }

    /// Replaces the place values of node `i`.
    pub fn set_log_values(&mut self, i: usize, lv: Option<Vec<f64>>) -> Result<(), ModelError> {
        let id = self
            .nodes
            .get(i)
            .ok_or_else(|| ModelError::Mismatch(format!("no node {i}")))?
            .id;
        if let Some(v) = &lv {
            check_values(v, self.num_classes, id)?;
        }
        self.nodes[i].log_values = lv;
        Ok(())
    }

    /// Number of classes.
    pub fn num_classes(&self) -> usize {
        self.num_classes
    }

    /// The nodes, by index.
    pub fn nodes(&self) -> &[SemanticNode] {
        &self.nodes
    }

    /// Node `i`.
    pub fn node(&self, i: usize) -> &SemanticNode {
        &self.nodes[i]
    }

    /// Place values of node `i`: its `log P(x_i | y_i = c)`, or all 0.
    pub fn log_values(&self, i: usize) -> &[f64] {
        self.nodes[i].log_values.as_deref().unwrap_or(&self.zeros)
    }

    /// Undirected edges `(a, b)` with `a < b`, each once, ascending.
    pub fn edges(&self) -> Vec<(usize, usize)> {
        let mut e: Vec<(usize, usize)> = self
            .adjacency
            .iter()
            .enumerate()
            .flat_map(|(a, ns)| ns.iter().filter(move |&&b| b > a).map(move |&b| (a, b)))
            .collect();
        e.sort_unstable();
        e
    }

    /// Number of nodes that carry an observation (explored places with values).
    pub fn num_observed(&self) -> usize {
        self.nodes.iter().filter(|n| n.log_values.is_some()).count()
    }

    /// A copy with every place value multiplied by `scale` (a tempering of
    /// the local evidence: `P(x_i | y_i)^scale`). `scale` must be finite and
    /// positive; 1 gives the same graph.
    pub fn scaled(&self, scale: f64) -> Result<Self, ModelError> {
        if !(scale.is_finite() && scale > 0.0) {
            return Err(ModelError::Mismatch(format!(
                "place-value scale {scale} is not a finite number > 0"
            )));
        }
        let mut g = self.clone();
        if scale != 1.0 {
            for lv in g.nodes.iter_mut().filter_map(|n| n.log_values.as_mut()) {
                lv.iter_mut().for_each(|v| *v *= scale);
            }
        }
        Ok(g)
    }

    /// `sum_i log sum_c P(x_i | y_i = c)` over the observed nodes: `log P(x)`
    /// of a reference model in which every node is independent with a
    /// uniform class prior. Subtracting it from a structured model's
    /// `log P(x)` leaves what the structure adds (see [`crate::novelty`]);
    /// it is the same for a graph and any class-swapped copy of it.
    pub fn log_reference_likelihood(&self) -> f64 {
        let ln_c = (self.num_classes as f64).ln();
        self.nodes
            .iter()
            .filter_map(|n| n.log_values.as_deref())
            .map(|lv| toponet_spn::logspace::log_sum_exp(lv).unwrap_or(f64::NEG_INFINITY) - ln_c)
            .sum()
    }

    /// A copy in which the evidence of classes `a` and `b` is swapped in every
    /// node: `log P(x_i | y_i = a)` and `log P(x_i | y_i = b)` trade places, as
    /// if every place of class `a` looked like one of class `b` and back (the
    /// novelty protocol of the paper). Known classes are left alone.
    pub fn with_swapped_classes(&self, a: usize, b: usize) -> Result<Self, ModelError> {
        if a >= self.num_classes || b >= self.num_classes {
            return Err(ModelError::Mismatch(format!(
                "swap of classes {a} and {b} with {} classes",
                self.num_classes
            )));
        }
        let mut g = self.clone();
        for n in &mut g.nodes {
            if let Some(lv) = &mut n.log_values {
                lv.swap(a, b);
            }
        }
        Ok(g)
    }
}

impl Adjacency for SemanticGraph {
    fn len(&self) -> usize {
        self.nodes.len()
    }
    fn neighbours(&self, i: usize) -> &[usize] {
        &self.adjacency[i]
    }
}

fn check_values(lv: &[f64], c: usize, id: i64) -> Result<(), ModelError> {
    if lv.len() != c {
        return Err(ModelError::Mismatch(format!(
            "node {id}: {} place values for {c} classes",
            lv.len()
        )));
    }
    if lv.iter().any(|v| v.is_nan() || *v == f64::INFINITY) {
        return Err(ModelError::Mismatch(format!(
            "node {id}: place values must be finite or -inf"
        )));
    }
    if lv.iter().all(|&v| v == f64::NEG_INFINITY) {
        return Err(ModelError::Mismatch(format!(
            "node {id}: every place value is -inf (an observation no class can make)"
        )));
    }
    Ok(())
}

/// A semantic graph as a self-contained JSON file (the map `toponet bench`
/// hands its inference process): classes, nodes (id, kind, known class,
/// place values as `f64` bit patterns, so a reader sees exactly the
/// writer's values, `-inf` included) and edges.
impl SemanticGraph {
    /// The graph as JSON.
    pub fn to_json(&self) -> serde_json::Value {
        let nodes: Vec<_> = self
            .nodes()
            .iter()
            .map(|n| {
                serde_json::json!({
                    "id": n.id,
                    "placeholder": n.kind == NodeKind::Placeholder,
                    "class": n.class,
                    "log_value_bits": n.log_values.as_ref().map(|v| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>()),
                })
            })
            .collect();
        serde_json::json!({"classes": self.num_classes(), "nodes": nodes, "edges": self.edges()})
    }

    /// Reads a graph written by [`SemanticGraph::to_json`], checking it as
    /// [`SemanticGraph::add_node`] and [`SemanticGraph::add_edge`] do.
    pub fn from_json(v: &serde_json::Value) -> Result<Self, ModelError> {
        #[derive(serde::Deserialize)]
        struct Node {
            id: i64,
            placeholder: bool,
            class: Option<u32>,
            log_value_bits: Option<Vec<u64>>,
        }
        #[derive(serde::Deserialize)]
        struct File {
            classes: usize,
            nodes: Vec<Node>,
            edges: Vec<(usize, usize)>,
        }
        let f: File = serde::Deserialize::deserialize(v)
            .map_err(|e| ModelError::Mismatch(format!("not a saved semantic graph: {e}")))?;
        let mut g = SemanticGraph::new(f.classes);
        for n in f.nodes {
            let kind = if n.placeholder {
                NodeKind::Placeholder
            } else {
                NodeKind::Place
            };
            let lv = n
                .log_value_bits
                .map(|b| b.into_iter().map(f64::from_bits).collect());
            g.add_node(n.id, kind, n.class, lv)?;
        }
        for (a, b) in f.edges {
            g.add_edge(a, b)?;
        }
        Ok(g)
    }
}

/// A random connected graph for tests: a random tree over `n` nodes plus
/// `extra_edges` random chords, per-class log values uniform in
/// `[offset - spread, offset]`, every node with a random known class, and
/// placeholders (no observation) where `placeholder(i)`.
#[cfg(test)]
pub(crate) fn random_graph(
    n: usize,
    c: usize,
    seed: u64,
    (spread, offset): (f64, f64),
    placeholder: impl Fn(usize) -> bool,
    extra_edges: usize,
) -> SemanticGraph {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut g = SemanticGraph::new(c);
    for i in 0..n {
        let lv: Vec<f64> = (0..c)
            .map(|_| -spread * rng.random::<f64>() + offset)
            .collect();
        let ph = placeholder(i);
        let kind = if ph {
            NodeKind::Placeholder
        } else {
            NodeKind::Place
        };
        g.add_node(
            i as i64,
            kind,
            Some(rng.random_range(0..c as u32)),
            (!ph).then_some(lv),
        )
        .unwrap();
    }
    for i in 1..n {
        g.add_edge(i, rng.random_range(0..i)).unwrap();
    }
    for _ in 0..extra_edges {
        let (a, b) = (rng.random_range(0..n), rng.random_range(0..n));
        if a != b {
            g.add_edge(a, b).unwrap();
        }
    }
    g
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_saved_graph_reads_back_bit_for_bit() {
        let mut g = SemanticGraph::new(3);
        g.add_node(
            7,
            NodeKind::Place,
            Some(2),
            Some(vec![-0.1, f64::NEG_INFINITY, -1e-300]),
        )
        .unwrap();
        g.add_node(9, NodeKind::Placeholder, None, None).unwrap();
        g.add_node(4, NodeKind::Place, None, Some(vec![-1.0 / 3.0, -2.5, 0.0]))
            .unwrap();
        g.add_edge(0, 1).unwrap();
        g.add_edge(1, 2).unwrap();
        let text = serde_json::to_string(&g.to_json()).unwrap();
        let back = SemanticGraph::from_json(&serde_json::from_str(&text).unwrap()).unwrap();
        assert_eq!(back.nodes(), g.nodes());
        assert_eq!(back.edges(), g.edges());
        assert!(SemanticGraph::from_json(&serde_json::json!({"classes": 3})).is_err());
        let bad_edge = serde_json::json!({"classes": 2, "nodes": [], "edges": [[0, 1]]});
        assert!(SemanticGraph::from_json(&bad_edge).is_err());
    }

    #[test]
    fn place_values_no_class_can_explain_are_refused() {
        let mut g = SemanticGraph::new(2);
        for bad in [
            vec![f64::NEG_INFINITY; 2],
            vec![f64::NAN, -1.0],
            vec![f64::INFINITY, -1.0],
            vec![-1.0],
        ] {
            assert!(
                g.add_node(0, NodeKind::Place, None, Some(bad.clone()))
                    .is_err(),
                "{bad:?}"
            );
        }
        assert!(g.nodes().is_empty(), "nothing added");
        g.add_node(
            0,
            NodeKind::Place,
            None,
            Some(vec![f64::NEG_INFINITY, -1.0]),
        )
        .unwrap();
    }

    #[test]
    fn swapping_classes_swaps_the_evidence_of_every_observed_node() {
        let mut g = SemanticGraph::new(3);
        g.add_node(1, NodeKind::Place, Some(0), Some(vec![-1.0, -2.0, -3.0]))
            .unwrap();
        g.add_node(2, NodeKind::Placeholder, Some(2), None).unwrap();
        g.add_edge(0, 1).unwrap();
        let s = g.with_swapped_classes(0, 2).unwrap();
        assert_eq!(s.log_values(0), &[-3.0, -2.0, -1.0]);
        assert_eq!(s.log_values(1), &[0.0, 0.0, 0.0]);
        assert_eq!(s.node(0).class, Some(0));
        assert_eq!(s.edges(), vec![(0, 1)]);
    }

    #[test]
    fn scaling_multiplies_observed_values_and_rejects_bad_scales() {
        let g = random_graph(6, 3, 4, (5.0, -1.0), |i| i % 3 == 0, 2);
        let h = g.scaled(0.25).unwrap();
        for i in 0..g.len() {
            let want: Vec<f64> = g.log_values(i).iter().map(|v| v * 0.25).collect();
            assert_eq!(h.log_values(i), want.as_slice());
            assert_eq!(
                h.node(i).log_values.is_some(),
                g.node(i).log_values.is_some()
            );
        }
        assert_eq!(g.scaled(1.0).unwrap(), g);
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(g.scaled(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn reference_likelihood_is_independent_uniform_and_swap_invariant() {
        let mut g = SemanticGraph::new(2);
        g.add_node(
            1,
            NodeKind::Place,
            None,
            Some(vec![(0.2f64).ln(), (0.6f64).ln()]),
        )
        .unwrap();
        g.add_node(2, NodeKind::Placeholder, None, None).unwrap();
        g.add_node(3, NodeKind::Place, None, Some(vec![f64::NEG_INFINITY, 0.0]))
            .unwrap();
        // (0.2 + 0.6) / 2 times (0 + 1) / 2; the placeholder contributes 1.
        let want = (0.4f64).ln() + (0.5f64).ln();
        assert!((g.log_reference_likelihood() - want).abs() < 1e-12);
        let s = g.with_swapped_classes(0, 1).unwrap();
        assert_eq!(s.log_reference_likelihood(), g.log_reference_likelihood());
    }

    #[test]
    fn bad_nodes_and_edges_are_errors() {
        let mut g = SemanticGraph::new(2);
        assert!(g.add_node(1, NodeKind::Place, Some(2), None).is_err());
        assert!(
            g.add_node(1, NodeKind::Place, None, Some(vec![0.0]))
                .is_err()
        );
        assert!(
            g.add_node(1, NodeKind::Place, None, Some(vec![f64::NAN, 0.0]))
                .is_err()
        );
        g.add_node(1, NodeKind::Place, None, None).unwrap();
        assert!(g.add_edge(0, 0).is_err());
        assert!(g.add_edge(0, 1).is_err());
    }
}
