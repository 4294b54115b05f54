//! `[surf]`: SURF's semi-supervised reward learning and temporal crops.

use serde::{Deserialize, Serialize};

/// `[surf]`: semi-supervised reward learning (seed Table "Additional hyperparameters of SURF").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SurfConfig {
    /// Stored segment length; the teacher labels its central `query.segment_len` steps. Default: 60.
    pub stored_len: usize,
    /// Shortest temporal crop. Default: 45.
    pub crop_min: usize,
    /// Longest temporal crop. Default: 55.
    pub crop_max: usize,
    /// Confidence above which a prediction becomes a pseudo-label. Default: 0.99.
    pub threshold_u: f64,
    /// Unlabelled pairs added to the run's pool per query asked (SURF's `inv_label_ratio`: 100 in its DMC
    /// commands, 10 in its MetaWorld ones and its config's default). A pair of `stored_len` steps takes
    /// `2 · stored_len · (obs + act) · 4` bytes of host memory (walker: 14 KB). Default: 100.
    pub inv_label_ratio: usize,
    /// Unlabelled batch ratio μ (seed Table "Additional hyperparameters of SURF"): each reward iteration
    /// takes `μ · reward.batch_size` unlabelled pairs (fewer at the end of a pass over the pool). Default: 4.
    pub mu: usize,
    /// Weight of the pseudo-label loss (λ_u). Default: 1.
    pub lambda_u: f64,
    /// Most unlabelled pairs a run keeps (the oldest go first; SURF's ring buffer holds 5e5). Default: 500000.
    pub unlabeled_capacity: usize,
}

impl Default for SurfConfig {
    fn default() -> Self {
        SurfConfig {
            stored_len: 60,
            crop_min: 45,
            crop_max: 55,
            threshold_u: 0.99,
            inv_label_ratio: 100,
            mu: 4,
            lambda_u: 1.0,
            unlabeled_capacity: 500_000,
        }
    }
}
