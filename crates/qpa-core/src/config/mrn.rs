//! `[mrn]`: MRN's bilevel reward update (`qpa-learn`'s `mrn`).

use serde::{Deserialize, Serialize};

/// `[mrn]`: Meta-Reward-Net's bilevel update (Liu et al. 2022, `train_MRN.py`). Every `num_meta_steps`
/// environment steps while feedback remains, the SAC update of that step is preceded by a reward step:
/// one SGD step of a copy of the critic on r̂, then the gradient of the copy's preference loss over the
/// last `query.per_session` labelled pairs flows back to r̂.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MrnConfig {
    /// Environment steps between bilevel updates (the reference's walker command uses 1000). Default: 5000.
    pub num_meta_steps: u64,
    /// Weight of the outer (critic preference) loss. Default: 0.1.
    pub outer_weight: f64,
}

impl Default for MrnConfig {
    fn default() -> Self {
        MrnConfig { num_meta_steps: 5000, outer_weight: 0.1 }
    }
}
