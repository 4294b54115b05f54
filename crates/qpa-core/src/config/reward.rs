//! `[reward]`: the learned reward model and its training schedule (`qpa-learn`'s `reward`).

use serde::{Deserialize, Serialize};

/// When reward training stops.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RewardSchedule {
    /// PEBBLE: up to `reward.update` passes over the preference buffer, stopping after a pass whose
    /// accuracy exceeds `reward.early_stop_accuracy`.
    Epochs,
    /// QPA/SURF: ceil(`reward.update` × labelled / `reward.batch_size`) minibatches, stopping early once
    /// the accuracy exceeds `reward.early_stop_accuracy`.
    Iterations,
    /// Exactly `reward.update` minibatches every feedback session, whatever the accuracy
    /// (`reward.early_stop_accuracy` is not read). Neither reference has it: with few labels the other two
    /// stop an untrained model after a minibatch or two, since it already orders a handful of pairs.
    Minibatches,
}

/// `[reward]`: the learned reward r̂(s, a) (seed Eq. 2–3): an MLP with tanh output, Bradley–Terry loss.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewardConfig {
    /// Ensemble members (PEBBLE/SURF 3, QPA 1). Default: 3.
    pub ensemble: usize,
    /// Hidden width. Default: 256.
    pub hidden_dim: usize,
    /// Hidden layers (LeakyReLU). Default: 3.
    pub hidden_layers: usize,
    /// Adam learning rate. Default: 3e-4.
    pub lr: f64,
    /// Pairs per minibatch. Default: 128.
    pub batch_size: usize,
    /// Passes (epochs schedule), passes-worth of minibatches (iterations schedule) or minibatches
    /// (minibatches schedule) a feedback session. Default: 200.
    pub update: u64,
    /// `epochs`, `iterations` or `minibatches` ([`RewardSchedule`]). Default: `epochs`.
    pub schedule: RewardSchedule,
    /// Stop training once the training accuracy exceeds this. Default: 0.97.
    pub early_stop_accuracy: f64,
    /// QPA's augmentation: snippet pairs cut from each labelled pair (τ); 0 disables. Default: 0.
    pub snippets: usize,
    /// Shortest snippet. Default: 35.
    pub snippet_min: usize,
    /// Longest snippet. Default: 45.
    pub snippet_max: usize,
    /// Diagnostic, off at 0: after every feedback session, draw this many fresh segment pairs
    /// (`query.segment_len` steps) from the run's last `qpa.policy_aligned_episodes` episodes and as many
    /// from its whole replay buffer, and write to `reward_diag.csv` how often r̂ orders them as their true
    /// returns do. Its own random stream: training is the same with it on. Default: 0.
    pub diagnostic_pairs: usize,
}

impl Default for RewardConfig {
    fn default() -> Self {
        RewardConfig {
            ensemble: 3,
            hidden_dim: 256,
            hidden_layers: 3,
            lr: 3e-4,
            batch_size: 128,
            update: 200,
            schedule: RewardSchedule::Epochs,
            early_stop_accuracy: 0.97,
            snippets: 0,
            snippet_min: 35,
            snippet_max: 45,
            diagnostic_pairs: 0,
        }
    }
}
