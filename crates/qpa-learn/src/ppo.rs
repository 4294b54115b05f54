//! PPO for `R` independent runs at once (PrefPPO's learner): stable-baselines3's `ActorCriticPolicy` and
//! clipped-surrogate update as B-Pref runs them (`ppo_with_reward.py`), with GAE as a pure host function.
//!
//! Separate policy and value MLPs with tanh activations; the action mean is a linear head on the policy's
//! last hidden layer (its latent). Exploration is either a state-independent diagonal Gaussian or gSDE
//! (Raffin et al. 2021): the noise is `latent · E` for an exploration matrix `E ~ N(0, σ²)` `[H, A]` per
//! environment, resampled every `sde_freq` steps, so the action density is `N(μ, (latent² · σ²) + 1e-6)`
//! with the latent held constant (sb3's `learn_features = False`). Actions are not squashed; the caller
//! clips them to the action box, and the unclipped sample is what the update scores, as sb3 does.
//!
//! This owns the networks and their Adam state; rollouts, minibatches and noise come from the caller.

use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor, TensorData};

use qpa_core::config::PpoConfig;
use qpa_core::rng::{Rng, Stream, stream};

use crate::nets::{Activation, BatchedLinear, BatchedMlp, Init, tensor3, to_vec};
use crate::params::{MaskedAdam, clip_grad_norm_per_run};
use crate::snapshot::{AdamState, HostTensor, module_from_host, module_to_host};

const HALF_LN_2PI: f64 = 0.918_938_533_204_672_7;
/// gSDE's variance floor (sb3's `epsilon`).
const SDE_EPS: f64 = 1e-6;

/// Policy and value networks of a batch of runs.
#[derive(Module, Debug)]
pub struct ActorCritic {
    /// `obs -> H`; its tanh output is the policy latent.
    pub pi: BatchedMlp,
    /// `H -> A`, the action mean.
    pub action_net: BatchedLinear,
    /// `obs -> H`; its tanh output feeds the value head.
    pub vf: BatchedMlp,
    /// `H -> 1`.
    pub value_net: BatchedLinear,
    /// gSDE: log σ of the exploration weights `[R, H, A]`; otherwise the actions' log std `[R, 1, A]`.
    pub log_std: Param<Tensor<3>>,
    pub sde: bool,
}

/// What the networks say about a batch of observations.
pub struct PolicyOut {
    /// `[R, N, A]`
    pub mean: Tensor<3>,
    /// Standard deviation of each action dim `[R, N, A]`.
    pub std: Tensor<3>,
    /// Policy latent, detached `[R, N, H]`.
    pub latent: Tensor<3>,
    /// `[R, N, 1]`
    pub value: Tensor<3>,
}

impl ActorCritic {
    /// `[R, N, obs] ->` mean, std, latent and value.
    pub fn forward(&self, obs: Tensor<3>) -> PolicyOut {
        let latent = self.pi.forward(obs.clone()).tanh(); // [R, N, H]
        let mean = self.action_net.forward(latent.clone());
        let value = self.value_net.forward(self.vf.forward(obs).tanh());
        let latent = latent.detach();
        let sigma = self.log_std.val().exp();
        let std = if self.sde {
            // Var[a_k] = Σ_h latent_h² σ_hk², plus sb3's floor
            (crate::nets::matmul_at(latent.clone().square(), sigma.square(), crate::nets::MatmulPrecision::F32) + SDE_EPS).sqrt()
        } else {
            let [r, n, a] = mean.dims();
            sigma.expand([r, n, a])
        };
        PolicyOut { mean, std, latent, value }
    }
}

/// Diagonal-Gaussian log-density summed over action dims: `[R, N, A] -> [R, N, 1]`.
pub fn gaussian_log_prob(action: Tensor<3>, mean: Tensor<3>, std: Tensor<3>) -> Tensor<3> {
    let z = (action - mean) / std.clone();
    (z.square() * (-0.5) - std.log() - HALF_LN_2PI).sum_dim(2)
}

/// Diagonal-Gaussian entropy summed over action dims: `[R, N, A] -> [R, N, 1]`.
pub fn gaussian_entropy(std: Tensor<3>) -> Tensor<3> {
    (std.log() + 0.5 + HALF_LN_2PI).sum_dim(2)
}

/// Per-run parts of the PPO loss, each `[R]`.
pub struct PpoLoss {
    /// `policy + ent_coef · entropy_loss + vf_coef · value`, what is minimised.
    pub total: Tensor<1>,
    pub policy: Tensor<1>,
    pub value: Tensor<1>,
    /// `−mean(entropy)`.
    pub entropy_loss: Tensor<1>,
    /// Share of rows whose ratio left `[1 − ε, 1 + ε]`.
    pub clip_fraction: Tensor<1>,
}

/// The clipped surrogate objective (Schulman et al. 2017, Eq. 7) with sb3's value and entropy terms, per
/// run. Inputs `[R, B, 1]`; advantages are normalised per run over the minibatch (unbiased std + 1e-8) as
/// sb3 does; the value loss is the plain MSE to the GAE returns (no value clipping, sb3's default).
pub fn ppo_loss(
    log_prob: Tensor<3>,
    old_log_prob: Tensor<3>,
    advantages: Tensor<3>,
    value: Tensor<3>,
    returns: Tensor<3>,
    entropy: Tensor<3>,
    clip: f64,
    ent_coef: f64,
    vf_coef: f64,
) -> PpoLoss {
    let b = advantages.dims()[1];
    let mean = advantages.clone().mean_dim(1);
    let centered = advantages - mean;
    let var = centered.clone().square().sum_dim(1) / (b as f64 - 1.0).max(1.0);
    let adv = centered / (var.sqrt() + 1e-8);
    let ratio = (log_prob - old_log_prob).exp();
    let l1 = adv.clone() * ratio.clone();
    let l2 = adv * ratio.clone().clamp(1.0 - clip, 1.0 + clip);
    let flat = |t: Tensor<3>| t.mean_dims(&[1, 2]).flatten(0, 2);
    let policy = flat(l1.min_pair(l2)).neg();
    let value = flat((returns - value).square());
    let entropy_loss = flat(entropy).neg();
    let clip_fraction = flat((ratio - 1.0).abs().greater_elem(clip).float());
    let total = policy.clone() + entropy_loss.clone() * ent_coef + value.clone() * vf_coef;
    PpoLoss { total, policy, value, entropy_loss, clip_fraction }
}

/// Generalised advantage estimation (Schulman et al. 2016) over a rollout of `t` steps of `n` envs, rows
/// `[t, n]`: `dones[k]` marks that step k ended its episode (no bootstrap past it; sb3 of B-Pref's
/// vintage treats a time limit the same way), `last_values` `[n]` is V of the observation after the last
/// step. Returns (advantages, returns = advantages + values), both `[t, n]`.
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    dones: &[bool],
    last_values: &[f32],
    n: usize,
    gamma: f64,
    lambda: f64,
) -> (Vec<f32>, Vec<f32>) {
    let t = rewards.len() / n;
    assert!(values.len() == t * n && dones.len() == t * n && last_values.len() == n);
    let mut adv = vec![0f32; t * n];
    for i in 0..n {
        let mut running = 0f64;
        for k in (0..t).rev() {
            let next_value = if k + 1 == t { last_values[i] } else { values[(k + 1) * n + i] } as f64;
            let live = if dones[k * n + i] { 0.0 } else { 1.0 };
            let delta = rewards[k * n + i] as f64 + gamma * next_value * live - values[k * n + i] as f64;
            running = delta + gamma * lambda * live * running;
            adv[k * n + i] = running as f32;
        }
    }
    let returns = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, returns)
}

/// One rollout step's sample for every env of every run, on the host.
pub struct Acted {
    /// `[R, n, A]` unclipped.
    pub action: Vec<f32>,
    /// `[R, n]`
    pub value: Vec<f32>,
    /// `[R, n]`
    pub log_prob: Vec<f32>,
}

/// A minibatch of every run, `[R, B, ...]` row-major.
pub struct Minibatch {
    pub batch: usize,
    pub obs: Vec<f32>,
    pub act: Vec<f32>,
    pub old_log_prob: Vec<f32>,
    pub advantages: Vec<f32>,
    pub returns: Vec<f32>,
}

/// Per-run diagnostics of one update, on the host.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PpoMetrics {
    pub policy_loss: Vec<f32>,
    pub value_loss: Vec<f32>,
    pub entropy: Vec<f32>,
    pub clip_fraction: Vec<f32>,
}

/// The PPO learner of a batch of runs.
pub struct Ppo {
    pub net: ActorCritic,
    /// PyTorch's Adam (β = 0.9, 0.999, sb3's ε), every run stepping at every update.
    opt: MaskedAdam,
    cfg: PpoConfig,
    seeds: Vec<u64>,
    obs_dim: usize,
    act_dim: usize,
    device: Device,
    value_resets: u64,
}

/// Orthogonal init scaled by `gain` (sb3's `init_weights`), zero biases.
fn scaled(layer: BatchedLinear, gain: f64) -> BatchedLinear {
    BatchedLinear { weight: Param::from_tensor((layer.weight.val() * gain).detach()), bias: layer.bias }
}

fn scaled_mlp(mut mlp: BatchedMlp, gain: f64) -> BatchedMlp {
    mlp.layers = mlp.layers.into_iter().map(|l| scaled(l, gain)).collect();
    mlp
}

impl Ppo {
    /// Networks for one run per seed (sb3's gains: √2 for the MLPs, 0.01 for the action head, 1 for the
    /// value head); `device` must have autodiff enabled.
    pub fn new(cfg: &PpoConfig, obs_dim: usize, act_dim: usize, seeds: &[u64], device: &Device) -> Self {
        let mut rngs: Vec<Rng> = seeds.iter().map(|&s| stream(s, Stream::Init, 0)).collect();
        let (h, l) = (cfg.hidden_dim, cfg.hidden_layers);
        let mlp = |rngs: &mut [Rng]| {
            let m = BatchedMlp::new(obs_dim, h, l - 1, h, Activation::Tanh, Init::Orthogonal, rngs, device);
            scaled_mlp(m, std::f64::consts::SQRT_2)
        };
        let pi = mlp(&mut rngs);
        let action_net = scaled(BatchedLinear::new(h, act_dim, Init::Orthogonal, &mut rngs, device), 0.01);
        let vf = mlp(&mut rngs);
        let value_net = BatchedLinear::new(h, 1, Init::Orthogonal, &mut rngs, device);
        let rows = if cfg.use_sde { h } else { 1 };
        let log_std = vec![cfg.log_std_init as f32; seeds.len() * rows * act_dim];
        let log_std = Param::from_tensor(Tensor::from_data(TensorData::new(log_std, [seeds.len(), rows, act_dim]), device));
        Ppo {
            net: ActorCritic { pi, action_net, vf, value_net, log_std, sde: cfg.use_sde },
            opt: MaskedAdam::new(seeds.len(), cfg.lr, 0.9, 0.999, cfg.adam_eps),
            cfg: cfg.clone(),
            seeds: seeds.to_vec(),
            obs_dim,
            act_dim,
            device: device.clone(),
            value_resets: 0,
        }
    }

    pub fn runs(&self) -> usize {
        self.seeds.len()
    }

    /// Standard-normal draws an exploration sample needs per env: `H·A` (gSDE matrix) or `A`.
    pub fn noise_per_env(&self) -> usize {
        if self.cfg.use_sde { self.cfg.hidden_dim * self.act_dim } else { self.act_dim }
    }

    /// B-Pref's `reset_value` after pretraining: a fresh value head (only the last layer), from its own
    /// init sub-stream of every run. The optimizer keeps its state, as the reference's does.
    pub fn reset_value(&mut self) {
        self.value_resets += 1;
        let mut rngs: Vec<Rng> = self.seeds.iter().map(|&s| stream(s, Stream::Init, 100 + self.value_resets)).collect();
        let fresh = BatchedLinear::new(self.cfg.hidden_dim, 1, Init::Orthogonal, &mut rngs, &self.device);
        // keep the parameter ids, so Adam's moments stay attached as in torch
        let old = &self.net.value_net;
        self.net.value_net = BatchedLinear {
            weight: Param::initialized(old.weight.id, fresh.weight.val().detach().require_grad()),
            bias: Param::initialized(old.bias.id, fresh.bias.val().detach().require_grad()),
        };
    }

    /// Actions for `obs` `[R, n, obs_dim]`: the mean when `noise` is `None` (evaluation), else a sample
    /// with the given standard normals (`[R, n, H, A]` gSDE matrices, else `[R, n, A]`).
    pub fn act(&self, obs: Vec<f32>, n: usize, noise: Option<&[f32]>) -> Acted {
        let net = self.net.valid();
        let device = net.log_std.val().device();
        let (r, a) = (self.runs(), self.act_dim);
        let out = net.forward(tensor3(obs, [r, n, self.obs_dim], &device));
        let Some(eps) = noise else {
            let value = to_vec(out.value);
            return Acted { action: to_vec(out.mean), value, log_prob: vec![0.0; r * n] };
        };
        let sample = if self.cfg.use_sde {
            let h = self.cfg.hidden_dim;
            let eps: Tensor<4> = Tensor::from_data(TensorData::new(eps.to_vec(), [r, n, h, a]), &device);
            let sigma: Tensor<4> = net.log_std.val().exp().reshape([r, 1, h, a]);
            let mats = (eps * sigma).reshape([r * n, h, a]); // [R·n, H, A]
            let noise = crate::nets::matmul_at(out.latent.clone().reshape([r * n, 1, h]), mats, crate::nets::MatmulPrecision::F32)
                .reshape([r, n, a]);
            out.mean.clone() + noise
        } else {
            out.mean.clone() + out.std.clone() * tensor3(eps.to_vec(), [r, n, a], &device)
        };
        let log_prob = gaussian_log_prob(sample.clone(), out.mean, out.std);
        Acted { action: to_vec(sample), value: to_vec(out.value), log_prob: to_vec(log_prob) }
    }

    /// V of `obs` `[R, n, obs_dim]`: `[R, n]`.
    pub fn values(&self, obs: Vec<f32>, n: usize) -> Vec<f32> {
        self.act(obs, n, None).value
    }

    /// One gradient step of every run on its minibatch with clip range `clip`: per-run gradient-norm
    /// clipping at `ppo.max_grad_norm`, then Adam at `ppo.lr`.
    pub fn update(&mut self, mb: &Minibatch, clip: f64) -> PpoMetrics {
        let (r, b, d) = (self.runs(), mb.batch, &self.device);
        let out = self.net.forward(tensor3(mb.obs.clone(), [r, b, self.obs_dim], d));
        let act = tensor3(mb.act.clone(), [r, b, self.act_dim], d);
        let col = |v: &Vec<f32>| tensor3(v.clone(), [r, b, 1], d);
        let log_prob = gaussian_log_prob(act, out.mean, out.std.clone());
        let loss = ppo_loss(
            log_prob,
            col(&mb.old_log_prob),
            col(&mb.advantages),
            out.value,
            col(&mb.returns),
            gaussian_entropy(out.std),
            clip,
            self.cfg.ent_coef,
            self.cfg.vf_coef,
        );
        let grads = crate::params::loss_grads(loss.total.clone().sum(), &self.net);
        let grads = clip_grad_norm_per_run(&self.net, grads, r, self.cfg.max_grad_norm);
        self.net = self.opt.step(self.net.clone(), grads, &vec![true; r]);
        PpoMetrics {
            policy_loss: to_vec(loss.policy),
            value_loss: to_vec(loss.value),
            entropy: to_vec(loss.entropy_loss.neg()),
            clip_fraction: to_vec(loss.clip_fraction),
        }
    }
}

/// Everything a [`Ppo`] learns and counts, on the host (checkpoints).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PpoState {
    pub net: Vec<HostTensor>,
    pub opt: AdamState,
    pub value_resets: u64,
}

impl Ppo {
    pub fn snapshot(&self) -> PpoState {
        PpoState { net: module_to_host(&self.net), opt: self.opt.state(&self.net), value_resets: self.value_resets }
    }

    /// Continue from `s` (taken from a learner of the same config and run count).
    pub fn restore(&mut self, s: PpoState) -> crate::Result<()> {
        self.net = module_from_host(self.net.clone(), s.net)?;
        self.opt.load_state(&self.net, s.opt, &self.device)?;
        self.value_resets = s.value_resets;
        Ok(())
    }
}

impl crate::PolicyLogProb for Ppo {
    /// log π(a | s) of given (clipped) actions under the current Gaussian: `[R, n]`.
    fn log_prob(&self, obs: Vec<f32>, act: Vec<f32>, n: usize) -> Vec<f32> {
        let net = self.net.valid();
        let device = net.log_std.val().device();
        let r = self.runs();
        let out = net.forward(tensor3(obs, [r, n, self.obs_dim], &device));
        to_vec(gaussian_log_prob(tensor3(act, [r, n, self.act_dim], &device), out.mean, out.std))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f32], b: &[f64], tol: f64) {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert!((*x as f64 - y).abs() <= tol * (1.0 + y.abs()), "{x} vs {y}");
        }
    }

    // Hand-worked, one env, γ = 0.9, λ = 0.5: r = [1, 2, 3], V = [0.5, 1, 1.5], step 1 ends its episode,
    // V(after) = 2.
    //   k = 2: δ = 3 + 0.9·2 − 1.5 = 3.3;              A = 3.3
    //   k = 1: δ = 2 + 0 − 1 = 1 (done);               A = 1
    //   k = 0: δ = 1 + 0.9·1 − 0.5 = 1.4;               A = 1.4 + 0.45·1 = 1.85
    #[test]
    fn gae_matches_hand_worked_values_and_stops_at_episode_ends() {
        let (adv, ret) = gae(&[1.0, 2.0, 3.0], &[0.5, 1.0, 1.5], &[false, true, false], &[2.0], 1, 0.9, 0.5);
        close(&adv, &[1.85, 1.0, 3.3], 1e-6);
        close(&ret, &[2.35, 2.0, 4.8], 1e-6);
    }

    #[test]
    fn gae_keeps_envs_apart() {
        // two envs interleaved [t, n]: env 1 is env 0 shifted by +1 in reward
        let (a, _) = gae(&[1.0, 2.0, 1.0, 2.0], &[0.0; 4], &[false; 4], &[0.0, 0.0], 2, 1.0, 1.0);
        close(&a, &[2.0, 4.0, 1.0, 2.0], 1e-6);
    }

    // Hand-worked, one run, ε = 0.2: advantages [1, −1] normalise to [1/√2, −1/√2] (unbiased std √2);
    // ratios e^0.5 = 1.6487 and e^−0.5 = 0.6065.
    //   row 0: min(0.7071·1.6487, 0.7071·1.2) = 0.8485
    //   row 1: min(−0.7071·0.6065, −0.7071·0.8) = −0.5657
    //   policy = −(0.8485 − 0.5657)/2 = −0.1414; value = ((1 − 0)² + (0 − 2)²)/2 = 2.5
    //   entropy terms 1 and 3: entropy_loss = −2; total = −0.1414 + 0.1·(−2) + 0.5·2.5 = 0.9086
    //   both ratios leave [0.8, 1.2]: clip fraction 1
    #[test]
    fn clipped_surrogate_matches_hand_worked_values() {
        let d = Device::flex();
        let t = |v: Vec<f32>| tensor3(v, [1, 2, 1], &d);
        let l = ppo_loss(
            t(vec![0.5, -0.5]),
            t(vec![0.0, 0.0]),
            t(vec![1.0, -1.0]),
            t(vec![0.0, 2.0]),
            t(vec![1.0, 0.0]),
            t(vec![1.0, 3.0]),
            0.2,
            0.1,
            0.5,
        );
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let policy = -((s * 1.2f64).min(s * 0.5f64.exp()) + (-s * (-0.5f64).exp()).min(-s * 0.8)) / 2.0;
        close(&to_vec(l.policy), &[policy], 1e-5);
        close(&to_vec(l.value), &[2.5], 1e-6);
        close(&to_vec(l.total), &[policy - 0.2 + 1.25], 1e-5);
        close(&to_vec(l.clip_fraction), &[1.0], 1e-6);
    }

    #[test]
    fn gsde_samples_have_the_density_the_update_scores() {
        // The empirical variance of gSDE actions at a fixed observation equals latent² · σ² (+ floor).
        let cfg = PpoConfig { hidden_dim: 4, hidden_layers: 1, log_std_init: -0.5, ..Default::default() };
        let d = Device::flex().autodiff();
        let ppo = Ppo::new(&cfg, 2, 1, &[3], &d);
        let n = 4000;
        let obs: Vec<f32> = [0.3f32, -0.6].repeat(n);
        let mut rng = stream(0, Stream::Act, 0);
        let noise: Vec<f32> = (0..n * 4).map(|_| rand_distr::Distribution::sample(&rand_distr::StandardNormal, &mut rng)).collect();
        let acted = ppo.act(obs.clone(), n, Some(&noise));
        let mean = ppo.act(obs[..2].to_vec(), 1, None).action[0] as f64;
        let var = acted.action.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n as f64;
        let out = ppo.net.valid().forward(tensor3(obs[..2].to_vec(), [1, 1, 2], &Device::flex()));
        let want = (to_vec(out.std)[0] as f64).powi(2);
        assert!((var - want).abs() < 0.1 * want, "sample variance {var} vs model {want}");
        // and the log-density of a sample is the Gaussian's
        let z = (acted.action[0] as f64 - mean) / want.sqrt();
        let lp = -0.5 * z * z - want.sqrt().ln() - HALF_LN_2PI;
        assert!((acted.log_prob[0] as f64 - lp).abs() < 1e-4);
    }

    #[test]
    fn a_value_reset_changes_only_the_value_head() {
        let cfg = PpoConfig { hidden_dim: 8, hidden_layers: 2, ..Default::default() };
        let d = Device::flex().autodiff();
        let mut ppo = Ppo::new(&cfg, 3, 2, &[0, 1], &d);
        let before = (to_vec(ppo.net.pi.layers[0].weight.val()), to_vec(ppo.net.value_net.weight.val()));
        ppo.reset_value();
        assert_eq!(to_vec(ppo.net.pi.layers[0].weight.val()), before.0);
        assert_ne!(to_vec(ppo.net.value_net.weight.val()), before.1);
    }
}
