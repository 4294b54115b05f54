//! `[pebble]`: PEBBLE's unsupervised pretraining and critic reset (the SAC loop of `qpa-train`).

use serde::{Deserialize, Serialize};

/// `[pebble]`: unsupervised pretraining and the critic reset after it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PebbleConfig {
    /// Steps after the seed steps trained on the kNN state-entropy reward; the first query follows.
    /// Default: 9000.
    pub unsup_steps: u64,
    /// k of the kNN entropy estimate. Default: 5.
    pub knn_k: usize,
    /// Extra SAC updates right after the critic reset (B-Pref's `reset_update`). Default: 100.
    pub reset_update: u64,
}

impl Default for PebbleConfig {
    fn default() -> Self {
        PebbleConfig { unsup_steps: 9000, knn_k: 5, reset_update: 100 }
    }
}
