//! `[sac]`: the Soft Actor-Critic learner of the SAC-family methods (`qpa-learn`'s `sac`).

use serde::{Deserialize, Serialize};

/// `[sac]`: Soft Actor-Critic. Defaults are the seed paper's Table "Hyperparameters of SAC" for
/// walker/cheetah (learning rates 5e-4; the paper uses 1e-4 on the other tasks).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SacConfig {
    /// Discount γ. Default: 0.99.
    pub discount: f64,
    /// Initial temperature α. Default: 0.1.
    pub init_temperature: f64,
    /// Learn α towards the target entropy −|A|. Default: true.
    pub learnable_temperature: bool,
    /// Adam learning rate of log α. Default: 1e-4.
    pub alpha_lr: f64,
    /// Adam learning rate of the actor. Default: 5e-4.
    pub actor_lr: f64,
    /// Adam learning rate of the critics. Default: 5e-4.
    pub critic_lr: f64,
    /// Adam β1 for all three optimizers. Default: 0.9.
    pub adam_beta1: f64,
    /// Adam β2 for all three optimizers. Default: 0.999.
    pub adam_beta2: f64,
    /// Adam ε (PyTorch's default, which the reference uses; burn's own default is 1e-5). Default: 1e-8.
    pub adam_eps: f64,
    /// Per-run global gradient-norm clip for actor and critic; 0 disables (the reference does not clip).
    /// Default: 0.
    pub grad_clip_norm: f64,
    /// Polyak rate of the target critics. Default: 0.005.
    pub critic_tau: f64,
    /// Update the target critics every this many updates. Default: 2.
    pub critic_target_update_freq: u64,
    /// Update actor and α every this many updates. Default: 1.
    pub actor_update_freq: u64,
    /// Minibatch size per run. Default: 1024.
    pub batch_size: usize,
    /// Hidden width of actor and critics. Default: 1024.
    pub hidden_dim: usize,
    /// Hidden layers of actor and critics. Default: 2.
    pub hidden_layers: usize,
    /// Lower bound of the actor's log std. Default: -5.
    pub log_std_min: f64,
    /// Upper bound of the actor's log std. Default: 2.
    pub log_std_max: f64,
    /// Replay capacity per run, in transitions. Default: 1_000_000 (B-Pref).
    pub replay_capacity: usize,
    /// Gradient updates per environment step. Default: 1.
    pub updates_per_step: usize,
}

impl Default for SacConfig {
    fn default() -> Self {
        SacConfig {
            discount: 0.99,
            init_temperature: 0.1,
            learnable_temperature: true,
            alpha_lr: 1e-4,
            actor_lr: 5e-4,
            critic_lr: 5e-4,
            adam_beta1: 0.9,
            adam_beta2: 0.999,
            adam_eps: 1e-8,
            grad_clip_norm: 0.0,
            critic_tau: 0.005,
            critic_target_update_freq: 2,
            actor_update_freq: 1,
            batch_size: 1024,
            hidden_dim: 1024,
            hidden_layers: 2,
            log_std_min: -5.0,
            log_std_max: 2.0,
            replay_capacity: 1_000_000,
            updates_per_step: 1,
        }
    }
}
