//! Key expressions: each built by exactly one function here.
//!
//! Public keys start with `robot/` (inputs) or `semantic/` (outputs);
//! internal ones with `toponet/`. Names inside keys are [`Name`]s, so a key
//! can never gain a stray `/` or wildcard.

use std::fmt;

use crate::NodeKind;

/// A validated key segment: a robot, template, worker or service name.
/// Non-empty, at most 64 bytes of ASCII letters, digits, `-` and `_`.
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Name(String);

/// A string that cannot be a key segment.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0:?} is not a valid name: use 1-64 ASCII letters, digits, '-' or '_'")]
pub struct InvalidName(pub String);

impl Name {
    /// Validates `s` as a key segment.
    pub fn new(s: impl Into<String>) -> Result<Self, InvalidName> {
        let s = s.into();
        let ok = !s.is_empty()
            && s.len() <= 64
            && s.bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
        if ok { Ok(Name(s)) } else { Err(InvalidName(s)) }
    }

    /// The name as a string.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for Name {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::str::FromStr for Name {
    type Err = InvalidName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Name::new(s)
    }
}

impl serde::Serialize for Name {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.0)
    }
}

impl<'de> serde::Deserialize<'de> for Name {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        Name::new(s).map_err(serde::de::Error::custom)
    }
}

/// `robot/<robot>/scan`: laser scans, JSON [`crate::robot_to_toponet::ScanMessage`].
pub fn robot_scan(robot: &Name) -> String {
    format!("robot/{robot}/scan")
}

/// `robot/<robot>/pose`: poses, JSON [`crate::robot_to_toponet::PoseMessage`].
pub fn robot_pose(robot: &Name) -> String {
    format!("robot/{robot}/pose")
}

/// `toponet/<robot>/polar`: the scan-integrator's polar-grid queryable.
pub fn polar(robot: &Name) -> String {
    format!("toponet/{robot}/polar")
}

/// `toponet/<robot>/graph/delta`: the topo-mapper's graph deltas.
pub fn graph_delta(robot: &Name) -> String {
    format!("toponet/{robot}/graph/delta")
}

/// `toponet/<robot>/graph/snapshot`: the topo-mapper's snapshot queryable.
pub fn graph_snapshot(robot: &Name) -> String {
    format!("toponet/{robot}/graph/snapshot")
}

/// `toponet/<robot>/graph/history`: the topo-mapper's queryable of every
/// delta so far; the parameter `from=<seq>` asks for deltas `seq..`, each
/// one reply. A service that missed deltas replays them and so grows
/// exactly the state an undisturbed one has (a snapshot gives the same
/// graph, but not the same history).
pub fn graph_history(robot: &Name) -> String {
    format!("toponet/{robot}/graph/history")
}

/// `toponet/<robot>/likelihood/<place>`: one place's class likelihoods.
pub fn likelihood(robot: &Name, place: u64) -> String {
    format!("toponet/{robot}/likelihood/{place}")
}

/// Reads the place back from a [`likelihood`] key (of any robot).
pub fn parse_likelihood(key: &str) -> Option<u64> {
    let rest = key.strip_prefix("toponet/")?;
    let (_, place) = rest.split_once("/likelihood/")?;
    place.parse().ok()
}

/// `toponet/<robot>/likelihood/*`: every place's class likelihoods.
pub fn likelihood_all(robot: &Name) -> String {
    format!("toponet/{robot}/likelihood/*")
}

/// `toponet/<robot>/graph/mapper/<graph epoch, 16 hex digits>`: the
/// topo-mapper's liveliness token, held while it serves the robot's graph.
/// The epoch makes a mapper that begins a new graph a new token, seen come
/// up even while the old one's lease still runs (a router tells a client
/// of a key's first token only).
pub fn mapper_token(robot: &Name, graph_epoch: u64) -> String {
    format!("toponet/{robot}/graph/mapper/{graph_epoch:016x}")
}

/// `toponet/<robot>/graph/mapper/*`: the topo-mapper's tokens, of any graph.
pub fn mapper_tokens(robot: &Name) -> String {
    format!("toponet/{robot}/graph/mapper/*")
}

/// `toponet/eval/<template>/<worker>`: one template worker's part-batch queryable.
pub fn eval(template: &Name, worker: &Name) -> String {
    format!("toponet/eval/{template}/{worker}")
}

/// `toponet/workers/<template>/<worker>`: a template worker's liveliness token.
pub fn worker_token(template: &Name, worker: &Name) -> String {
    format!("toponet/workers/{template}/{worker}")
}

/// `toponet/workers/**`: every template worker's liveliness token.
pub fn worker_tokens() -> &'static str {
    "toponet/workers/**"
}

/// Reads `(template, worker)` back from a [`worker_token`] key.
pub fn parse_worker_token(key: &str) -> Option<(Name, Name)> {
    let rest = key.strip_prefix("toponet/workers/")?;
    let (template, worker) = rest.split_once('/')?;
    Some((Name::new(template).ok()?, Name::new(worker).ok()?))
}

/// `semantic/<robot>/places/<id>`: one place's semantics.
pub fn semantic_place(robot: &Name, id: u64) -> String {
    format!("semantic/{robot}/places/{id}")
}

/// `semantic/<robot>/placeholders/<id>`: one placeholder's semantics.
pub fn semantic_placeholder(robot: &Name, id: u64) -> String {
    format!("semantic/{robot}/placeholders/{id}")
}

/// Reads a node back from a [`semantic_place`] or [`semantic_placeholder`]
/// key (of any robot): its kind and id. Other `semantic/` keys (the
/// graph, novelty, health, even of a robot named `places`) give `None`.
pub fn parse_semantic_node(key: &str) -> Option<(NodeKind, u64)> {
    let rest = key.strip_prefix("semantic/")?;
    let (_, node) = rest.split_once('/')?;
    let (kind, id) = node.split_once('/')?;
    let kind = match kind {
        "places" => NodeKind::Place,
        "placeholders" => NodeKind::Placeholder,
        _ => return None,
    };
    Some((kind, id.parse().ok()?))
}

/// `semantic/<robot>/novelty`: how likely the map is under the model.
pub fn semantic_novelty(robot: &Name) -> String {
    format!("semantic/{robot}/novelty")
}

/// `semantic/<robot>/graph`: the topological graph.
pub fn semantic_graph(robot: &Name) -> String {
    format!("semantic/{robot}/graph")
}

/// `semantic/<robot>/health/<service>`: a service's health and counters.
pub fn semantic_health(robot: &Name, service: &Name) -> String {
    format!("semantic/{robot}/health/{service}")
}

/// `semantic/<robot>/**`: everything public about a robot.
pub fn semantic_all(robot: &Name) -> String {
    format!("semantic/{robot}/**")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_reject_key_syntax() {
        for bad in ["", "a/b", "*", "r1*", "$x", "a b", "é", &"x".repeat(65)] {
            assert!(Name::new(bad).is_err(), "{bad:?}");
        }
        assert!(Name::new("robot_1-a").is_ok());
    }

    #[test]
    fn worker_tokens_round_trip() {
        let t = Name::new("pair").unwrap();
        let w = Name::new("w-3").unwrap();
        assert_eq!(
            parse_worker_token(&worker_token(&t, &w)),
            Some((t.clone(), w.clone()))
        );
        assert_eq!(parse_worker_token("toponet/workers/pair"), None);
        assert_eq!(parse_worker_token("toponet/eval/pair/w"), None);
    }

    #[test]
    fn likelihood_keys_round_trip() {
        let r = Name::new("r1").unwrap();
        assert_eq!(parse_likelihood(&likelihood(&r, 42)), Some(42));
        assert_eq!(parse_likelihood("toponet/r1/likelihood/x"), None);
        assert_eq!(parse_likelihood("toponet/r1/graph/delta"), None);
        assert_eq!(parse_likelihood("semantic/r1/likelihood/3"), None);
    }

    #[test]
    fn semantic_node_keys_round_trip() {
        for robot in ["r1", "places", "placeholders"] {
            let r = Name::new(robot).unwrap();
            assert_eq!(
                parse_semantic_node(&semantic_place(&r, 7)),
                Some((NodeKind::Place, 7))
            );
            assert_eq!(
                parse_semantic_node(&semantic_placeholder(&r, 9)),
                Some((NodeKind::Placeholder, 9))
            );
            let health = semantic_health(&r, &Name::new("places").unwrap());
            for other in [semantic_novelty(&r), semantic_graph(&r), health] {
                assert_eq!(parse_semantic_node(&other), None, "{other}");
            }
        }
        assert_eq!(parse_semantic_node("semantic/r1/places/x"), None);
        assert_eq!(parse_semantic_node("semantic/r1/places/3/4"), None);
        assert_eq!(parse_semantic_node("toponet/r1/places/3"), None);
    }
}
