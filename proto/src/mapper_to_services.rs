//! The topo-mapper's graph, as deltas and snapshots (internal, keys
//! [`crate::keys::graph_delta`] and the [`crate::keys::graph_snapshot`] queryable).
//!
//! Deltas are numbered from 1 without gaps; a receiver that sees a gap
//! asks for a snapshot, whose `seq` is the last delta it contains.
//!
//! # Which graph
//!
//! Sequence numbers and node ids are unique within one graph only: a
//! topo-mapper that begins a new graph (no graph log, or its log deleted)
//! numbers both from 1 again. So every delta and snapshot names its graph,
//! [`GraphDelta::graph_epoch`]: a number the mapper chooses when it begins
//! the graph (never 0) and keeps across restarts from its graph log; the
//! place-worker echoes it in its likelihoods
//! ([`crate::PlaceLikelihoods::graph_epoch`]).
//!
//! A consumer follows the graph of the first delta or non-empty snapshot it
//! takes. A delta of another graph makes it ask the mapper's snapshot
//! ([`follow`] says which case is which): if the snapshot is of the graph
//! it follows, the delta is a late one of a graph the mapper no longer
//! grows, and is dropped and counted (`deltas_other_graph`); if the
//! snapshot is of another graph, the mapper began a new one: the consumer
//! logs it once, counts it (`graph_restarts`), drops everything it holds of
//! the old graph and starts over from the new one, as it catches up after a
//! gap. A snapshot of another graph read for any other reason (a gap) is
//! the same news. If the snapshot cannot be read, the delta is dropped and
//! counted, and the next one asks again. Likelihoods of a graph other than
//! the one followed are dropped and counted (`likelihoods_other_graph`).
//! The rule needs no order between graphs: the mapper's snapshot says
//! which one is current.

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
    /// The graph this delta changes: the epoch its topo-mapper chose when
    /// it began the graph (never 0; module docs, "Which graph").
    pub graph_epoch: u64,
    /// Sequence number within the graph, 1 for the first delta.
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
    /// Delta `seq` of graph `graph_epoch`.
    pub fn new(
        graph_epoch: u64,
        seq: u64,
        stamp: f64,
        nodes: Vec<NodeRecord>,
        removed: Vec<u64>,
        edges: Vec<(u64, u64)>,
    ) -> Self {
        GraphDelta {
            graph_epoch,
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
        graph_epoch(self.graph_epoch)?;
        if self.seq == 0 {
            return Err("delta seq starts at 1".into());
        }
        finite("stamp", &[self.stamp])?;
        validate_graph(&self.nodes, &self.edges, false)
    }
}

/// The whole graph after delta `seq`. (`Default` is an empty graph of
/// epoch 0, which no mapper sends: not valid on the wire.)
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct GraphSnapshot {
    /// The graph: the epoch its topo-mapper chose when it began it (never
    /// 0 on the wire; module docs, "Which graph").
    pub graph_epoch: u64,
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
    /// Graph `graph_epoch` as of delta `seq`.
    pub fn new(
        graph_epoch: u64,
        seq: u64,
        stamp: f64,
        nodes: Vec<NodeRecord>,
        edges: Vec<(u64, u64)>,
    ) -> Self {
        GraphSnapshot {
            graph_epoch,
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
        graph_epoch(self.graph_epoch)?;
        finite("stamp", &[self.stamp])?;
        validate_graph(&self.nodes, &self.edges, true)
    }
}

/// `Err` for graph epoch 0, which names no graph.
pub(crate) fn graph_epoch(epoch: u64) -> Result<(), String> {
    if epoch == 0 {
        Err("graph_epoch 0 names no graph".into())
    } else {
        Ok(())
    }
}

/// How a message of graph `seen` relates to the graph a consumer follows
/// (`followed`, 0 before it follows any): the rule of the module docs,
/// "Which graph".
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Follow {
    /// The graph followed: take the message as usual.
    Same,
    /// The consumer follows no graph yet: it follows `seen` from now on.
    First,
    /// Another graph. Of a delta: ask the mapper's snapshot, and judge
    /// the snapshot's graph in turn. Of the snapshot: the mapper began a
    /// new graph; start over from it. (A snapshot that answers [`Follow::Same`]
    /// makes the delta a late one of an old graph: drop it.)
    Other,
}

/// The rule of the module docs, "Which graph", for a message of graph
/// `seen` to a consumer that follows graph `followed` (0: none yet).
pub fn follow(followed: u64, seen: u64) -> Follow {
    if seen == followed {
        Follow::Same
    } else if followed == 0 {
        Follow::First
    } else {
        Follow::Other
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{decode, encode};

    #[test]
    fn graph_epoch_zero_is_refused_on_the_wire() {
        let d = GraphDelta::new(0, 1, 1.0, Vec::new(), Vec::new(), Vec::new());
        let e = decode::<GraphDelta>(&encode(&d)).unwrap_err();
        assert!(e.to_string().contains("graph_epoch 0"), "{e}");
        let s = GraphSnapshot::default();
        assert!(decode::<GraphSnapshot>(&encode(&s)).is_err());
        let s = GraphSnapshot::new(7, 0, 0.0, Vec::new(), Vec::new());
        assert_eq!(decode::<GraphSnapshot>(&encode(&s)), Ok(s));
    }

    #[test]
    fn a_consumer_follows_the_first_graph_then_asks_the_snapshot() {
        assert_eq!(follow(0, 5), Follow::First);
        assert_eq!(follow(5, 5), Follow::Same);
        // A delta of graph 9 while following 5: the snapshot decides.
        assert_eq!(follow(5, 9), Follow::Other);
        // The snapshot is still of graph 5: the delta was a late one.
        assert_eq!(follow(5, 5), Follow::Same);
        // The snapshot is of graph 9 (or of a third graph): start over.
        assert_eq!(follow(5, 9), Follow::Other);
        assert_eq!(follow(5, 11), Follow::Other);
    }
}
