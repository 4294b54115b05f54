//! The one error type of `qpa-learn`.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum LearnError {
    /// The requested device cannot be used.
    #[error("device: {0}")]
    Device(String),
    /// A loss or parameter became non-finite in one run.
    #[error("run {run}: non-finite {quantity} at update {update}")]
    NonFinite { run: usize, quantity: String, update: u64 },
    /// A checkpoint does not fit the learner it is loaded into.
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    /// A saved network's tensor is missing or does not fit the network it is loaded into.
    #[error("tensor `{name}`: {why}")]
    Saved { name: String, why: String },
}

pub type Result<T> = std::result::Result<T, LearnError>;
