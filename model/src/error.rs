//! The error type of the TopoNet model (templates, decompositions,
//! instantiation, baselines). The place model has its own.

/// Why a model operation failed. Bad input is an error value, never a panic.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ModelError {
    /// Arguments that do not fit each other (sizes, indices, classes).
    #[error("mismatch: {0}")]
    Mismatch(String),
    /// A decomposition that does not fit its graph.
    #[error("invalid decomposition: {0}")]
    Decomposition(String),
    /// A template model file or byte string that cannot be read back.
    #[error("corrupt template model: {0}")]
    Corrupt(String),
    /// An error of the SPN engine.
    #[error("spn: {0}")]
    Spn(toponet_spn::Error),
    /// An I/O error while saving or loading.
    #[error("i/o: {0}")]
    Io(std::io::Error),
}

// By hand rather than `#[from]`, which would also make the wrapped error a
// `source()`: the message already prints it.
impl From<toponet_spn::Error> for ModelError {
    fn from(e: toponet_spn::Error) -> Self {
        ModelError::Spn(e)
    }
}

impl From<std::io::Error> for ModelError {
    fn from(e: std::io::Error) -> Self {
        ModelError::Io(e)
    }
}
