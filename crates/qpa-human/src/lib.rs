//! qpa-human: a person in the loop. While a run trains with `teacher.kind = "human"`, each feedback
//! session's queried pairs are published to a local web page that plays both segments side by side and
//! takes "left", "right" or "can't tell"; training waits until the session is answered.
//!
//! - [`store`]: the label log (JSON lines, flushed to disk before an answer is acknowledged), which is also
//!   the export format and what `teacher.kind = "replay"` plays back.
//! - [`hub`]: the state the trainer and the page share: open sessions, answers, progress.
//! - [`server`]: the HTTP side (the page, its JSON API, rendered media), bound to 127.0.0.1 unless told
//!   otherwise; every request carries the random token of the page's printed address.
//!
//! This crate knows nothing about tasks or learners: the caller turns segments into [`hub::Clip`]s.

pub mod client;
pub mod hub;
pub mod server;
pub mod store;

use std::path::{Path, PathBuf};

use thiserror::Error;

pub use hub::{Clip, Hub, Pair, SessionRequest};
pub use server::PageServer;
pub use store::{Choice, LabelStore, Record};

#[derive(Debug, Error)]
pub enum HumanError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path} line {line}: not a label record ({reason})")]
    BadLabels { path: PathBuf, line: usize, reason: String },
    #[error("{0} is open for reading only")]
    ReadOnly(PathBuf),
    #[error("{path} holds no label for pair {query} of run {run} session {session} (digest {pair}): it was labelled on other segments")]
    NotInLog { path: PathBuf, run: String, session: u64, query: usize, pair: String },
    #[error("cannot listen on {addr}: {reason}")]
    Bind { addr: String, reason: String },
}

impl HumanError {
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        HumanError::Io { path: path.to_path_buf(), source }
    }
}

pub type Result<T> = std::result::Result<T, HumanError>;
