//! # toponet-spn
//!
//! A sum-product network engine built for TopoNet: log-space, batched,
//! layered evaluation of networks whose nodes are *blocks* of channels, with
//! exact inference (likelihoods, all marginals in one backward pass, MPE) and
//! seeded learning (soft and hard EM, Adam; generative and discriminative).
//! It knows nothing of robots, Zenoh or tokio.
//!
//! # Layout
//!
//! - [`network`]: variables, blocks, the builder and the validity check.
//! - [`evidence`]: a batch of hard values and soft log-weights.
//! - `eval`: the kernels (upward pass in sum or max mode, downward pass,
//!   MPE back-tracking) over one chunk of a batch.
//! - [`infer`]: the batched public inference API on [`Network`].
//! - [`generate`]: structure generators (dense random SPNs, RAT-SPNs).
//! - [`learn`]: soft EM, hard EM and Adam, generative and discriminative.
//! - [`io`]: saving and loading a network to a checked binary file.
//! - [`logspace`]: log-sum-exp and friends, with documented edge cases.
//!
//! # Example
//!
//! ```
//! use toponet_spn::{NetworkBuilder, Evidence};
//! let mut b = NetworkBuilder::new();
//! let (x, y) = (b.variable(2), b.variable(2));
//! let (lx, ly) = (b.indicator(x).unwrap(), b.indicator(y).unwrap());
//! let p = b.product(&[lx, ly]).unwrap();
//! let root = b.sum(&[p], 1).unwrap();
//! b.output(root, 0).unwrap();
//! let net = b.build().unwrap();
//! let mut ev = Evidence::new(&net, 1);
//! ev.set(0, x, 1).unwrap();
//! let ll = net.log_values(&ev).unwrap();
//! assert!((ll.get(0, 0) - 0.5f64.ln()).abs() < 1e-12);
//! ```

#![deny(missing_docs)]

mod eval;
pub mod evidence;
pub mod generate;
pub mod infer;
pub mod io;
pub mod learn;
pub mod logspace;
pub mod network;
mod pool;

pub use evidence::{Evidence, MISSING, SoftLeaf};
pub use infer::{LeafDerivatives, LogValues, Mpe};
pub use network::{Block, BlockId, BlockKind, Network, NetworkBuilder, Output, VarId, Variable};

/// Errors of the engine. Bad input is an error value, never a panic.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// A block breaks a structural rule; `block` is its index.
    #[error("invalid network at block {block} '{name}': {reason}")]
    Invalid {
        /// Index of the offending block.
        block: usize,
        /// Its label, if it was given one.
        name: String,
        /// What is wrong.
        reason: String,
    },
    /// Parameters that are not normalised, finite and non-negative.
    #[error("invalid parameters: {0}")]
    InvalidParams(String),
    /// Evidence that does not fit the network.
    #[error("invalid evidence: {0}")]
    Evidence(String),
    /// Arguments that do not fit each other (sizes, indices).
    #[error("mismatch: {0}")]
    Mismatch(String),
    /// A network file that cannot be read back.
    #[error("corrupt network file: {0}")]
    Corrupt(String),
    /// An I/O error while saving or loading (in the message, not a
    /// `source()`, so a chain printer does not say it twice).
    #[error("i/o: {0}")]
    Io(std::io::Error),
}

impl From<std::io::Error> for Error {
    fn from(e: std::io::Error) -> Self {
        Error::Io(e)
    }
}
