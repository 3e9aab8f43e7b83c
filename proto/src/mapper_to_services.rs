//! The topo-mapper's graph, as deltas and snapshots (internal, keys
//! [`crate::keys::graph_delta`] and the [`crate::keys::graph_snapshot`] queryable).
//!
//! Deltas are numbered from 1 without gaps; a receiver that sees a gap
//! asks for a snapshot, whose `seq` is the last delta it contains.

use std::collections::BTreeSet;

use serde::{Deserialize, Serialize};

use crate::codec::{Internal, MessageKind, finite};
use crate::mapper_to_integrator::{polar_cells, view_cells};

/// What a graph node is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[non_exhaustive]
pub enum NodeKind {
    /// A place the robot has been to; it carries an observation.
    Place,
    /// A reachable, unexplored lattice point next to known free space.
    Placeholder,
}

impl NodeKind {
    /// `"place"` or `"placeholder"`, as in the public JSON.
    pub fn as_str(self) -> &'static str {
        match self {
            NodeKind::Place => "place",
            NodeKind::Placeholder => "placeholder",
        }
    }
}

/// A node as added or changed (a placeholder that became a place keeps its id).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct NodeRecord {
    /// Node id, unique per robot, never reused.
    pub id: u64,
    /// Place or placeholder.
    pub kind: NodeKind,
    /// x (m) of its lattice point.
    pub x: f64,
    /// y (m) of its lattice point.
    pub y: f64,
    /// Time (s) it was added or last changed.
    pub stamp: f64,
    /// A place's polar grid (1176 cell states); `None` for placeholders.
    pub polar: Option<Vec<u8>>,
    /// More grids of a place, seen from points around it (at most
    /// [`crate::MAX_VIEWS`]); its place value is the mean over these and
    /// `polar`. Empty for placeholders.
    pub views: Vec<Vec<u8>>,
}

impl NodeRecord {
    /// A node record.
    pub fn new(
        id: u64,
        kind: NodeKind,
        x: f64,
        y: f64,
        stamp: f64,
        polar: Option<Vec<u8>>,
    ) -> Self {
        NodeRecord {
            id,
            kind,
            x,
            y,
            stamp,
            polar,
            views: Vec::new(),
        }
    }

    /// The record with these extra views of its place.
    pub fn with_views(mut self, views: Vec<Vec<u8>>) -> Self {
        self.views = views;
        self
    }

    fn validate(&self) -> Result<(), String> {
        finite("node x, y, stamp", &[self.x, self.y, self.stamp])?;
        view_cells(&self.views)?;
        if self.kind == NodeKind::Placeholder && !self.views.is_empty() {
            return Err(format!("placeholder {} has views", self.id));
        }
        match (self.kind, &self.polar) {
            (NodeKind::Place, Some(p)) => polar_cells(p),
            (NodeKind::Placeholder, None) => Ok(()),
            (NodeKind::Place, None) => Err(format!("place {} has no polar grid", self.id)),
            (NodeKind::Placeholder, Some(_)) => {
                Err(format!("placeholder {} has a polar grid", self.id))
            }
            #[allow(unreachable_patterns)]
            _ => Err("unknown node kind".into()),
        }
    }
}

/// One change of the graph.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct GraphDelta {
    /// Sequence number, 1 for the first delta.
    pub seq: u64,
    /// Time (s) of the pose that caused it.
    pub stamp: f64,
    /// Nodes added or changed.
    pub nodes: Vec<NodeRecord>,
    /// Ids of nodes removed (with their edges).
    pub removed: Vec<u64>,
    /// Edges added, `(a, b)` with `a < b`.
    pub edges: Vec<(u64, u64)>,
}

impl GraphDelta {
    /// A delta.
    pub fn new(
        seq: u64,
        stamp: f64,
        nodes: Vec<NodeRecord>,
        removed: Vec<u64>,
        edges: Vec<(u64, u64)>,
    ) -> Self {
        GraphDelta {
            seq,
            stamp,
            nodes,
            removed,
            edges,
        }
    }
}

impl GraphDelta {
    /// The first edge with an end that is neither a node of this delta nor
    /// `known` to the receiver: a delta that cannot follow the graph the
    /// receiver has.
    pub fn missing_endpoint(&self, known: impl Fn(u64) -> bool) -> Option<(u64, u64)> {
        let ids: BTreeSet<u64> = self.nodes.iter().map(|n| n.id).collect();
        let here = |id: u64| ids.contains(&id);
        self.edges
            .iter()
            .copied()
            .find(|&(a, b)| !(known(a) || here(a)) || !(known(b) || here(b)))
    }
}

impl Internal for GraphDelta {
    const KIND: MessageKind = MessageKind::GraphDelta;
    fn validate(&self) -> Result<(), String> {
        if self.seq == 0 {
            return Err("delta seq starts at 1".into());
        }
        finite("stamp", &[self.stamp])?;
        validate_graph(&self.nodes, &self.edges, false)
    }
}

/// The whole graph after delta `seq`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct GraphSnapshot {
    /// Last delta included (0: empty graph).
    pub seq: u64,
    /// Time (s) of that delta.
    pub stamp: f64,
    /// Every node.
    pub nodes: Vec<NodeRecord>,
    /// Every edge, `(a, b)` with `a < b`.
    pub edges: Vec<(u64, u64)>,
}

impl GraphSnapshot {
    /// A snapshot.
    pub fn new(seq: u64, stamp: f64, nodes: Vec<NodeRecord>, edges: Vec<(u64, u64)>) -> Self {
        GraphSnapshot {
            seq,
            stamp,
            nodes,
            edges,
        }
    }
}

impl Internal for GraphSnapshot {
    const KIND: MessageKind = MessageKind::GraphSnapshot;
    fn validate(&self) -> Result<(), String> {
        finite("stamp", &[self.stamp])?;
        validate_graph(&self.nodes, &self.edges, true)
    }
}

fn validate_graph(nodes: &[NodeRecord], edges: &[(u64, u64)], closed: bool) -> Result<(), String> {
    let mut ids = BTreeSet::new();
    for n in nodes {
        n.validate()?;
        if !ids.insert(n.id) {
            return Err(format!("node {} listed twice", n.id));
        }
    }
    let mut seen = BTreeSet::new();
    for &(a, b) in edges {
        if a >= b {
            return Err(format!("edge ({a}, {b}) must have a < b"));
        }
        if !seen.insert((a, b)) {
            return Err(format!("edge ({a}, {b}) listed twice"));
        }
        if closed && !(ids.contains(&a) && ids.contains(&b)) {
            return Err(format!("edge ({a}, {b}) names a node not in the snapshot"));
        }
    }
    Ok(())
}
