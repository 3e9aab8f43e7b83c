//! Evidence for a batch: hard values (or missing) and soft log-weights per variable.

use std::f64::consts::LN_2;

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
    /// Soft-evidence leaf activations made ahead by [`SoftLeaf`], laid out
    /// like `soft` (empty until the first [`Evidence::set_soft_leaf`]).
    leaf_val: Vec<f64>,
    /// Their exponents, `[var * len + sample]`.
    leaf_scale: Vec<f64>,
    /// Whether `(var, sample)` holds a [`SoftLeaf`]'s activations.
    leaf_set: Vec<bool>,
}

/// The activations of a soft-evidence leaf for one sample, made once and
/// set into any number of samples ([`Evidence::set_soft_leaf`]), so a
/// variable that sees the same evidence in many samples (a map node in
/// every part it belongs to) costs its `exp`s once: channel `k` is
/// `2^scale * values[k]`, exactly as the upward pass would compute it.
#[derive(Clone, Debug, PartialEq)]
pub struct SoftLeaf {
    log_weights: Vec<f64>,
    hard: u32,
    scale: f64,
    values: Vec<f64>,
}

impl SoftLeaf {
    /// The leaf of log-weights `log_weights` (each finite or `-inf`) and
    /// hard value `hard` (or [`MISSING`]): `scale = floor(max_allowed / ln 2)`
    /// and `values[k] = exp(w_k - scale ln 2)` for allowed `k`, else 0.
    pub fn new(log_weights: &[f64], hard: u32) -> Result<Self, Error> {
        if let Some(w) = log_weights
            .iter()
            .find(|w| w.is_nan() || **w == f64::INFINITY)
        {
            return Err(Error::Evidence(format!(
                "log-weight {w} is not finite or -inf"
            )));
        }
        if hard != MISSING && hard as usize >= log_weights.len() {
            return Err(Error::Evidence(format!(
                "value {hard} out of range for {} log-weights",
                log_weights.len()
            )));
        }
        // The operations of the upward pass's soft leaf, sample by sample.
        let allowed = |k: usize| hard == MISSING || hard as usize == k;
        let mut s = f64::NEG_INFINITY;
        for (k, &lv) in log_weights.iter().enumerate() {
            s = if allowed(k) && lv > s { lv } else { s };
        }
        if s > f64::NEG_INFINITY {
            s = (s / LN_2).floor();
        }
        let values = log_weights
            .iter()
            .enumerate()
            .map(|(k, &lv)| {
                let e = f64::exp(lv - s * LN_2);
                if allowed(k) && s > f64::NEG_INFINITY {
                    e
                } else {
                    0.0
                }
            })
            .collect();
        Ok(SoftLeaf {
            log_weights: log_weights.to_vec(),
            hard,
            scale: s,
            values,
        })
    }

    /// The log-weights it was made from.
    pub fn log_weights(&self) -> &[f64] {
        &self.log_weights
    }

    /// The hard value it was made with ([`MISSING`] if none).
    pub fn hard(&self) -> u32 {
        self.hard
    }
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
            leaf_val: Vec::new(),
            leaf_scale: Vec::new(),
            leaf_set: Vec::new(),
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
        self.unset_leaf(v, sample);
        Ok(())
    }

    /// Forgets the [`SoftLeaf`] of `(v, sample)`, if any.
    fn unset_leaf(&mut self, v: usize, sample: usize) {
        if let Some(x) = self.leaf_set.get_mut(v * self.len + sample) {
            *x = false;
        }
    }

    /// Observes `leaf`'s hard value and soft log-weights for `var` in
    /// `sample`, with its activations made ahead: the same as
    /// [`Evidence::set_soft`] and [`Evidence::set`], without the `exp`s.
    pub fn set_soft_leaf(
        &mut self,
        sample: usize,
        var: VarId,
        leaf: &SoftLeaf,
    ) -> Result<(), Error> {
        let v = self.check(sample, var)?;
        let off = self.soft_offset[v];
        let a = self.arity[v] as usize;
        if off == usize::MAX || leaf.values.len() != a {
            return Err(Error::Evidence(format!(
                "variable {v} takes no soft leaf of {} values",
                leaf.values.len()
            )));
        }
        if self.leaf_set.is_empty() {
            self.leaf_val = vec![0.0; self.soft.len()];
            self.leaf_scale = vec![0.0; self.arity.len() * self.len];
            self.leaf_set = vec![false; self.arity.len() * self.len];
        }
        let len = self.len;
        for (k, (&w, &x)) in leaf.log_weights.iter().zip(&leaf.values).enumerate() {
            self.soft[(off + k) * len + sample] = w;
            self.leaf_val[(off + k) * len + sample] = x;
        }
        self.values[v * len + sample] = leaf.hard;
        self.leaf_scale[v * len + sample] = leaf.scale;
        self.leaf_set[v * len + sample] = true;
        Ok(())
    }

    /// The activations and exponents of `var`'s soft leaf over
    /// `[start, end)` (as `(values of k, scales)`), if every sample there
    /// holds a [`SoftLeaf`].
    pub(crate) fn soft_leaf_of<'a>(
        &'a self,
        var: u32,
        start: usize,
        end: usize,
    ) -> Option<(impl Fn(usize) -> &'a [f64] + 'a, &'a [f64])> {
        let v = var as usize;
        let o = v * self.len;
        let set = self.leaf_set.get(o + start..o + end)?;
        if !set.iter().all(|&x| x) {
            return None;
        }
        let off = self.soft_offset[v];
        let len = self.len;
        Some((
            move |k: usize| &self.leaf_val[(off + k) * len + start..(off + k) * len + end],
            &self.leaf_scale[o + start..o + end],
        ))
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
        self.unset_leaf(v, sample);
        Ok(())
    }

    /// Values of one variable over the samples `[start, end)`.
    pub(crate) fn values_of(&self, var: u32, start: usize, end: usize) -> &[u32] {
        let o = var as usize * self.len;
        &self.values[o + start..o + end]
    }

    /// Every variable's values over the samples `[start, start + n)`,
    /// variable-major (`[var * n + i]`): the assignment an MPE traceback
    /// starts from and completes.
    pub(crate) fn values_block(&self, start: usize, n: usize) -> Vec<u32> {
        (0..self.num_vars())
            .flat_map(|v| self.values_of(v as u32, start, start + n).iter().copied())
            .collect()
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
        // Leaves made ahead are not copied: the upward pass makes them.
        for v in 0..self.arity.len() {
            self.unset_leaf(v, to);
        }
        Ok(())
    }
}
