//! What TopoNet publishes (public JSON under [`crate::keys::semantic_all`]):
//! per-node semantics, novelty, the graph, and each service's health.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::codec::{Public, finite};
use crate::mapper_to_services::NodeKind;

/// Class distributions in JSON: class code to probability.
pub type ClassDistribution = BTreeMap<String, f64>;

/// One node's semantics, on `semantic/<robot>/places/<id>` or
/// `semantic/<robot>/placeholders/<id>`.
///
/// `posterior` is `P(y_i | x_explored)` of the whole TopoNet; `local` the
/// place model alone (uniform prior), `null` for a placeholder.
///
/// Example (`proto/src/examples/node_semantics.json`):
///
/// ```json
#[doc = include_str!("examples/node_semantics.json")]
/// ```
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct NodeSemantics {
    /// Node id.
    pub id: u64,
    /// `"place"` or `"placeholder"`.
    #[serde(with = "kind_str")]
    pub kind: NodeKind,
    /// x (m).
    pub x: f64,
    /// y (m).
    pub y: f64,
    /// Posterior over the setup's class codes (sums to 1).
    pub posterior: ClassDistribution,
    /// The node's class in the most probable explanation of the whole map.
    pub mpe: String,
    /// Local place-model posterior; `null` for placeholders.
    pub local: Option<ClassDistribution>,
    /// Stamp (s) of the newest observation this result includes.
    pub stamp: f64,
}

impl NodeSemantics {
    /// A node's semantics.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        id: u64,
        kind: NodeKind,
        x: f64,
        y: f64,
        posterior: ClassDistribution,
        mpe: String,
        local: Option<ClassDistribution>,
        stamp: f64,
    ) -> Self {
        NodeSemantics {
            id,
            kind,
            x,
            y,
            posterior,
            mpe,
            local,
            stamp,
        }
    }
}

mod kind_str {
    use super::NodeKind;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(k: &NodeKind, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(k.as_str())
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<NodeKind, D::Error> {
        match String::deserialize(d)?.as_str() {
            "place" => Ok(NodeKind::Place),
            "placeholder" => Ok(NodeKind::Placeholder),
            other => Err(serde::de::Error::custom(format!(
                "unknown node kind {other:?}"
            ))),
        }
    }
}

fn distribution(what: &str, d: &ClassDistribution) -> Result<(), String> {
    let values: Vec<f64> = d.values().copied().collect();
    finite(what, &values)?;
    let sum: f64 = values.iter().sum();
    if values.iter().any(|&p| !(0.0..=1.0 + 1e-9).contains(&p)) || (sum - 1.0).abs() > 1e-6 {
        return Err(format!("{what} must be probabilities summing to 1"));
    }
    Ok(())
}

impl Public for NodeSemantics {
    fn validate(&self) -> Result<(), String> {
        finite("x, y, stamp", &[self.x, self.y, self.stamp])?;
        distribution("posterior", &self.posterior)?;
        if let Some(l) = &self.local {
            distribution("local", l)?;
        }
        if !self.posterior.contains_key(&self.mpe) {
            return Err(format!("mpe {:?} is not a posterior class", self.mpe));
        }
        Ok(())
    }
}

/// How likely the explored map is under the model, on `semantic/<robot>/novelty`.
///
/// Example (`proto/src/examples/novelty.json`):
///
/// ```json
#[doc = include_str!("examples/novelty.json")]
/// ```
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct Novelty {
    /// Stamp (s) of the newest observation included.
    pub stamp: f64,
    /// `log P(x_explored)` of the whole TopoNet.
    pub log_likelihood: f64,
    /// Explored places.
    pub places: u64,
    /// `log_likelihood / places` (0 with no places).
    pub per_place: f64,
    /// `(log P(x_explored) - log P_ref(x_explored)) / places` (0 with no
    /// places): the log-likelihood ratio per place of the TopoNet against a
    /// reference that takes every place alone with a uniform class prior. It
    /// leaves out how sharp each place's own evidence is, which dominates
    /// `per_place` from map to map, and keeps what the semantic layout adds:
    /// the novelty score (absent in messages from before it existed: 0).
    #[serde(default)]
    pub structure_per_place: f64,
    /// The configured threshold on `structure_per_place`, if any.
    pub threshold: Option<f64>,
    /// `structure_per_place < threshold`, if a threshold is set.
    pub novel: Option<bool>,
}

impl Novelty {
    /// A novelty message from the map's `log_likelihood`, the reference
    /// model's `log_reference` over the same `places`, and the threshold.
    pub fn new(
        stamp: f64,
        log_likelihood: f64,
        log_reference: f64,
        places: u64,
        threshold: Option<f64>,
    ) -> Self {
        let per = |x: f64| if places == 0 { 0.0 } else { x / places as f64 };
        let per_place = per(log_likelihood);
        let structure_per_place = per(log_likelihood - log_reference);
        Novelty {
            stamp,
            log_likelihood,
            places,
            per_place,
            structure_per_place,
            threshold,
            novel: threshold.map(|t| structure_per_place < t),
        }
    }
}

impl Public for Novelty {
    fn validate(&self) -> Result<(), String> {
        finite(
            "stamp, log_likelihood, per_place, structure_per_place",
            &[
                self.stamp,
                self.log_likelihood,
                self.per_place,
                self.structure_per_place,
            ],
        )?;
        if let Some(t) = self.threshold {
            finite("threshold", &[t])?;
        }
        Ok(())
    }
}

/// A node of [`GraphView`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct GraphNode {
    /// Node id.
    pub id: u64,
    /// `"place"` or `"placeholder"`.
    #[serde(with = "kind_str")]
    pub kind: NodeKind,
    /// x (m).
    pub x: f64,
    /// y (m).
    pub y: f64,
}

impl GraphNode {
    /// A graph node.
    pub fn new(id: u64, kind: NodeKind, x: f64, y: f64) -> Self {
        GraphNode { id, kind, x, y }
    }
}

/// The topological graph, on `semantic/<robot>/graph`.
///
/// Example (`proto/src/examples/graph.json`):
///
/// ```json
#[doc = include_str!("examples/graph.json")]
/// ```
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct GraphView {
    /// Stamp (s) of the newest change.
    pub stamp: f64,
    /// Every node.
    pub nodes: Vec<GraphNode>,
    /// Every edge, `[a, b]` with `a < b`.
    pub edges: Vec<(u64, u64)>,
}

impl GraphView {
    /// A graph view.
    pub fn new(stamp: f64, nodes: Vec<GraphNode>, edges: Vec<(u64, u64)>) -> Self {
        GraphView {
            stamp,
            nodes,
            edges,
        }
    }
}

impl Public for GraphView {
    fn validate(&self) -> Result<(), String> {
        finite("stamp", &[self.stamp])?;
        let ids: std::collections::BTreeSet<u64> = self.nodes.iter().map(|n| n.id).collect();
        if ids.len() != self.nodes.len() {
            return Err("a node is listed twice".into());
        }
        for n in &self.nodes {
            if !(n.x.is_finite() && n.y.is_finite()) {
                return Err(format!("node {} x, y must be finite", n.id));
            }
        }
        for &(a, b) in &self.edges {
            if a >= b || !ids.contains(&a) || !ids.contains(&b) {
                return Err(format!(
                    "edge [{a}, {b}] is not between two listed nodes with a < b"
                ));
            }
        }
        Ok(())
    }
}

/// A service's health, on `semantic/<robot>/health/<service>`.
///
/// `rejected` counts inputs that were logged and dropped, by reason.
///
/// Example (`proto/src/examples/health.json`):
///
/// ```json
#[doc = include_str!("examples/health.json")]
/// ```
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct Health {
    /// Service name.
    pub service: String,
    /// Instance id (the Zenoh session id or worker id).
    pub instance: String,
    /// Wall-clock time (s since the Unix epoch) of this report.
    pub stamp: f64,
    /// Seconds since the service started.
    pub uptime_s: f64,
    /// Work counters.
    pub counters: BTreeMap<String, u64>,
    /// Rejected inputs by reason.
    pub rejected: BTreeMap<String, u64>,
}

impl Health {
    /// A health report.
    pub fn new(
        service: String,
        instance: String,
        stamp: f64,
        uptime_s: f64,
        counters: BTreeMap<String, u64>,
        rejected: BTreeMap<String, u64>,
    ) -> Self {
        Health {
            service,
            instance,
            stamp,
            uptime_s,
            counters,
            rejected,
        }
    }
}

impl Public for Health {
    fn validate(&self) -> Result<(), String> {
        finite("stamp, uptime_s", &[self.stamp, self.uptime_s])
    }
}
