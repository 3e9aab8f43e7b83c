//! The place-worker's answer for one place: `log P(x | y = c)` per class
//! (internal, key [`crate::keys::likelihood`]).

use serde::{Deserialize, Serialize};

use crate::codec::{Internal, MessageKind};

/// Most classes a model may have.
pub const MAX_CLASSES: usize = 64;

/// Largest magnitude of a finite place value `log P(x | y = c)`: far
/// beyond any observation's (a place model's are in the hundreds to
/// thousands), small enough that sums over a template's nodes and the
/// differences inference takes stay exact to well under 1e-6.
pub const MAX_LOG_MAGNITUDE: f64 = 1e9;

/// Per-class log-likelihoods of one place's observation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct PlaceLikelihoods {
    /// The place's node id.
    pub place: u64,
    /// The graph the place belongs to: the epoch of the delta or snapshot
    /// it came in (never 0; [`crate::mapper_to_services`], "Which graph").
    pub graph_epoch: u64,
    /// The graph delta whose observation was evaluated.
    pub graph_seq: u64,
    /// Stamp (s) of that observation.
    pub stamp: f64,
    /// `log P(x | y = c)` in the model's class order; each within
    /// [`MAX_LOG_MAGNITUDE`] or `-inf`, and not all `-inf` (the
    /// observation is possible under some class).
    pub log_likelihoods: Vec<f64>,
}

impl PlaceLikelihoods {
    /// The likelihoods of `place` of graph `graph_epoch`, evaluated as of
    /// its delta `graph_seq`.
    pub fn new(
        place: u64,
        graph_epoch: u64,
        graph_seq: u64,
        stamp: f64,
        log_likelihoods: Vec<f64>,
    ) -> Self {
        PlaceLikelihoods {
            place,
            graph_epoch,
            graph_seq,
            stamp,
            log_likelihoods,
        }
    }
}

impl Internal for PlaceLikelihoods {
    const KIND: MessageKind = MessageKind::PlaceLikelihoods;
    fn validate(&self) -> Result<(), String> {
        crate::mapper_to_services::graph_epoch(self.graph_epoch)?;
        if !self.stamp.is_finite() {
            return Err("stamp must be finite".into());
        }
        place_values("log_likelihoods", &self.log_likelihoods)?;
        if !(2..=MAX_CLASSES).contains(&self.log_likelihoods.len()) {
            return Err(format!(
                "2..={MAX_CLASSES} classes, got {}",
                self.log_likelihoods.len()
            ));
        }
        if self.log_likelihoods.iter().all(|&v| v == f64::NEG_INFINITY) {
            return Err("log_likelihoods are all -inf: no class can explain the place".into());
        }
        Ok(())
    }
}

/// `Err` unless every value is `-inf` or finite within [`MAX_LOG_MAGNITUDE`].
pub(crate) fn place_values(what: &str, values: &[f64]) -> Result<(), String> {
    if values
        .iter()
        .all(|v| *v == f64::NEG_INFINITY || v.abs() <= MAX_LOG_MAGNITUDE)
    {
        Ok(())
    } else {
        Err(format!(
            "{what} must be -inf or finite within {MAX_LOG_MAGNITUDE:e}"
        ))
    }
}

/// `Err` if any value is NaN or `+inf` (a log-probability is at most finite).
pub(crate) fn log_values(what: &str, values: &[f64]) -> Result<(), String> {
    if values.iter().all(|v| !v.is_nan() && *v != f64::INFINITY) {
        Ok(())
    } else {
        Err(format!("{what} must be finite or -inf"))
    }
}
