//! `[query]`: when, how many and which segment pairs are asked (the feedback sessions of `qpa-train`,
//! the scoring of `qpa_core::query`).

use serde::{Deserialize, Serialize};

/// How the queries of a session are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QueryMethod {
    /// Uniform pairs from the whole query buffer.
    Uniform,
    /// Largest ensemble std of P[σ1 ≻ σ0] among `large_batch` × per_session uniform candidates.
    Disagreement,
    /// Largest mean entropy of P[σ1 ≻ σ0] among the candidates.
    Entropy,
    /// Greedy k-center over the candidates' (obs, act), away from what is already labelled.
    Kcenter,
    /// k-center among the more disagreed half of the candidates.
    KcenterDisagreement,
    /// k-center among the higher-entropy half of the candidates.
    KcenterEntropy,
    /// QPA: uniform pairs from the last `qpa.policy_aligned_episodes` episodes (plus `qpa.explore_fraction`
    /// of the session from the whole query buffer).
    PolicyAligned,
}

impl QueryMethod {
    pub fn uses_ensemble_scores(self) -> bool {
        matches!(self, QueryMethod::Disagreement | QueryMethod::Entropy | QueryMethod::KcenterDisagreement | QueryMethod::KcenterEntropy)
    }
}

/// `[query]`: when, how many and which segment pairs the teacher labels. Defaults: PEBBLE on walker
/// (seed Table "Hyperparameters of PEBBLE").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct QueryConfig {
    /// Selection scheme after the first session (the first is always uniform, as the reference). Default:
    /// `disagreement`.
    pub method: QueryMethod,
    /// Total feedback budget per run (B-Pref's `max_feedback`): queries asked, answered or skipped.
    /// Default: 100.
    pub max_feedback: u64,
    /// Queries per session (B-Pref's `reward_batch`). Default: 10.
    pub per_session: u64,
    /// Environment steps between sessions (B-Pref's `num_interact`). Default: 20_000.
    pub every: u64,
    /// Segment length in steps. Default: 50.
    pub segment_len: usize,
    /// Query buffer: the last this many finished episodes per run (B-Pref's `max_size`). Default: 100.
    pub buffer_episodes: usize,
    /// Candidates per query for the scoring methods (B-Pref's `large_batch`). Default: 10.
    pub large_batch: usize,
}

impl Default for QueryConfig {
    fn default() -> Self {
        QueryConfig {
            method: QueryMethod::Disagreement,
            max_feedback: 100,
            per_session: 10,
            every: 20_000,
            segment_len: 50,
            buffer_episodes: 100,
            large_batch: 10,
        }
    }
}
