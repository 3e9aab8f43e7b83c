//! Evidence for a batch: hard values (or missing) and soft log-weights per variable.

use crate::Error;
use crate::network::{Network, VarId};

/// The value that marks a variable as unobserved (marginalised).
pub const MISSING: u32 = u32::MAX;

/// Evidence for `len` samples over the variables of one network.
///
/// Stored variable-major (`[var][sample]`) so that a leaf reads one
/// contiguous run per batch chunk. Soft log-weights default to 0 (weight 1)
/// and hard values to [`MISSING`].
#[derive(Clone, Debug, PartialEq)]
pub struct Evidence {
    len: usize,
    arity: Vec<u32>,
    soft_offset: Vec<usize>,
    values: Vec<u32>,
    soft: Vec<f64>,
}

impl Evidence {
    /// Empty evidence (everything missing) for `len` samples of `net`.
    pub fn new(net: &Network, len: usize) -> Self {
        let arity: Vec<u32> = net.vars.iter().map(|v| v.arity).collect();
        Evidence {
            len,
            values: vec![MISSING; arity.len() * len],
            soft: vec![0.0; net.total_soft * len],
            soft_offset: net.soft_offset.clone(),
            arity,
        }
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether there is no sample.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Number of variables.
    pub fn num_vars(&self) -> usize {
        self.arity.len()
    }

    fn check(&self, sample: usize, var: VarId) -> Result<usize, Error> {
        let v = var.0 as usize;
        if v >= self.arity.len() {
            return Err(Error::Evidence(format!("no variable {v}")));
        }
        if sample >= self.len {
            return Err(Error::Evidence(format!(
                "no sample {sample} in a batch of {}",
                self.len
            )));
        }
        Ok(v)
    }

    /// Observes `var = value` in `sample`; `MISSING` unobserves it.
    pub fn set(&mut self, sample: usize, var: VarId, value: u32) -> Result<(), Error> {
        let v = self.check(sample, var)?;
        if value != MISSING && value >= self.arity[v] {
            return Err(Error::Evidence(format!(
                "value {value} out of range for variable {v} of arity {}",
                self.arity[v]
            )));
        }
        self.values[v * self.len + sample] = value;
        Ok(())
    }

    /// The hard value of `var` in `sample` (`MISSING` if unobserved).
    pub fn get(&self, sample: usize, var: VarId) -> u32 {
        self.values[var.0 as usize * self.len + sample]
    }

    /// Sets the soft log-weights of `var` in `sample`. Each must be finite or
    /// `-inf` (weight 0); NaN and `+inf` are errors.
    pub fn set_soft(
        &mut self,
        sample: usize,
        var: VarId,
        log_weights: &[f64],
    ) -> Result<(), Error> {
        let v = self.check(sample, var)?;
        let off = self.soft_offset[v];
        if off == usize::MAX {
            return Err(Error::Evidence(format!(
                "variable {v} takes no soft evidence"
            )));
        }
        let a = self.arity[v] as usize;
        if log_weights.len() != a {
            return Err(Error::Evidence(format!(
                "variable {v} has {a} values, got {} log-weights",
                log_weights.len()
            )));
        }
        if let Some(w) = log_weights
            .iter()
            .find(|w| w.is_nan() || **w == f64::INFINITY)
        {
            return Err(Error::Evidence(format!(
                "log-weight {w} of variable {v} is not finite or -inf"
            )));
        }
        for (k, &w) in log_weights.iter().enumerate() {
            self.soft[(off + k) * self.len + sample] = w;
        }
        Ok(())
    }

    /// Values of one variable over the samples `[start, end)`.
    pub(crate) fn values_of(&self, var: u32, start: usize, end: usize) -> &[u32] {
        let o = var as usize * self.len;
        &self.values[o + start..o + end]
    }

    /// Soft log-weights of value `k` of variable `var` over `[start, end)`.
    pub(crate) fn soft_of(&self, var: u32, k: usize, start: usize, end: usize) -> &[f64] {
        let o = (self.soft_offset[var as usize] + k) * self.len;
        &self.soft[o + start..o + end]
    }

    /// Whether this evidence was made for a network with these variables.
    pub(crate) fn matches(&self, net: &Network) -> bool {
        self.arity.len() == net.vars.len()
            && self.arity.iter().zip(&net.vars).all(|(a, v)| *a == v.arity)
            && self.soft_offset == net.soft_offset
    }

    /// Copies sample `from` of `other` into sample `to` of `self`.
    pub fn copy_sample(&mut self, to: usize, other: &Evidence, from: usize) -> Result<(), Error> {
        if other.arity != self.arity || to >= self.len || from >= other.len {
            return Err(Error::Evidence(
                "samples of evidence for different networks".into(),
            ));
        }
        for v in 0..self.arity.len() {
            self.values[v * self.len + to] = other.values[v * other.len + from];
        }
        let n_soft = self.soft.len() / self.len.max(1);
        for k in 0..n_soft {
            self.soft[k * self.len + to] = other.soft[k * other.len + from];
        }
        Ok(())
    }
}
