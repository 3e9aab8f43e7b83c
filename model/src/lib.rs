//! # toponet-model
//!
//! The TopoNet model: what turns place observations and a topological graph
//! into class posteriors and a map likelihood. Pure library: no Zenoh, no
//! tokio, no I/O beyond its own model files; seeded randomness.
//!
//! # Layout
//!
//! - [`place`]: the local place model, a DGSM-shaped SPN per class over a
//!   place's polar grid, trained discriminatively.
//! - [`graph`]: the semantic graph: places, placeholders, known classes,
//!   place values, adjacency.
//! - [`template`]: sub-map templates (singleton, pair, paths of three to
//!   five, stars) and parts.
//! - [`decompose`]: randomised greedy decompositions into template-shaped
//!   parts, and their incremental extension as the graph grows.
//! - [`template_spn`]: template SPNs and the part evaluation contract the
//!   template workers call (`evaluate_parts`).
//! - [`instantiate`]: the instantiated TopoNet of one map and the exact
//!   aggregation of part results over N decompositions.
//! - [`topo`]: the trained TopoNet (one template SPN per template) and
//!   in-process inference.
//! - [`mrf`]: the baseline: local SPNs plus a pairwise MRF by loopy BP.
//! - [`novelty`]: the per-node map likelihood, the class-swap protocol, ROC and AUC.
//! - [`metrics`]: accuracies, their mean and standard deviation, confusion
//!   matrices, the argmax decision rule.
//! - [`error`]: the error type of everything but the place model.

#![deny(missing_docs)]

pub mod decompose;
pub mod error;
pub mod graph;
pub mod instantiate;
pub mod metrics;
pub mod mrf;
pub mod novelty;
pub mod place;
pub mod template;
pub mod template_spn;
pub mod topo;

pub use place::{PlaceModel, PlaceModelConfig, PlaceModelError, TrainConfig, UnknownCells};
