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

    /// Whether these results answer `batch` in full and could have come
    /// from evaluating it: its id, its shape, one value per part, the
    /// clamped values and MPE it asked for ([`ResultsError::Unanswered`]
    /// otherwise: a worker with another class setup, or one that left
    /// something out), and values that some template SPN gives for these
    /// place values ([`ResultsError::Impossible`] otherwise: a broken or
    /// hostile worker). The receiver must not take such results as the
    /// answer; the bounds are in [`check_part`].
    pub fn check_answers(&self, batch: &PartBatch) -> Result<(), ResultsError> {
        let unanswered = |m: String| Err(ResultsError::Unanswered(m));
        if self.batch != batch.batch {
            return unanswered(format!(
                "results of batch {} for batch {}",
                self.batch, batch.batch
            ));
        }
        if (self.classes, self.nodes_per_part) != (batch.classes, batch.nodes_per_part) {
            return unanswered(format!(
                "results for {} classes and {} nodes per part, asked {} and {}",
                self.classes, self.nodes_per_part, batch.classes, batch.nodes_per_part
            ));
        }
        let parts = batch.len();
        if self.log_value.len() != parts {
            return unanswered(format!(
                "{} results for {parts} parts",
                self.log_value.len()
            ));
        }
        if batch.want_clamped && parts > 0 && self.log_clamped.is_empty() {
            return unanswered("clamped values asked for and missing".into());
        }
        if batch.want_mpe && parts > 0 && self.mpe_log_value.is_empty() {
            return unanswered("MPE asked for and missing".into());
        }
        // What decoding checks, again, so that the indexing below holds
        // for a batch and results that were never decoded.
        if let Err(e) = batch.validate() {
            return unanswered(format!("the batch itself is invalid: {e}"));
        }
        let (n, c) = (batch.nodes_per_part as usize, batch.classes as usize);
        let per = n * c;
        if !(self.log_clamped.is_empty() || self.log_clamped.len() == parts * per) {
            return unanswered(format!(
                "{} clamped values for {} slots",
                self.log_clamped.len(),
                parts * n
            ));
        }
        let mpe = !self.mpe_log_value.is_empty() || !self.mpe_assignment.is_empty();
        if mpe && (self.mpe_log_value.len() != parts || self.mpe_assignment.len() != parts * n) {
            return unanswered("MPE values do not match the parts".into());
        }
        for p in 0..parts {
            let slots = p * n..(p + 1) * n;
            let values = p * per..(p + 1) * per;
            check_part(
                &batch.log_values[values.clone()],
                batch.clamps.get(slots.clone()).unwrap_or(&[]),
                c,
                self.log_value[p],
                self.log_clamped.get(values).unwrap_or(&[]),
                self.mpe_log_value
                    .get(p)
                    .map(|&m| (m, &self.mpe_assignment[slots])),
            )
            .map_err(|reason| ResultsError::Impossible {
                batch: self.batch,
                part: p,
                reason,
            })?;
        }
        Ok(())
    }
}

/// Why part results are not the answer to a batch
/// ([`PartResults::check_answers`]).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ResultsError {
    /// They answer another question: another batch, class setup or part
    /// size, or something asked for is missing.
    #[error("{0}")]
    Unanswered(String),
    /// They have the batch's shape but hold a value that no evaluation of
    /// the batch by a template SPN gives.
    #[error(
        "part {part} of batch {batch}: {reason}, which no template SPN gives for the part's place values"
    )]
    Impossible {
        /// The batch answered.
        batch: u64,
        /// The part, in the batch's order.
        part: usize,
        /// The bound the results break.
        reason: String,
    },
}

/// Absolute slack (nats) of the bounds of [`check_part`]. A template SPN's
/// weight rows sum to 1 within 1e-6 (what `toponet_spn` accepts), so each
/// sum layer may move a value by 1e-6 nats: this covers a thousand layers
/// (template SPNs have fewer than 40), and the rounding of the linear sums
/// (~1e-13 relative per layer) many times over.
pub const RESULT_ABS_TOLERANCE: f64 = 1e-3;

/// Slack of the bounds of [`check_part`] relative to the magnitude of the
/// part's place values (the sum over its slots of each slot's largest
/// finite `|log P(x | y = c)|`). Log values of magnitude `M` are rounded
/// to `M * 2^-53` at each of the few dozen operations that carry them
/// (leaf scales, `s ln 2` at the output, `log S + log-derivative`, the sum
/// over the slots here): 1e-10 is above that by a factor of 10^4.
pub const RESULT_REL_TOLERANCE: f64 = 1e-10;

/// Largest spread (nats) of an unclamped part's place values (the sum over
/// its slots of each slot's largest minus its smallest place value) at
/// which [`check_part`] also bounds `log S` and the clamped values from
/// below. The engine (`toponet_spn`) holds every block's channels
/// relative to the block's largest, and drops a channel or a child only
/// below `2^-1022` (~708 nats) of it; every channel of a template SPN lies
/// between the products over its slots of the smallest and of the largest
/// leaf values (a sum's weights add up to 1), so within this spread
/// nothing is dropped and the computed values keep the true ones' lower
/// bounds.
pub const RESULT_EXACT_SPREAD: f64 = 600.0;

/// Checks one part's results against what every template SPN gives for
/// its place values `lv` (`[slot * C + c]`, `C = classes`) and clamps
/// (empty, or per slot a class or `u32::MAX`): its `log_value`, its
/// `log_clamped` values (empty, or laid out as `lv`) and its MPE value and
/// assignment, if any. `Err` names the bound broken (or the sizes that do
/// not fit).
///
/// A template SPN is complete and decomposable with normalised weights, and
/// its only leaves are the slots' soft-evidence leaves, whose channel `c`
/// is `P(x_s | y_s = c)` (0 for a class the slot is clamped away from). So
/// its value is a mixture over class assignments,
/// `S = sum_y P(y) prod_s P(x_s | y_s)` with `sum_y P(y) = 1`, whatever
/// the weights. Writing `hi_s` and `lo_s` for slot `s`'s largest and
/// smallest allowed place value:
///
/// - `log S <= sum_s hi_s`; and when no slot is clamped (a clamp leaves
///   out a share of the mixture that the values do not tell), every value
///   is finite and the spread `sum_s (hi_s - lo_s)` is at most
///   [`RESULT_EXACT_SPREAD`] (below: *within the spread*), also
///   `log S >= sum_s lo_s`, so finite even with weights of 0;
/// - `log S|_{y_s = k} <= lv[s][k] + sum_{t != s} hi_t` (`-inf` for a class
///   the slot is clamped away from or has probability 0 for), and since the
///   clamped values of one slot split `S`, their log-sum-exp is at most
///   `log S` (and, within the spread, at least);
/// - the MPE value is one product of weights (at most 1) and leaves, of
///   the assignment returned: at most `sum_s lv[s][a_s]`, and within the
///   spread at most `log S`.
///
/// The engine's arithmetic only rounds and, beyond the spread, drops
/// channels below `2^-1022` of their block's largest: the upper bounds
/// hold up to rounding always, the lower ones within the spread. Every
/// bound has a slack of [`RESULT_ABS_TOLERANCE`] plus
/// [`RESULT_REL_TOLERANCE`] times the place values' magnitude. `NaN` and
/// `+inf` are never a log-probability. A value of `-inf` for `log S`
/// beyond the spread is not refused: a template trained without smoothing
/// has weights of 0, and then a part whose evidence allows only class
/// combinations it never saw has probability 0.
pub fn check_part(
    lv: &[f64],
    clamps: &[u32],
    classes: usize,
    log_value: f64,
    log_clamped: &[f64],
    mpe: Option<(f64, &[u32])>,
) -> Result<(), String> {
    let c = classes.max(1);
    let n = lv.len() / c;
    let fits = lv.len() == n * c
        && (clamps.is_empty() || clamps.len() == n)
        && (log_clamped.is_empty() || log_clamped.len() == lv.len())
        && mpe.is_none_or(|(_, a)| a.len() == n);
    if !fits {
        return Err(format!(
            "{} place values, {} clamps, {} clamped values and {} MPE classes do not fit one part over {c} classes",
            lv.len(),
            clamps.len(),
            log_clamped.len(),
            mpe.map_or(0, |(_, a)| a.len())
        ));
    }
    let non_log = |x: f64| x.is_nan() || x == f64::INFINITY;
    if non_log(log_value)
        || log_clamped.iter().any(|&x| non_log(x))
        || mpe.is_some_and(|(m, _)| non_log(m))
    {
        return Err("a value is NaN or +inf, not the log of a probability".into());
    }
    let allowed = |s: usize, k: usize| {
        clamps
            .get(s)
            .is_none_or(|&y| y == u32::MAX || y as usize == k)
    };
    // The place value of class `k` in slot `s` as the SPN's leaf sees it.
    let leaf = |s: usize, k: usize| {
        if allowed(s, k) {
            lv[s * c + k]
        } else {
            f64::NEG_INFINITY
        }
    };
    let hi: Vec<f64> = (0..n)
        .map(|s| (0..c).map(|k| leaf(s, k)).fold(f64::NEG_INFINITY, f64::max))
        .collect();
    let lo: f64 = (0..n)
        .map(|s| {
            (0..c)
                .filter(|&k| allowed(s, k))
                .map(|k| lv[s * c + k])
                .fold(f64::INFINITY, f64::min)
        })
        .sum();
    let top: f64 = hi.iter().sum();
    let magnitude: f64 = (0..n)
        .map(|s| {
            lv[s * c..(s + 1) * c]
                .iter()
                .filter(|x| x.is_finite())
                .fold(0.0, |m: f64, x| m.max(x.abs()))
        })
        .sum();
    let tol = RESULT_ABS_TOLERANCE + RESULT_REL_TOLERANCE * magnitude;
    // A clamp leaves out the assignments of the slot's other classes, whose
    // share of the mixture the part's values do not tell: no lower bound.
    let unclamped = clamps.iter().all(|&y| y == u32::MAX);
    let exact = unclamped && lo.is_finite() && top - lo <= RESULT_EXACT_SPREAD;
    if log_value > top + tol {
        return Err(format!(
            "log S = {} is above {}, the sum over the slots of their largest place value",
            num(log_value),
            num(top)
        ));
    }
    if exact && log_value < lo - tol {
        return Err(format!(
            "log S = {} is below {}, the sum over the slots of their smallest place value",
            num(log_value),
            num(lo)
        ));
    }
    if !log_clamped.is_empty() {
        for (s, row) in log_clamped.chunks(c).enumerate() {
            // The other slots' largest values (not `top - hi[s]`: -inf - -inf).
            let rest: f64 = hi
                .iter()
                .enumerate()
                .filter(|&(t, _)| t != s)
                .map(|(_, h)| h)
                .sum();
            for (k, &x) in row.iter().enumerate() {
                let most = leaf(s, k) + rest;
                if x > most + tol {
                    return Err(format!(
                        "log S with slot {s} clamped to class {k} is {}, above {} (the class's place value and the other slots' largest)",
                        num(x),
                        num(most)
                    ));
                }
            }
            let total = log_sum_exp(row);
            if total > log_value + tol {
                return Err(format!(
                    "the clamped values of slot {s} add up to {}, more than log S = {}",
                    num(total),
                    num(log_value)
                ));
            }
            if exact && total < log_value - tol {
                return Err(format!(
                    "the clamped values of slot {s} add up to {}, less than log S = {}",
                    num(total),
                    num(log_value)
                ));
            }
        }
    }
    if let Some((m, assignment)) = mpe {
        let mut own = 0.0;
        for (s, &k) in assignment.iter().enumerate() {
            if k as usize >= c {
                return Err(format!("MPE class {k} of slot {s} is out of range"));
            }
            own += leaf(s, k as usize);
        }
        if m > own + tol {
            return Err(format!(
                "the MPE value {} is above {}, the place values of its own assignment",
                num(m),
                num(own)
            ));
        }
        if exact && m > log_value + tol {
            return Err(format!(
                "the MPE value {} is above log S = {}",
                num(m),
                num(log_value)
            ));
        }
    }
    Ok(())
}

/// `x` for a message: plain where that is short, else in exponent form.
fn num(x: f64) -> String {
    if x == 0.0 || !x.is_finite() || (1e-4..1e12).contains(&x.abs()) {
        x.to_string()
    } else {
        format!("{x:e}")
    }
}

/// `log sum exp(x)`, `-inf` for none or all `-inf`.
fn log_sum_exp(x: &[f64]) -> f64 {
    let m = x.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if m == f64::NEG_INFINITY {
        return m;
    }
    m + x.iter().map(|v| (v - m).exp()).sum::<f64>().ln()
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
