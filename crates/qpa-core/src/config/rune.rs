//! `[rune]`: RUNE's exploration bonus.

use serde::{Deserialize, Serialize};

/// `[rune]`: RUNE's exploration bonus (Liang et al. 2022, `sac_explore.yaml`): the agent's reward is
/// mean + β_t · std of the ensemble's per-step predictions, β_t = `beta_init` (1 − `beta_decay`)^t with t
/// the environment step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RuneConfig {
    /// β0. Default: 0.05.
    pub beta_init: f64,
    /// ρ, the decay per environment step. Default: 1e-5.
    pub beta_decay: f64,
}

impl Default for RuneConfig {
    fn default() -> Self {
        RuneConfig { beta_init: 0.05, beta_decay: 1e-5 }
    }
}

impl RuneConfig {
    /// β_t at environment step `t`.
    pub fn beta(&self, t: u64) -> f64 {
        self.beta_init * (1.0 - self.beta_decay).powf(t as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rune_beta_decays_geometrically_per_environment_step() {
        // 0.05 (1 − 1e-5)^100000 = 0.05 e^(100000 ln(1 − 1e-5)) = 0.05 e^(−1.000005) = 0.0183938
        let r = RuneConfig::default();
        assert_eq!(r.beta(0), 0.05);
        assert!((r.beta(100_000) - 0.018_393_8).abs() < 1e-7, "{}", r.beta(100_000));
    }
}
