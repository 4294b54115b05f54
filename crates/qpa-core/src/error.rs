//! The one error type of `qpa-core`. Each variant carries what a user needs to fix the input: the key, the
//! value or the spec that was wrong.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum CoreError {
    /// A config key with a value that is missing, mistyped or out of range.
    #[error("{key}: {reason}")]
    Config { key: String, reason: String },
    /// A `--set` argument that could not be applied.
    #[error("--set {spec}: {reason}")]
    Override { spec: String, reason: String },
    /// The TOML text itself did not parse.
    #[error("TOML syntax: {0}")]
    Toml(String),
}

impl CoreError {
    pub fn invalid(key: &str, reason: impl Into<String>) -> Self {
        CoreError::Config { key: key.to_string(), reason: reason.into() }
    }
}

pub type Result<T> = std::result::Result<T, CoreError>;
