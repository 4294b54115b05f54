//! `[ppo]`: PrefPPO's on-policy learner (`qpa-learn`'s `ppo`, the PrefPPO loop of `qpa-train`).

use serde::{Deserialize, Serialize};

/// `[ppo]`: PrefPPO's on-policy learner, stable-baselines3's PPO as B-Pref runs it (`train_PrefPPO.py`).
/// Defaults are that script's defaults; its walker script sets `lr = 5e-5`, 3 × 256 hidden layers and
/// 32 environments (`run.envs_per_run`). PrefPPO acts with its policy from the first step (no
/// `run.seed_steps`) and uses `[query]`, `[reward]`, `[teacher]` and `pebble.knn_k` like PEBBLE; `[sac]`
/// does not apply.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoConfig {
    /// Adam learning rate of policy and value networks (one optimizer, constant). Default: 3e-4.
    pub lr: f64,
    /// Adam ε (stable-baselines3 sets 1e-5 for PPO). Default: 1e-5.
    pub adam_eps: f64,
    /// Rollout length per environment; a rollout is `n_steps × run.envs_per_run` transitions per run.
    /// Default: 500.
    pub n_steps: usize,
    /// Minibatch size per run. Default: 64.
    pub batch_size: usize,
    /// Passes over each rollout. Default: 20.
    pub n_epochs: usize,
    /// Discount γ. Default: 0.99.
    pub gamma: f64,
    /// GAE λ. Default: 0.92.
    pub gae_lambda: f64,
    /// Initial clip range ε of the ratio; it decays linearly to 0 over `ppo.clip_decay_steps`. Default: 0.4.
    pub clip_init: f64,
    /// Environment steps (a run's envs counted) over which the clip range decays to 0, as stable-baselines3's
    /// linear schedule over its `total_timesteps`; 0 is `run.total_steps`. A run shorter than the
    /// reference's keeps the reference's schedule by naming its length (B-Pref's PrefPPO walker: 4M).
    /// Default: 0.
    pub clip_decay_steps: u64,
    /// Entropy bonus coefficient. Default: 0.
    pub ent_coef: f64,
    /// Value loss coefficient. Default: 0.5.
    pub vf_coef: f64,
    /// Per-run global gradient-norm clip over all parameters. Default: 0.5.
    pub max_grad_norm: f64,
    /// Hidden width of the (separate) policy and value MLPs, tanh activations. Default: 1024.
    pub hidden_dim: usize,
    /// Hidden layers of each MLP. Default: 2.
    pub hidden_layers: usize,
    /// Generalized state-dependent exploration (gSDE) instead of a state-independent Gaussian. Default: true.
    pub use_sde: bool,
    /// Resample the gSDE exploration matrices every this many rollout steps. Default: 4.
    pub sde_freq: usize,
    /// Initial log std (of the gSDE weights, or of the actions without gSDE). Default: 0.
    pub log_std_init: f64,
    /// Normalise observations by running mean and variance (clipped to ±10), as `VecNormalize`. Default: true.
    pub normalize_obs: bool,
    /// Environment steps (all of a run's envs counted) of state-entropy pretraining. Default: 32_000.
    pub unsup_steps: u64,
    /// Passes over each pretraining rollout. Default: 50.
    pub unsup_epochs: usize,
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            lr: 3e-4,
            adam_eps: 1e-5,
            n_steps: 500,
            batch_size: 64,
            n_epochs: 20,
            gamma: 0.99,
            gae_lambda: 0.92,
            clip_init: 0.4,
            clip_decay_steps: 0,
            ent_coef: 0.0,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            hidden_dim: 1024,
            hidden_layers: 2,
            use_sde: true,
            sde_freq: 4,
            log_std_init: 0.0,
            normalize_obs: true,
            unsup_steps: 32_000,
            unsup_epochs: 50,
        }
    }
}
