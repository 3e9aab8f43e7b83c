//! Batched inference: log-likelihoods, derivatives and marginals, MPE, conditionals.
//!
//! Every entry point splits the batch into chunks and runs the chunks on
//! rayon's pool; results are identical whatever the chunking, because each
//! sample is computed independently.

use rayon::prelude::*;

use crate::Error;
use crate::eval::{self, Mode};
use crate::evidence::{Evidence, MISSING};
use crate::network::{Network, VarId};

/// Samples per chunk: large enough that the batch loops vectorise, small
/// enough that one chunk's activations stay modest.
pub const DEFAULT_CHUNK: usize = 64;

/// Log values of every output for every sample.
#[derive(Clone, Debug, PartialEq)]
pub struct LogValues {
    /// Number of samples.
    pub len: usize,
    /// `[output * len + sample]`
    pub values: Vec<f64>,
}

impl LogValues {
    /// Log value of output `o` for `sample`.
    pub fn get(&self, o: usize, sample: usize) -> f64 {
        self.values[o * self.len + sample]
    }

    /// The log values of output `o` over the batch.
    pub fn output(&self, o: usize) -> &[f64] {
        &self.values[o * self.len..(o + 1) * self.len]
    }
}

/// Leaf derivatives for every variable: `log dF/d lambda_{v,k}` where
/// `lambda_{v,k}` is the indicator of `v = k` (for soft-evidence variables,
/// the indicator multiplying `exp(w_k)`, so the value is `log` of the network
/// with `v` clamped to `k`, relative to `F`'s seed).
#[derive(Clone, Debug, PartialEq)]
pub struct LeafDerivatives {
    /// Number of samples.
    pub len: usize,
    /// Per variable, `[value * len + sample]`.
    pub log_derivs: Vec<Vec<f64>>,
}

impl LeafDerivatives {
    /// `log dF/d lambda_{var,value}` of `sample`.
    pub fn get(&self, var: VarId, value: u32, sample: usize) -> f64 {
        self.log_derivs[var.0 as usize][value as usize * self.len + sample]
    }
}

/// The MPE of one output: max-product value and the maximising assignment.
#[derive(Clone, Debug, PartialEq)]
pub struct Mpe {
    /// Number of samples.
    pub len: usize,
    /// Log max-product value per sample.
    pub log_value: Vec<f64>,
    /// `[var * len + sample]`: observed values are kept, unobserved ones are
    /// set to their maximising value (`MISSING` if outside the output's scope).
    pub assignment: Vec<u32>,
}

impl Mpe {
    /// The MPE value of `var` for `sample`.
    pub fn value(&self, var: VarId, sample: usize) -> u32 {
        self.assignment[var.0 as usize * self.len + sample]
    }
}

/// One chunk of [`Network::derivatives_with`]: start, length, output log
/// values and per-variable leaf derivatives.
type DerivativeChunk = (usize, usize, Vec<f64>, Vec<Vec<f64>>);

/// Largest chunk of the upward-only pass, which keeps just the live
/// activations and so can afford long rows (less per-block overhead).
const MAX_UPWARD_CHUNK: usize = 256;

/// The chunk size for `len` samples: long chunks amortise the per-block
/// overhead, but each thread should get a few chunks so that work stealing
/// can balance a loaded machine. Results never depend on it.
pub(crate) fn auto_chunk(len: usize, max: usize) -> usize {
    let threads = rayon::current_num_threads().max(1);
    len.div_ceil(4 * threads).next_multiple_of(8).clamp(32, max)
}

fn chunks(len: usize, chunk: usize) -> Vec<(usize, usize)> {
    let chunk = chunk.max(1);
    (0..len.div_ceil(chunk))
        .map(|c| (c * chunk, chunk.min(len - c * chunk)))
        .collect()
}

impl Network {
    fn check_evidence(&self, ev: &Evidence) -> Result<(), Error> {
        if ev.matches(self) {
            Ok(())
        } else {
            Err(Error::Mismatch(
                "evidence was made for a different network".into(),
            ))
        }
    }

    /// Log value of every output for every sample (sum mode).
    pub fn log_values(&self, ev: &Evidence) -> Result<LogValues, Error> {
        self.upward(ev, Mode::Sum, auto_chunk(ev.len(), MAX_UPWARD_CHUNK))
    }

    /// Log max-product value of every output for every sample.
    pub fn log_max_values(&self, ev: &Evidence) -> Result<LogValues, Error> {
        self.upward(ev, Mode::Max, auto_chunk(ev.len(), MAX_UPWARD_CHUNK))
    }

    /// Like [`Network::log_values`] with an explicit chunk size.
    pub fn log_values_chunked(&self, ev: &Evidence, chunk: usize) -> Result<LogValues, Error> {
        self.upward(ev, Mode::Sum, chunk)
    }

    fn upward(&self, ev: &Evidence, mode: Mode, chunk: usize) -> Result<LogValues, Error> {
        self.check_evidence(ev)?;
        let len = ev.len();
        // Only the outputs are wanted: keep just the live activations.
        let layout = eval::LiveLayout::new(self);
        let no = self.outputs.len();
        let parts: Vec<(usize, Vec<f64>)> = chunks(len, chunk)
            .into_par_iter()
            .map(|(start, n)| {
                let mut v = vec![0.0; no * n];
                eval::forward_outputs(self, ev, &layout, start, n, mode, &mut v);
                (start, v)
            })
            .collect();
        let mut values = vec![0.0; no * len];
        for (start, v) in parts {
            let n = v.len() / no.max(1);
            for o in 0..no {
                values[o * len + start..o * len + start + n]
                    .copy_from_slice(&v[o * n..(o + 1) * n]);
            }
        }
        Ok(LogValues { len, values })
    }

    /// One upward and one downward pass: the log values, and for every
    /// variable and value `log d log R_o / d lambda_{v,k}`.
    ///
    /// For a variable that is unobserved, `exp` of this is the marginal
    /// `P(v = k | evidence)` of output `o`; for an observed one it is
    /// `P(v = k, other evidence) / P(evidence)`.
    pub fn leaf_derivatives(
        &self,
        ev: &Evidence,
        o: usize,
    ) -> Result<(LogValues, LeafDerivatives), Error> {
        if o >= self.outputs.len() {
            return Err(Error::Mismatch(format!("no output {o}")));
        }
        self.derivatives_with(ev, &|oo, _| if oo == o { 1.0 } else { 0.0 })
    }

    /// Like [`Network::leaf_derivatives`] for arbitrary per-sample seeds
    /// `seed(output, sample) = dF / d log R_output`.
    pub fn derivatives_with(
        &self,
        ev: &Evidence,
        seed: &(dyn Fn(usize, usize) -> f64 + Sync),
    ) -> Result<(LogValues, LeafDerivatives), Error> {
        self.check_evidence(ev)?;
        let len = ev.len();
        let no = self.outputs.len();
        let layout = eval::LiveLayout::stored(self, true);
        let parts: Vec<DerivativeChunk> = chunks(len, DEFAULT_CHUNK)
            .into_par_iter()
            .map(|(start, n)| {
                let pass = eval::forward(self, ev, &layout, start, n, Mode::Sum);
                let mut v = Vec::with_capacity(no * n);
                for out in &self.outputs {
                    for i in 0..n {
                        v.push(pass.log_value(out.block.index(), out.channel as usize, i));
                    }
                }
                let bw = eval::backward(self, ev, &pass, &|oo, i| seed(oo, start + i), None, true);
                (start, n, v, bw.leaf)
            })
            .collect();
        let mut values = vec![0.0; no * len];
        let mut leaf: Vec<Vec<f64>> = self
            .vars
            .iter()
            .map(|v| vec![0.0; v.arity as usize * len])
            .collect();
        for (start, n, v, l) in parts {
            for o in 0..no {
                values[o * len + start..o * len + start + n]
                    .copy_from_slice(&v[o * n..(o + 1) * n]);
            }
            for (vi, var) in self.vars.iter().enumerate() {
                for k in 0..var.arity as usize {
                    leaf[vi][k * len + start..k * len + start + n]
                        .copy_from_slice(&l[vi][k * n..(k + 1) * n]);
                }
            }
        }
        Ok((
            LogValues { len, values },
            LeafDerivatives {
                len,
                log_derivs: leaf,
            },
        ))
    }

    /// Marginals `P(v = k | evidence on every other variable)` of output `o`,
    /// `[var][value * len + sample]`, each normalised over `k`. For an
    /// unobserved variable this is its posterior given the evidence.
    pub fn marginals(&self, ev: &Evidence, o: usize) -> Result<Vec<Vec<f64>>, Error> {
        let (_, d) = self.leaf_derivatives(ev, o)?;
        let len = ev.len();
        let mut out = Vec::with_capacity(self.vars.len());
        for (vi, var) in self.vars.iter().enumerate() {
            let a = var.arity as usize;
            let mut m = vec![0.0; a * len];
            for i in 0..len {
                let mx = (0..a)
                    .map(|k| d.log_derivs[vi][k * len + i])
                    .fold(f64::NEG_INFINITY, f64::max);
                if mx == f64::NEG_INFINITY || mx.is_nan() {
                    continue;
                }
                let z: f64 = (0..a)
                    .map(|k| (d.log_derivs[vi][k * len + i] - mx).exp())
                    .sum();
                for k in 0..a {
                    m[k * len + i] = (d.log_derivs[vi][k * len + i] - mx).exp() / z;
                }
            }
            out.push(m);
        }
        Ok(out)
    }

    /// The MPE of output `o`: max-product value and its argmax assignment by
    /// back-tracking.
    pub fn mpe(&self, ev: &Evidence, o: usize) -> Result<Mpe, Error> {
        self.check_evidence(ev)?;
        if o >= self.outputs.len() {
            return Err(Error::Mismatch(format!("no output {o}")));
        }
        let len = ev.len();
        let nv = self.vars.len();
        let out = self.outputs[o];
        let layout = eval::LiveLayout::stored(self, true);
        let parts: Vec<(usize, usize, Vec<f64>, Vec<u32>)> = chunks(len, DEFAULT_CHUNK)
            .into_par_iter()
            .map(|(start, n)| {
                let pass = eval::forward(self, ev, &layout, start, n, Mode::Max);
                let vals: Vec<f64> = (0..n)
                    .map(|i| pass.log_value(out.block.index(), out.channel as usize, i))
                    .collect();
                let mut assign = ev.values_block(start, n);
                eval::traceback(self, ev, &pass, o, &mut assign, &mut |_| {});
                (start, n, vals, assign)
            })
            .collect();
        let mut log_value = vec![0.0; len];
        let mut assignment = vec![MISSING; nv * len];
        for (start, n, vals, a) in parts {
            log_value[start..start + n].copy_from_slice(&vals);
            for v in 0..nv {
                assignment[v * len + start..v * len + start + n]
                    .copy_from_slice(&a[v * n..(v + 1) * n]);
            }
        }
        Ok(Mpe {
            len,
            log_value,
            assignment,
        })
    }

    /// `log P(query | evidence)` of output `o` per sample, where `joint` holds
    /// the query and the evidence observed together and `evidence` the
    /// evidence alone: two upward passes.
    pub fn conditional(
        &self,
        joint: &Evidence,
        evidence: &Evidence,
        o: usize,
    ) -> Result<Vec<f64>, Error> {
        if joint.len() != evidence.len() {
            return Err(Error::Mismatch(
                "query and evidence batches differ in length".into(),
            ));
        }
        let a = self.log_values(joint)?;
        let b = self.log_values(evidence)?;
        Ok(a.output(o)
            .iter()
            .zip(b.output(o))
            .map(|(x, y)| x - y)
            .collect())
    }
}
