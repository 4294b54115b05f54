//! `[qpa]`: what QPA adds to PEBBLE (`qpa-train`'s `qpa`).

use serde::{Deserialize, Serialize};

/// `[qpa]`: the parts QPA adds (seed Table "Additional hyperparameters of QPA"; the code is
/// `crates/qpa-train/src/qpa.rs`). Each part has one switch and is off by default, whatever `run.method`
/// says: policy-aligned queries are `query.method = "policy_aligned"`, hybrid experience replay is
/// `qpa.hybrid_ratio > 0`, snippet augmentation is `reward.snippets > 0`. The QPA presets
/// (`configs/*_qpa.toml`) turn all three on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct QpaConfig {
    /// N: the policy-aligned buffer holds the last N episodes (policy-aligned queries, hybrid replay, and
    /// the recent pairs of `reward.diagnostic_pairs`). Default: 10.
    pub policy_aligned_episodes: usize,
    /// ω: hybrid experience replay, the fraction of each SAC minibatch drawn from the last N episodes'
    /// transitions while the run has feedback left to ask for (the SAC-family methods that learn from
    /// preferences); 0 is off, every minibatch uniform over the replay buffer. Default: 0 (the QPA presets:
    /// 0.5).
    pub hybrid_ratio: f64,
    /// Fraction of each policy-aligned session's queries drawn from the whole query buffer instead.
    /// Default: 0.
    pub explore_fraction: f64,
}

impl Default for QpaConfig {
    fn default() -> Self {
        QpaConfig { policy_aligned_episodes: 10, hybrid_ratio: 0.0, explore_fraction: 0.0 }
    }
}
