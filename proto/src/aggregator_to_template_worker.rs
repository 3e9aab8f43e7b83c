//! Part batches the aggregator sends a template worker, and the worker's
//! results (internal, query on [`crate::keys::eval`]).
//!
//! A part is an ordered tuple of graph nodes shaped like the template; the
//! worker sees only their per-class log-likelihoods (0 for every class of a
//! placeholder, whose observation is missing) and returns what exact
//! inference needs (DESIGN.md section 5, part evaluation contract).

use serde::{Deserialize, Serialize};

use crate::codec::{Internal, MessageKind};
use crate::keys::Name;
use crate::place_worker_to_aggregator::{MAX_CLASSES, log_values, place_values};

/// Most nodes a template may have.
pub const MAX_TEMPLATE_NODES: u32 = 16;

/// Most parts in one batch.
pub const MAX_PARTS: usize = 1 << 16;

/// Parts of one template family to evaluate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct PartBatch {
    /// Batch id, echoed in the results.
    pub batch: u64,
    /// The template family.
    pub template: Name,
    /// Classes per node `C`.
    pub classes: u32,
    /// Nodes per part `n` (the template's size).
    pub nodes_per_part: u32,
    /// `[(part * n + slot) * C + c]`: `log P(x | y = c)` of the node in
    /// that slot, `-inf` or finite within
    /// [`MAX_LOG_MAGNITUDE`](crate::place_worker_to_aggregator::MAX_LOG_MAGNITUDE).
    pub log_values: Vec<f64>,
    /// Empty, or `[part * n + slot]`: a known class, `u32::MAX` where unknown.
    pub clamps: Vec<u32>,
    /// Whether to return the clamped values.
    pub want_clamped: bool,
    /// Whether to return the MPE.
    pub want_mpe: bool,
}

impl PartBatch {
    /// A batch asking for everything, nothing clamped.
    pub fn new(
        batch: u64,
        template: Name,
        classes: u32,
        nodes_per_part: u32,
        log_values: Vec<f64>,
    ) -> Self {
        PartBatch {
            batch,
            template,
            classes,
            nodes_per_part,
            log_values,
            clamps: Vec::new(),
            want_clamped: true,
            want_mpe: true,
        }
    }

    /// Number of parts.
    pub fn len(&self) -> usize {
        self.log_values.len() / ((self.classes * self.nodes_per_part) as usize).max(1)
    }

    /// Whether the batch has no part.
    pub fn is_empty(&self) -> bool {
        self.log_values.is_empty()
    }
}

impl Internal for PartBatch {
    const KIND: MessageKind = MessageKind::PartBatch;
    fn validate(&self) -> Result<(), String> {
        sizes(self.classes, self.nodes_per_part)?;
        let per = (self.classes * self.nodes_per_part) as usize;
        if self.log_values.len() % per != 0 {
            return Err(format!(
                "{} values is not a whole number of parts of {per}",
                self.log_values.len()
            ));
        }
        let parts = self.len();
        if parts > MAX_PARTS {
            return Err(format!("at most {MAX_PARTS} parts per batch, got {parts}"));
        }
        place_values("part values", &self.log_values)?;
        let slots = parts * self.nodes_per_part as usize;
        if !self.clamps.is_empty() && self.clamps.len() != slots {
            return Err(format!("{} clamps for {slots} slots", self.clamps.len()));
        }
        if self
            .clamps
            .iter()
            .any(|&c| c != u32::MAX && c >= self.classes)
        {
            return Err("a clamp is out of range".into());
        }
        Ok(())
    }
}

/// What a worker returns for a batch, in the batch's part order.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct PartResults {
    /// The batch answered.
    pub batch: u64,
    /// Classes per node `C`.
    pub classes: u32,
    /// Nodes per part `n`.
    pub nodes_per_part: u32,
    /// Per part: `log S_k`.
    pub log_value: Vec<f64>,
    /// Empty unless asked for, else `[(part * n + slot) * C + c]`: `log S_k` with the slot clamped to `c`.
    pub log_clamped: Vec<f64>,
    /// Empty unless asked for, else per part the log max-product value.
    pub mpe_log_value: Vec<f64>,
    /// Empty unless asked for, else `[part * n + slot]`: the MPE class.
    pub mpe_assignment: Vec<u32>,
}

impl PartResults {
    /// A batch's results.
    pub fn new(
        batch: u64,
        classes: u32,
        nodes_per_part: u32,
        log_value: Vec<f64>,
        log_clamped: Vec<f64>,
        mpe_log_value: Vec<f64>,
        mpe_assignment: Vec<u32>,
    ) -> Self {
        PartResults {
            batch,
            classes,
            nodes_per_part,
            log_value,
            log_clamped,
            mpe_log_value,
            mpe_assignment,
        }
    }

    /// Whether these results answer `batch` in full: its id, its shape,
    /// one value per part, and the clamped values and MPE it asked for. A
    /// reply can be a valid message and still answer another question (a
    /// worker with another class setup, or one that left something out);
    /// the receiver must not take it as the answer.
    pub fn check_answers(&self, batch: &PartBatch) -> Result<(), String> {
        if self.batch != batch.batch {
            return Err(format!(
                "results of batch {} for batch {}",
                self.batch, batch.batch
            ));
        }
        if (self.classes, self.nodes_per_part) != (batch.classes, batch.nodes_per_part) {
            return Err(format!(
                "results for {} classes and {} nodes per part, asked {} and {}",
                self.classes, self.nodes_per_part, batch.classes, batch.nodes_per_part
            ));
        }
        let parts = batch.len();
        if self.log_value.len() != parts {
            return Err(format!(
                "{} results for {parts} parts",
                self.log_value.len()
            ));
        }
        if batch.want_clamped && parts > 0 && self.log_clamped.is_empty() {
            return Err("clamped values asked for and missing".into());
        }
        if batch.want_mpe && parts > 0 && self.mpe_log_value.is_empty() {
            return Err("MPE asked for and missing".into());
        }
        Ok(())
    }
}

impl Internal for PartResults {
    const KIND: MessageKind = MessageKind::PartResults;
    fn validate(&self) -> Result<(), String> {
        sizes(self.classes, self.nodes_per_part)?;
        let parts = self.log_value.len();
        if parts > MAX_PARTS {
            return Err(format!("at most {MAX_PARTS} parts per batch, got {parts}"));
        }
        let slots = parts * self.nodes_per_part as usize;
        let c = self.classes as usize;
        if !(self.log_clamped.is_empty() || self.log_clamped.len() == slots * c) {
            return Err(format!(
                "{} clamped values for {slots} slots",
                self.log_clamped.len()
            ));
        }
        let mpe_ok = (self.mpe_log_value.is_empty() && self.mpe_assignment.is_empty())
            || (self.mpe_log_value.len() == parts && self.mpe_assignment.len() == slots);
        if !mpe_ok {
            return Err("MPE values do not match the parts".into());
        }
        log_values("results", &self.log_value)?;
        log_values("clamped values", &self.log_clamped)?;
        log_values("MPE values", &self.mpe_log_value)?;
        if self.mpe_assignment.iter().any(|&k| k >= self.classes) {
            return Err("an MPE class is out of range".into());
        }
        Ok(())
    }
}

fn sizes(classes: u32, nodes: u32) -> Result<(), String> {
    if !(2..=MAX_CLASSES as u32).contains(&classes) {
        return Err(format!("2..={MAX_CLASSES} classes, got {classes}"));
    }
    if !(1..=MAX_TEMPLATE_NODES).contains(&nodes) {
        return Err(format!(
            "1..={MAX_TEMPLATE_NODES} nodes per part, got {nodes}"
        ));
    }
    Ok(())
}
