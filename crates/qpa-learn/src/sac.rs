//! Soft Actor-Critic for `R` independent runs at once: networks, their Adam states and the update step.
//!
//! This owns the learnable state and nothing else: minibatches and noise come in from the caller (drawn
//! with each run's own generator), metrics go out as tensors the caller may read or drop. The update
//! follows pytorch_sac's `SACAgent.update` (the reference's agent): critic step, then actor and α step on
//! the updated critic every `actor_update_freq` updates, then Polyak averaging of the target critics every
//! `critic_target_update_freq` updates.

use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use qpa_core::config::SacConfig;
use qpa_core::replay::Batch;
use qpa_core::rng::{Rng, Stream, stream};

use crate::kernel_profile::phase;
use crate::losses::{actor_loss, alpha_loss, critic_loss, soft_td_target, squashed_sample};
use crate::nets::{Activation, Actor, BatchedMlp, Critic, Init, Temperature, loss_scale, tensor3, to_vec};
use crate::params::{MaskedAdam, clip_grad_norm_per_run, polyak_update, unscale};
use crate::snapshot::{AdamState, HostTensor, mlp_slots, module_from_host, module_to_host, param_slots, set_mlp_slots, set_param_slots};

/// Per-run diagnostics of one update, still on the device: read them with [`UpdateMetrics::to_host`].
#[derive(Debug, Clone)]
pub struct UpdateMetrics {
    pub critic_loss: Tensor<1>,
    pub actor_loss: Option<Tensor<1>>,
    pub alpha_loss: Option<Tensor<1>>,
    pub alpha_value: Tensor<1>,
    pub actor_entropy: Option<Tensor<1>>,
    pub batch_reward: Tensor<1>,
}

/// [`UpdateMetrics`] on the host, one value per run.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct HostMetrics {
    pub critic_loss: Vec<f32>,
    pub actor_loss: Vec<f32>,
    pub alpha_loss: Vec<f32>,
    pub alpha_value: Vec<f32>,
    pub actor_entropy: Vec<f32>,
    pub batch_reward: Vec<f32>,
}

impl UpdateMetrics {
    /// Back onto `device` (a checkpoint's pending metrics); empty vectors are the absent values.
    pub fn from_host(h: &HostMetrics, device: &Device) -> Self {
        let t = |v: &Vec<f32>| Tensor::<1>::from_data(burn::tensor::TensorData::new(v.clone(), [v.len()]), device);
        let opt = |v: &Vec<f32>| if v.is_empty() { None } else { Some(t(v)) };
        UpdateMetrics {
            critic_loss: t(&h.critic_loss),
            actor_loss: opt(&h.actor_loss),
            alpha_loss: opt(&h.alpha_loss),
            alpha_value: t(&h.alpha_value),
            actor_entropy: opt(&h.actor_entropy),
            batch_reward: t(&h.batch_reward),
        }
    }

    pub fn to_host(&self) -> HostMetrics {
        let opt = |t: &Option<Tensor<1>>| t.as_ref().map(|t| to_vec(t.clone())).unwrap_or_default();
        HostMetrics {
            critic_loss: to_vec(self.critic_loss.clone()),
            actor_loss: opt(&self.actor_loss),
            alpha_loss: opt(&self.alpha_loss),
            alpha_value: to_vec(self.alpha_value.clone()),
            actor_entropy: opt(&self.actor_entropy),
            batch_reward: to_vec(self.batch_reward.clone()),
        }
    }
}

/// The SAC learner of a batch of runs.
pub struct Sac {
    pub actor: Actor,
    pub critic: Critic,
    pub critic_target: Critic,
    pub temperature: Temperature,
    actor_opt: MaskedAdam,
    critic_opt: MaskedAdam,
    temperature_opt: MaskedAdam,
    cfg: SacConfig,
    seeds: Vec<u64>,
    obs_dim: usize,
    act_dim: usize,
    device: Device,
    updates: u64,
    critic_resets: u64,
    target_entropy: f64,
}

impl Sac {
    /// Networks for one run per seed; `device` must have autodiff enabled.
    pub fn new(cfg: &SacConfig, obs_dim: usize, act_dim: usize, seeds: &[u64], device: &Device) -> Self {
        let mut rngs: Vec<Rng> = seeds.iter().map(|&s| stream(s, Stream::Init, 0)).collect();
        let actor = Actor {
            trunk: BatchedMlp::new(
                obs_dim,
                cfg.hidden_dim,
                cfg.hidden_layers,
                2 * act_dim,
                Activation::Relu,
                Init::Orthogonal,
                &mut rngs,
                device,
            ),
            act_dim,
            log_std_min: cfg.log_std_min,
            log_std_max: cfg.log_std_max,
        };
        let critic = Self::new_critic(cfg, obs_dim, act_dim, &mut rngs, device);
        let critic_target = critic.clone().no_grad();
        let mut sac = Sac {
            actor,
            critic,
            critic_target,
            temperature: Temperature::new(seeds.len(), cfg.init_temperature, device),
            actor_opt: adam(cfg, seeds.len(), cfg.actor_lr),
            critic_opt: adam(cfg, 2 * seeds.len(), cfg.critic_lr),
            temperature_opt: adam(cfg, seeds.len(), cfg.alpha_lr),
            cfg: cfg.clone(),
            seeds: seeds.to_vec(),
            obs_dim,
            act_dim,
            device: device.clone(),
            updates: 0,
            critic_resets: 0,
            target_entropy: -(act_dim as f64),
        };
        if !cfg.learnable_temperature {
            sac.temperature = sac.temperature.no_grad();
        }
        sac
    }

    fn new_critic(cfg: &SacConfig, obs_dim: usize, act_dim: usize, rngs: &mut [Rng], device: &Device) -> Critic {
        let q = |rngs: &mut [Rng]| {
            BatchedMlp::new(obs_dim + act_dim, cfg.hidden_dim, cfg.hidden_layers, 1, Activation::Relu, Init::Orthogonal, rngs, device)
        };
        let q1 = q(rngs);
        let q2 = q(rngs);
        Critic::from_pair(q1, q2)
    }

    pub fn runs(&self) -> usize {
        self.seeds.len()
    }

    pub fn updates(&self) -> u64 {
        self.updates
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Fresh critics, targets and critic optimizer (PEBBLE resets the critic after pretraining). Each reset
    /// draws from its own init sub-stream of every run.
    pub fn reset_critic(&mut self) {
        self.critic_resets += 1;
        let mut rngs: Vec<Rng> = self.seeds.iter().map(|&s| stream(s, Stream::Init, self.critic_resets)).collect();
        self.critic = Self::new_critic(&self.cfg, self.obs_dim, self.act_dim, &mut rngs, &self.device);
        self.critic_target = self.critic.clone().no_grad();
        self.critic_opt = adam(&self.cfg, 2 * self.runs(), self.cfg.critic_lr);
    }

    /// Actions for `obs` `[R, n, obs_dim]`: `tanh(μ)` when `noise` is `None` (evaluation), else a sample with
    /// the given standard-normal noise `[R, n, act_dim]`. Returns `[R, n, act_dim]`.
    pub fn act(&self, obs: Vec<f32>, n: usize, noise: Option<Vec<f32>>) -> Vec<f32> {
        let actor = self.actor.valid();
        let device = actor.trunk.layers[0].weight.val().device();
        let r = self.runs();
        let (mean, log_std) = actor.forward(tensor3(obs, [r, n, self.obs_dim], &device));
        let action = match noise {
            None => mean.tanh(),
            Some(eps) => squashed_sample(mean, log_std, tensor3(eps, [r, n, self.act_dim], &device)).action,
        };
        to_vec(action)
    }

    /// log π(a | s) of given actions under the current policy (the seed's Appendix diagnostic of query
    /// alignment): `obs` `[R, n, obs_dim]`, `act` `[R, n, act_dim]` in (-1, 1); returns `[R, n]`.
    pub fn log_prob(&self, obs: Vec<f32>, act: Vec<f32>, n: usize) -> Vec<f32> {
        let actor = self.actor.valid();
        let device = actor.trunk.layers[0].weight.val().device();
        let r = self.runs();
        let (mean, log_std) = actor.forward(tensor3(obs, [r, n, self.obs_dim], &device));
        let a = tensor3(act, [r, n, self.act_dim], &device).clamp(-1.0 + 1e-6, 1.0 - 1e-6);
        // u = atanh(a); ε = (u − μ) / σ; then the same density as the sampler
        let u = ((a.clone() + 1.0) / (a.neg() + 1.0)).log() * 0.5;
        let eps = (u - mean.clone()) / log_std.clone().exp();
        to_vec(squashed_sample(mean, log_std, eps).log_prob)
    }

    /// One SAC update of every run. `noise_next` and `noise_pi` are standard-normal `[R, batch, act_dim]`
    /// for the target's next actions and the actor's reparameterised actions.
    pub fn update(&mut self, batch: &Batch, noise_next: Vec<f32>, noise_pi: Vec<f32>) -> UpdateMetrics {
        let (r, b) = (batch.runs, batch.batch);
        assert_eq!(r, self.runs(), "batch has {r} runs, the learner {}", self.runs());
        let d = &self.device;
        let (o, a) = (self.obs_dim, self.act_dim);
        phase("upload batch", d);
        let obs = tensor3(batch.obs.clone(), [r, b, o], d);
        let act = tensor3(batch.act.clone(), [r, b, a], d);
        let reward = tensor3(batch.reward.clone(), [r, b, 1], d);
        let next_obs = tensor3(batch.next_obs.clone(), [r, b, o], d);
        let not_done = tensor3(batch.not_done.clone(), [r, b, 1], d);
        let eps_next = tensor3(noise_next, [r, b, a], d);
        let eps_pi = tensor3(noise_pi, [r, b, a], d);

        // Critic. The soft target is a constant of the critic loss: computed off the autodiff graph (no
        // graph recorded for the actor and target critic), it joins the loss as a plain tensor.
        phase("critic: soft target (actor and target critic forward)", d);
        let alpha = self.temperature.alpha().detach(); // [R, 1, 1]
        let target = {
            let (actor, critic_target) = (self.actor.valid(), self.critic_target.valid());
            let next_obs = next_obs.inner();
            let (mean_n, log_std_n) = actor.forward(next_obs.clone());
            let next = squashed_sample(mean_n, log_std_n, eps_next.inner());
            let (tq1, tq2) = critic_target.forward(next_obs, next.action);
            let (reward, not_done) = (reward.clone().inner(), not_done.inner());
            soft_td_target(reward, not_done, self.cfg.discount, tq1, tq2, alpha.clone().inner(), next.log_prob)
        };
        phase("critic: forward and backward", d);
        let (q1, q2) = self.critic.forward(obs.clone(), act);
        let c_loss = critic_loss(q1, q2, target); // [R]
        let scale = loss_scale();
        let grads = GradientsParams::from_grads((c_loss.clone().sum() * scale).backward(), &self.critic);
        phase("critic: gradient clipping and Adam", d);
        // the critic's optimizer has a slot per twin network (two per run), the others one per run
        let clip = self.cfg.grad_clip_norm;
        self.critic = adam_step(&mut self.critic_opt, self.critic.clone(), grads, &vec![true; 2 * r], scale, clip, r);
        let all = vec![true; r];

        // Actor and temperature, on the updated critic.
        let mut metrics = UpdateMetrics {
            critic_loss: c_loss.detach(),
            actor_loss: None,
            alpha_loss: None,
            alpha_value: alpha.flatten(0, 2),
            actor_entropy: None,
            batch_reward: reward.mean_dims(&[1, 2]).flatten(0, 2),
        };
        if self.updates.is_multiple_of(self.cfg.actor_update_freq) {
            phase("actor and temperature: forward and backward", d);
            let (mean, log_std) = self.actor.forward(obs.clone());
            let pi = squashed_sample(mean, log_std, eps_pi);
            // The actor's loss differentiates through the critic to the action only: a frozen copy (same
            // values) spares the critic's weight gradients, which PyTorch computes here and discards.
            let (q1, q2) = self.critic.clone().no_grad().forward(obs, pi.action);
            let a_loss = actor_loss(self.temperature.alpha(), pi.log_prob.clone(), q1, q2); // [R]
            let t_loss = alpha_loss(self.temperature.log_alpha.val(), pi.log_prob.clone(), self.target_entropy);
            let total = if self.cfg.learnable_temperature { a_loss.clone().sum() + t_loss.clone().sum() } else { a_loss.clone().sum() };
            // one backward for the actor and the temperature
            let mut raw = (total * scale).backward();
            phase("actor and temperature: clipping and Adam", d);
            let actor_grads = GradientsParams::from_module(&mut raw, &self.actor);
            self.actor = adam_step(&mut self.actor_opt, self.actor.clone(), actor_grads, &all, scale, clip, r);
            if self.cfg.learnable_temperature {
                let t_grads = GradientsParams::from_module(&mut raw, &self.temperature);
                self.temperature = adam_step(&mut self.temperature_opt, self.temperature.clone(), t_grads, &all, scale, 0.0, r);
            }
            metrics.actor_loss = Some(a_loss.detach());
            metrics.alpha_loss = Some(t_loss.detach());
            metrics.actor_entropy = Some(pi.log_prob.detach().mean_dims(&[1, 2]).flatten(0, 2).neg());
        }

        if self.updates.is_multiple_of(self.cfg.critic_target_update_freq) {
            phase("target critic: Polyak average", d);
            self.critic_target = polyak_update(self.critic_target.clone(), &self.critic, self.cfg.critic_tau);
        }
        self.updates += 1;
        phase("metrics (the caller's read-back)", d);
        metrics
    }
}

/// `opt`'s step of `module` on `grads` computed under loss scale `scale`: unscaled, clipped per run to
/// `clip` (0: no clipping) and stepped; without clipping the unscaling happens inside Adam's own element-wise
/// chain (the same values; whether that saves a GPU kernel launch is for burn's fusion to decide).
fn adam_step<M: burn::module::Module>(
    opt: &mut MaskedAdam,
    module: M,
    grads: GradientsParams,
    active: &[bool],
    scale: f64,
    clip: f64,
    runs: usize,
) -> M {
    if clip > 0.0 {
        let grads = clip_grad_norm_per_run(&module, unscale(&module, grads, scale), runs, clip);
        opt.step(module, grads, active)
    } else {
        opt.step_unscaling(module, grads, active, scale)
    }
}

/// PyTorch's Adam (every run steps at every update; [`MaskedAdam`] so that its state can be saved).
fn adam(cfg: &SacConfig, runs: usize, lr: f64) -> MaskedAdam {
    MaskedAdam::new(runs, lr, cfg.adam_beta1, cfg.adam_beta2, cfg.adam_eps)
}

/// Everything a [`Sac`] learns and counts, on the host (checkpoints).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SacState {
    pub actor: Vec<HostTensor>,
    pub critic: Vec<HostTensor>,
    pub critic_target: Vec<HostTensor>,
    pub temperature: Vec<HostTensor>,
    pub actor_opt: AdamState,
    pub critic_opt: AdamState,
    pub temperature_opt: AdamState,
    pub updates: u64,
    pub critic_resets: u64,
}

impl Sac {
    pub fn snapshot(&self) -> SacState {
        SacState {
            actor: module_to_host(&self.actor),
            critic: module_to_host(&self.critic),
            critic_target: module_to_host(&self.critic_target),
            temperature: module_to_host(&self.temperature),
            actor_opt: self.actor_opt.state(&self.actor),
            critic_opt: self.critic_opt.state(&self.critic),
            temperature_opt: self.temperature_opt.state(&self.temperature),
            updates: self.updates,
            critic_resets: self.critic_resets,
        }
    }

    /// Continue from `s` (taken from a learner of the same config and run count).
    pub fn restore(&mut self, s: SacState) -> crate::Result<()> {
        self.actor = module_from_host(self.actor.clone(), s.actor)?;
        self.critic = module_from_host(self.critic.clone(), s.critic)?;
        self.critic_target = module_from_host(self.critic_target.clone(), s.critic_target)?;
        self.temperature = module_from_host(self.temperature.clone(), s.temperature)?;
        self.actor_opt.load_state(&self.actor, s.actor_opt, &self.device)?;
        self.critic_opt.load_state(&self.critic, s.critic_opt, &self.device)?;
        self.temperature_opt.load_state(&self.temperature, s.temperature_opt, &self.device)?;
        self.updates = s.updates;
        self.critic_resets = s.critic_resets;
        Ok(())
    }
}

impl Sac {
    /// Run `r`'s networks, named: `actor.layers.{i}.{weight,bias}` `[1, ..]`, the twin critics
    /// `critic.layers.{i}.*` and their targets `critic_target.layers.{i}.*` `[2, ..]` (slot q is Q_{q+1}),
    /// and `log_alpha` `[1, 1, 1]`. Optimizer states are not among them.
    pub fn run_networks(&self, r: usize) -> Vec<(String, HostTensor)> {
        let mut out = mlp_slots(&self.actor.trunk, "actor", r, 1);
        out.extend(mlp_slots(&self.critic.twin, "critic", 2 * r, 2));
        out.extend(mlp_slots(&self.critic_target.twin, "critic_target", 2 * r, 2));
        out.push(("log_alpha".into(), param_slots(&self.temperature.log_alpha, r, 1)));
        out
    }

    /// Run `r`'s networks replaced by saved ones (the names and shapes of [`Sac::run_networks`], which `get`
    /// finds); a missing tensor or one of other shapes is an error naming it, and leaves the learner as it
    /// was. Optimizer states and counts are left as they are.
    pub fn load_run_networks(&mut self, r: usize, get: &dyn Fn(&str) -> Option<HostTensor>) -> crate::Result<()> {
        let trunk = set_mlp_slots(self.actor.trunk.clone(), "actor", r, get)?;
        let twin = set_mlp_slots(self.critic.twin.clone(), "critic", 2 * r, get)?;
        let target = set_mlp_slots(self.critic_target.twin.clone(), "critic_target", 2 * r, get)?;
        let log_alpha = match get("log_alpha") {
            Some(v) => set_param_slots(self.temperature.log_alpha.clone(), r, &v, "log_alpha")?,
            None => return Err(crate::LearnError::Saved { name: "log_alpha".into(), why: "not among the saved tensors".into() }),
        };
        self.actor.trunk = trunk;
        self.critic.twin = twin;
        self.critic_target.twin = target;
        self.temperature.log_alpha = log_alpha;
        Ok(())
    }
}

impl crate::PolicyLogProb for Sac {
    fn log_prob(&self, obs: Vec<f32>, act: Vec<f32>, n: usize) -> Vec<f32> {
        Sac::log_prob(self, obs, act, n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nets::to_vec;

    fn tiny() -> (SacConfig, Batch) {
        let cfg = SacConfig { hidden_dim: 8, batch_size: 4, ..Default::default() };
        let batch = Batch {
            runs: 2,
            batch: 4,
            obs: (0..16).map(|i| (i as f32 * 0.3).sin()).collect(),
            act: (0..8).map(|i| (i as f32 * 0.7).cos() * 0.9).collect(),
            reward: vec![1.0; 8],
            next_obs: (0..16).map(|i| (i as f32 * 0.2).cos()).collect(),
            not_done: vec![1.0; 8],
            bonus: vec![],
        };
        (cfg, batch)
    }

    #[test]
    fn first_temperature_step_moves_log_alpha_by_the_learning_rate_against_its_gradient() {
        // Adam's first step is lr · g / (|g| + ε) ≈ lr · sign(g). At init the policy's entropy (≈ 1 nat per
        // dim for σ ≈ e^-1.5 .. e^0) is far above the target −|A| = −1, so J(α) grows with α: log α falls.
        let (cfg, batch) = tiny();
        let device = Device::flex().autodiff();
        let mut sac = Sac::new(&cfg, 2, 1, &[0, 1], &device);
        let before = to_vec(sac.temperature.log_alpha.val());
        let m = sac.update(&batch, vec![0.1; 8], vec![-0.2; 8]).to_host();
        let after = to_vec(sac.temperature.log_alpha.val());
        for r in 0..2 {
            assert!(m.actor_entropy[r] > -1.0, "entropy {} above target", m.actor_entropy[r]);
            assert!((before[r] - after[r] - cfg.alpha_lr as f32).abs() < 1e-6, "{} -> {}", before[r], after[r]);
        }
    }

    #[test]
    fn a_restored_learner_continues_bit_identically() {
        let (cfg, batch) = tiny();
        let device = Device::flex().autodiff();
        let mut a = Sac::new(&cfg, 2, 1, &[0, 1], &device);
        for _ in 0..3 {
            a.update(&batch, vec![0.3; 8], vec![-0.1; 8]);
        }
        // a fresh learner (different parameter ids, different initial values) takes over a's state
        let mut b = Sac::new(&cfg, 2, 1, &[5, 6], &device);
        b.restore(a.snapshot()).unwrap();
        for _ in 0..3 {
            let (ma, mb) = (a.update(&batch, vec![0.2; 8], vec![0.4; 8]).to_host(), b.update(&batch, vec![0.2; 8], vec![0.4; 8]).to_host());
            assert_eq!(ma, mb);
        }
        assert_eq!(a.snapshot(), b.snapshot());
        // a state of other shapes is refused, naming the parameter
        let mut c = Sac::new(&SacConfig { hidden_dim: 4, ..cfg }, 2, 1, &[0, 1], &device);
        let err = c.restore(a.snapshot()).unwrap_err().to_string();
        assert!(err.contains("parameter 0") && err.contains("shape"), "{err}");
    }

    #[test]
    fn a_runs_saved_networks_put_into_another_slot_act_as_they_did() {
        let (cfg, batch) = tiny();
        let device = Device::flex().autodiff();
        let mut a = Sac::new(&cfg, 2, 1, &[0, 1], &device);
        a.update(&batch, vec![0.3; 8], vec![-0.1; 8]);
        let saved: std::collections::BTreeMap<String, HostTensor> = a.run_networks(1).into_iter().collect();
        assert_eq!(saved["actor.layers.0.weight"].shape, vec![1, 2, 8]);
        assert_eq!(saved["critic.layers.2.bias"].shape, vec![2, 1, 1]);
        // run 1 of `a` into a lone learner, and into slot 0 of a pair
        let get = |n: &str| saved.get(n).cloned();
        let mut alone = Sac::new(&cfg, 2, 1, &[9], &device);
        alone.load_run_networks(0, &get).unwrap();
        let mut pair = Sac::new(&cfg, 2, 1, &[7, 8], &device);
        pair.load_run_networks(0, &get).unwrap();
        let obs: Vec<f32> = (0..12).map(|i| (i as f32 * 0.4).sin()).collect(); // [R, 3, 2]
        let want = a.act(obs.clone(), 3, None)[3..].to_vec();
        assert_eq!(alone.act(obs[6..].to_vec(), 3, None), want);
        assert_eq!(pair.act(obs[6..].iter().chain(&obs[..6]).copied().collect(), 3, None)[..3], want[..]);
        assert_eq!(alone.run_networks(0), a.run_networks(1));
        // a network of other shapes refuses them, naming the tensor; a missing tensor is named
        let mut wide = Sac::new(&SacConfig { hidden_dim: 4, ..cfg }, 2, 1, &[0], &device);
        let err = wide.load_run_networks(0, &get).unwrap_err().to_string();
        assert!(err.contains("actor.layers.0.weight") && err.contains("[1, 2, 8]"), "{err}");
        let err = alone.load_run_networks(0, &|n| if n == "log_alpha" { None } else { get(n) }).unwrap_err().to_string();
        assert!(err.contains("log_alpha") && err.contains("not among"), "{err}");
    }

    #[test]
    fn target_critic_follows_every_second_update() {
        let (cfg, batch) = tiny();
        let device = Device::flex().autodiff();
        let mut sac = Sac::new(&cfg, 2, 1, &[0, 1], &device);
        let w = |c: &Critic| to_vec(c.twin.layers[0].weight.val());
        let t0 = w(&sac.critic_target);
        sac.update(&batch, vec![0.0; 8], vec![0.0; 8]); // update 0: target moves
        let (t1, c1) = (w(&sac.critic_target), w(&sac.critic));
        for i in 0..t0.len() {
            assert!((t1[i] - (0.995 * t0[i] + 0.005 * c1[i])).abs() < 1e-6);
        }
        sac.update(&batch, vec![0.0; 8], vec![0.0; 8]); // update 1: target stays
        assert_eq!(w(&sac.critic_target), t1);
    }
}
