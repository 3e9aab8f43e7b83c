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
//! - [`metrics`]: accuracies, their mean and standard deviation, confusion matrices.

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
