//! The one error type of `qpa-core`. Each variant carries what a user needs to fix the input: the key, the
//! value or the spec that was wrong.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum CoreError {
    /// A config key with a value that is missing, mistyped or out of range.
    #[error("{}: {}", clip_names(key), clip_names(reason))]
    Config { key: String, reason: String },
    /// A `--set` argument that could not be applied.
    #[error("--set {}: {}", clip_names(spec), clip_names(reason))]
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

/// The longest name (a key, a value) an error message quotes whole; a longer one is cut, with its length.
const QUOTED_MAX: usize = 80;

/// `s` with every run of name characters (letters, digits, `_`, `-`) longer than [`QUOTED_MAX`] cut to its
/// start and its length: a 10,000-character key would otherwise fill the message, twice (the key path and
/// serde's "unknown field").
fn clip_names(s: &str) -> String {
    let mut out = String::with_capacity(s.len().min(1024));
    let mut word = String::new();
    let flush = |word: &mut String, out: &mut String| {
        let n = word.chars().count();
        if n > QUOTED_MAX {
            out.extend(word.chars().take(24));
            out.push_str(&format!("... ({n} characters)"));
        } else {
            out.push_str(word);
        }
        word.clear();
    };
    for c in s.chars() {
        if c.is_alphanumeric() || c == '_' || c == '-' {
            word.push(c);
        } else {
            flush(&mut word, &mut out);
            out.push(c);
        }
    }
    flush(&mut word, &mut out);
    out
}
