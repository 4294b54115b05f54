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
use crate::losses::{actor_loss, alpha_loss, critic_loss, soft_td_target, squashed_action, squashed_sample};
use crate::nets::{Activation, Actor, BatchedMlp, Critic, Init, Temperature, loss_scale, tensor3, to_vec};
use crate::params::{
    AdamCoefficients, MaskedAdam, clip_grad_norm_per_run, own_buffers, polyak_coefficients, polyak_stable, polyak_update, unscale,
};
use crate::snapshot::{AdamState, HostTensor, mlp_slots, module_from_host, module_to_host, param_slots, set_mlp_slots, set_param_slots};
use crate::stable::{Coefficients, Inputs, Packing, StableBuffers, UpdateWay};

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

/// Actions queued on the device by [`Sac::act_queued`], `[R, n, act_dim]`.
pub struct QueuedActions(Tensor<3>);

impl QueuedActions {
    /// The actions on the host (waits for the device to compute them).
    pub fn read(self) -> Vec<f32> {
        to_vec(self.0)
    }
}

/// An update's inputs on their way to the device ([`Sac::prepare_update`]), for [`Sac::run_update`].
#[must_use = "a prepared update does nothing until `Sac::run_update` runs it"]
pub struct PreparedUpdate {
    id: u64,
    /// The eager update's inputs; `None`: they are in the stable buffers.
    eager: Option<Inputs>,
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
    way: UpdateWay,
    /// The stable buffers of [`UpdateWay::Stable`] (made at its first update, dropped whenever the networks
    /// or optimizer states are replaced).
    stable: Option<StableBuffers>,
    /// How many updates [`Sac::prepare_update`] prepared: the id of the one [`Sac::run_update`] may take.
    prepared: u64,
    /// Whether the policy's forward pass stays out of a CUDA graph ([`Sac::act_queued`]): its recording
    /// failed once (it is not tried again for this learner), or [`crate::stable::ACT_GRAPH_VAR`] did not turn it on.
    #[cfg_attr(not(feature = "cuda"), allow(dead_code))]
    act_graph_refused: bool,
}

/// How one update applies its steps.
enum Apply<'a> {
    /// Host-side choices: whether the actor steps and the target averages at this update; coefficients
    /// uploaded by each optimizer.
    Eager { actor: bool, target: bool },
    /// Everything on the device: every update steps the actor and runs the averaging (with coefficients
    /// `(1, 0)` when it should not move).
    Stable(&'a Coefficients),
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
            way: crate::stable::default_way(device),
            stable: None,
            prepared: 0,
            act_graph_refused: !crate::stable::act_graph_allowed(),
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
        self.stable = None;
    }

    /// The way [`Sac::update`] runs from now on (see [`crate::stable`]; a new learner takes
    /// [`crate::stable::default_way`]).
    pub fn set_update_way(&mut self, way: UpdateWay) {
        self.way = way;
        self.stable = None;
    }

    /// The way [`Sac::update`] takes at its next call: [`UpdateWay::Stable`] needs the actor to step at
    /// every update, no kernel profile marking phases, and every optimizer's moments (after one eager
    /// update).
    pub fn next_update_way(&self) -> UpdateWay {
        let ready = self.cfg.actor_update_freq == 1
            && !crate::kernel_profile::marking()
            && self.critic_opt.has_moments(&self.critic)
            && self.actor_opt.has_moments(&self.actor)
            && (!self.cfg.learnable_temperature || self.temperature_opt.has_moments(&self.temperature));
        if self.way == UpdateWay::Stable && ready { UpdateWay::Stable } else { UpdateWay::Eager }
    }

    /// Whether the last stable update replayed a CUDA graph.
    pub fn replays_graph(&self) -> bool {
        #[cfg(feature = "cuda")]
        return self.stable.as_ref().is_some_and(|s| s.graph.is_some());
        #[cfg(not(feature = "cuda"))]
        false
    }

    /// Actions for `obs` `[R, n, obs_dim]`: `tanh(μ)` when `noise` is `None` (evaluation), else a sample with
    /// the given standard-normal noise `[R, n, act_dim]`. Returns `[R, n, act_dim]`.
    pub fn act(&self, obs: Vec<f32>, n: usize, noise: Option<Vec<f32>>) -> Vec<f32> {
        let actor = self.actor.valid();
        let device = actor.trunk.layers[0].weight.val().device();
        let r = self.runs();
        let obs = tensor3(obs, [r, n, self.obs_dim], &device);
        let action = match noise {
            None => actor.forward(obs).0.tanh(),
            Some(eps) => self.sample_actions(obs, tensor3(eps, [r, n, self.act_dim], &device)),
        };
        to_vec(action)
    }

    /// [`Sac::act`]'s samples for `noise` `[R, n, act_dim]`, queued on the device and not read back: the
    /// training loop draws the next minibatch while the device finishes the last update and computes them
    /// (they come after it, on the same stream). Where the update replays a CUDA graph, the forward pass
    /// is one as well, recorded at the first call for `n` over the state that graph writes in place: one
    /// dispatch instead of the forward's ~20 ops, each launched by the host through burn's fusion (in an
    /// H100 walker step of 8.7 ms, reading the actions back took 2.2 ms where the device was done).
    pub fn act_queued(&mut self, obs: Vec<f32>, n: usize, noise: Vec<f32>) -> QueuedActions {
        #[cfg(feature = "cuda")]
        if let Some(q) = self.act_replayed(&obs, n, &noise) {
            return q;
        }
        let device = self.actor.trunk.layers[0].weight.val().device().inner();
        let r = self.runs();
        QueuedActions(self.sample_actions(tensor3(obs, [r, n, self.obs_dim], &device), tensor3(noise, [r, n, self.act_dim], &device)))
    }

    /// `tanh(μ + σ ε)` of the actor's `(μ, log σ)` at `obs`, off the autodiff graph.
    fn sample_actions(&self, obs: Tensor<3>, eps: Tensor<3>) -> Tensor<3> {
        let (mean, log_std) = self.actor.valid().forward(obs);
        squashed_action(mean, log_std, eps)
    }

    /// The actions of the recorded forward pass, recorded first where it is not yet; `None` where no
    /// update graph holds the state still, or the recording was refused (then never tried again).
    #[cfg(feature = "cuda")]
    fn act_replayed(&mut self, obs: &[f32], n: usize, noise: &[f32]) -> Option<QueuedActions> {
        let st = self.stable.as_ref()?;
        st.graph.as_ref()?;
        if st.act.as_ref().is_none_or(|a| a.n != n) {
            if self.act_graph_refused {
                return None;
            }
            let recorded = self.record_act(obs, n, noise);
            crate::stable::count_act_recording(recorded.is_ok());
            match recorded {
                Ok(a) => self.stable.as_mut()?.act = Some(a),
                Err(e) => {
                    eprintln!("sac: the policy's forward pass was not recorded as a CUDA graph ({e}); acting without one");
                    self.act_graph_refused = true;
                    return None;
                }
            }
        }
        let a = self.stable.as_mut()?.act.as_mut()?;
        a.write_input(obs.iter().chain(noise).copied().collect());
        a.graph.replay().unwrap_or_else(|e| panic!("sac: {e}"));
        // (a copy: the next replay writes the graph's output buffer again)
        Some(QueuedActions(crate::params::own_buffer(a.out.clone())))
    }

    /// Record the sampling forward pass for `n` environments a run over the actor's current buffers: warm-up
    /// runs fill the pools and fusion's caches, one run is recorded, and its first replay must give the
    /// actions the last warm-up gave for the same `obs` and `noise`, bit for bit.
    #[cfg(feature = "cuda")]
    fn record_act(&self, obs: &[f32], n: usize, noise: &[f32]) -> Result<crate::stable::ActGraph, String> {
        const WARMUPS: usize = 3;
        let (r, o, a) = (self.runs(), self.obs_dim, self.act_dim);
        let device = self.device.clone();
        let input = crate::stable::ActGraph::input_buffer(obs.iter().chain(noise).copied().collect(), &device);
        let run = |input: &Tensor<1>| {
            let x = input.clone().slice([0..r * n * o]).reshape([r, n, o]);
            let eps = input.clone().slice([r * n * o..r * n * (o + a)]).reshape([r, n, a]);
            self.sample_actions(x, eps)
        };
        qpa_kernels::graph::prepare(&device)?;
        // (the last warm-up's actions are the reference: fusion's kernels are the cached ones by then)
        let mut want = Vec::new();
        for _ in 0..WARMUPS {
            let out = run(&input);
            if let Err(e) = device.sync() {
                qpa_kernels::graph::abandon(&device);
                return Err(format!("a warm-up run failed: {e:?}"));
            }
            want = to_vec(out);
        }
        let (graph, out) = qpa_kernels::graph::record(&device, || run(&input))?;
        graph.replay()?;
        let got = to_vec(crate::params::own_buffer(out.clone()));
        if got != want {
            let d = got.iter().zip(&want).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
            return Err(format!("its replay's actions differ from the ops' by up to {d:e}"));
        }
        eprintln!("sac: the policy's forward pass is recorded as a CUDA graph ({n} environments a run)");
        Ok(crate::stable::ActGraph { n, input, graph, out })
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
        let prepared = self.prepare_update(batch, noise_next, noise_pi);
        self.run_update(prepared)
    }

    /// The first half of [`Sac::update`]: the minibatch and noise packed and queued for upload, behind what
    /// the device is still computing. [`Sac::run_update`] takes the update; no other update may be
    /// prepared in between (the stable inputs have one buffer).
    pub fn prepare_update(&mut self, batch: &Batch, noise_next: Vec<f32>, noise_pi: Vec<f32>) -> PreparedUpdate {
        let (r, b) = (batch.runs, batch.batch);
        assert_eq!(r, self.runs(), "batch has {r} runs, the learner {}", self.runs());
        self.prepared += 1;
        if self.next_update_way() == UpdateWay::Stable {
            let packing = Packing { runs: r, batch: b, obs: self.obs_dim, act: self.act_dim };
            let inputs = packing.pack_inputs(batch, &noise_next, &noise_pi);
            if self.stable.as_ref().is_none_or(|s| s.packing != packing) {
                // (a recording moves the state into buffers of its own itself, keeping the old ones to fall back on)
                if !self.records_graph() {
                    self.own_state();
                }
                self.stable = Some(StableBuffers::new(packing, &self.device));
            }
            self.stable.as_mut().expect("stable buffers were just made").write_inputs(inputs);
            return PreparedUpdate { id: self.prepared, eager: None };
        }
        // (the eager step replaces the networks' tensors: a graph recorded over the old ones is stale)
        self.stable = None;
        phase("upload batch", &self.device);
        let x = Inputs::upload(batch, noise_next, noise_pi, self.obs_dim, self.act_dim, &self.device);
        PreparedUpdate { id: self.prepared, eager: Some(x) }
    }

    /// The update [`Sac::prepare_update`] prepared, queued on the device.
    pub fn run_update(&mut self, prepared: PreparedUpdate) -> UpdateMetrics {
        assert_eq!(prepared.id, self.prepared, "sac: an update run after another was prepared (prepare one, run it, then the next)");
        match prepared.eager {
            Some(x) => {
                self.stable = None;
                self.eager_step(x)
            }
            None => self.update_stable(),
        }
    }

    /// The eager update on `x`: the actor and the target's averaging on their own schedules.
    fn eager_step(&mut self, x: Inputs) -> UpdateMetrics {
        let apply = Apply::Eager {
            actor: self.updates.is_multiple_of(self.cfg.actor_update_freq),
            target: self.updates.is_multiple_of(self.cfg.critic_target_update_freq),
        };
        let metrics = self.step(x, &apply);
        self.updates += 1;
        metrics
    }

    /// The update on stable buffers (see [`crate::stable`]): on a CUDA device the first one records the
    /// graph, and every one replays it.
    fn update_stable(&mut self) -> UpdateMetrics {
        let mut st = self.stable.take().expect("sac: the stable buffers of a prepared update were dropped before it ran");
        let packing = st.packing;
        #[cfg(feature = "cuda")]
        if self.records_graph() && st.graph.is_none() {
            if let Err(e) = self.record(&mut st) {
                // the learner is as it was before the attempt: take this update, and the rest, eagerly
                eprintln!("sac: the update's CUDA graph was not recorded ({e}); updating without one");
                self.way = UpdateWay::Eager;
                return self.eager_step(st.packing.inputs(&st.inputs));
            }
        }
        let coef = self.advance_coefficients(&packing);
        st.write_coefficients(coef);
        let metrics = self.stable_step(&st);
        self.stable = Some(st);
        self.updates += 1;
        metrics
    }

    /// Whether the stable update records a CUDA graph on this learner's device.
    fn records_graph(&self) -> bool {
        #[cfg(feature = "cuda")]
        return qpa_kernels::graph::runs_on(&self.device);
        #[cfg(not(feature = "cuda"))]
        false
    }

    /// The step on `st`'s buffers: its graph replayed where it has one, else the step's ops run.
    fn stable_step(&mut self, st: &StableBuffers) -> UpdateMetrics {
        #[cfg(feature = "cuda")]
        if let Some((graph, out)) = &st.graph {
            // (the state is in this learner's networks and optimizers, the inputs and coefficients in `st`,
            // written from this thread, the metrics in `out`)
            graph.replay().unwrap_or_else(|e| panic!("sac: {e}"));
            return unpack_metrics(crate::params::own_buffer(out.clone()), st.packing.runs);
        }
        self.step_on(st)
    }

    /// [`Sac::step`] on `st`'s buffers, its ops run as they come (or recorded, inside a capture).
    fn step_on(&mut self, st: &StableBuffers) -> UpdateMetrics {
        self.step(st.packing.inputs(&st.inputs), &Apply::Stable(&st.packing.coefficients(&st.coef)))
    }

    /// The networks and moments in buffers of their own, so that writing one in place writes nothing else
    /// (a fresh target critic shares the critic's buffers).
    fn own_state(&mut self) {
        self.actor = own_buffers(self.actor.clone());
        self.critic = own_buffers(self.critic.clone());
        self.critic_target = own_buffers(self.critic_target.clone());
        self.temperature = own_buffers(self.temperature.clone());
        for opt in [&mut self.actor_opt, &mut self.critic_opt, &mut self.temperature_opt] {
            opt.own_buffers();
        }
    }

    /// Record the stable update into `st`'s graph: idle warm-up steps (every coefficient row sitting out,
    /// so they change nothing) fill the pools and the fusion caches, then one step is recorded. On an
    /// error the learner is restored to what it was (a refused recording leaves the buffers it would have
    /// written unreadable), and `st` holds no graph.
    #[cfg(feature = "cuda")]
    fn record(&mut self, st: &mut StableBuffers) -> Result<(), String> {
        /// burn-tensor's `capture` warms up three times: fusion builds its kernels at the first run and
        /// takes the cached path from the second.
        const WARMUPS: usize = 3;
        let saved = (self.actor.clone(), self.critic.clone(), self.critic_target.clone(), self.temperature.clone());
        let saved_opts = (self.actor_opt.clone(), self.critic_opt.clone(), self.temperature_opt.clone());
        // (the copies the graph will write: `saved` keeps the buffers before them, which it never touches)
        self.own_state();
        let device = self.device.clone();
        let attempt = (|| {
            qpa_kernels::graph::prepare(&device)?;
            st.write_coefficients(st.packing.idle_coefficients());
            for _ in 0..WARMUPS {
                let out = self.stable_step_packed(st);
                if let Err(e) = device.sync() {
                    qpa_kernels::graph::abandon(&device);
                    return Err(format!("a warm-up step failed: {e:?}"));
                }
                drop(out);
            }
            qpa_kernels::graph::record(&device, || self.stable_step_packed(st))
        })();
        crate::stable::count_recording(attempt.is_ok());
        match attempt {
            Ok(g) => {
                st.graph = Some(g);
                Ok(())
            }
            Err(e) => {
                (self.actor, self.critic, self.critic_target, self.temperature) = saved;
                (self.actor_opt, self.critic_opt, self.temperature_opt) = saved_opts;
                Err(e)
            }
        }
    }

    /// [`Sac::step`] on `st`'s buffers with its metrics in one `[6 R]` tensor (a graph's single output).
    #[cfg(feature = "cuda")]
    fn stable_step_packed(&mut self, st: &StableBuffers) -> Tensor<1> {
        let m = self.step_on(st);
        let all = |t: Option<Tensor<1>>| t.expect("a stable step steps the actor");
        Tensor::cat(vec![m.critic_loss, all(m.actor_loss), all(m.alpha_loss), m.alpha_value, all(m.actor_entropy), m.batch_reward], 0)
            .inner()
    }

    /// Count one step of every optimizer and give the step's packed coefficients.
    fn advance_coefficients(&mut self, packing: &Packing) -> Vec<f32> {
        let r = self.runs();
        let critic = self.critic_opt.advance(&vec![true; 2 * r]);
        let actor = self.actor_opt.advance(&vec![true; r]);
        let temperature = if self.cfg.learnable_temperature {
            self.temperature_opt.advance(&vec![true; r])
        } else {
            AdamCoefficients { lr_t: vec![0.0; r], eps_t: vec![1.0; r], mask: vec![0.0; r] }
        };
        let average = self.updates.is_multiple_of(self.cfg.critic_target_update_freq);
        packing.pack_coefficients(&critic, &actor, &temperature, polyak_coefficients(self.cfg.critic_tau, average))
    }

    /// The update's arithmetic: critic step, then actor and α step on the updated critic, then Polyak
    /// averaging of the target critics (pytorch_sac's `SACAgent.update`).
    fn step(&mut self, x: Inputs, apply: &Apply) -> UpdateMetrics {
        let Inputs { obs, act, reward, next_obs, not_done, eps_next, eps_pi } = x;
        let r = self.runs();
        let d = &self.device.clone();
        let (step_actor, stable) = match apply {
            Apply::Eager { actor, .. } => (*actor, None),
            Apply::Stable(c) => (true, Some(*c)),
        };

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
        self.critic = match stable {
            None => adam_step(&mut self.critic_opt, self.critic.clone(), grads, &vec![true; 2 * r], scale, clip, r),
            Some(c) => {
                let fence = last_gradient(&grads, &self.critic.twin);
                stable_adam_step(&mut self.critic_opt, self.critic.clone(), grads, &c.critic, scale, clip, r, &fence)
            }
        };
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
        if step_actor {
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
            // (the actor's first-layer gradient comes after every read of the actor's and the temperature's
            // parameters in this phase: the stable steps' fence)
            let fence = stable.map(|_| last_gradient(&actor_grads, &self.actor.trunk));
            self.actor = match (stable, &fence) {
                (Some(c), Some(fence)) => {
                    stable_adam_step(&mut self.actor_opt, self.actor.clone(), actor_grads, &c.actor, scale, clip, r, fence)
                }
                _ => adam_step(&mut self.actor_opt, self.actor.clone(), actor_grads, &all, scale, clip, r),
            };
            if self.cfg.learnable_temperature {
                let t_grads = GradientsParams::from_module(&mut raw, &self.temperature);
                self.temperature = match (stable, &fence) {
                    (Some(c), Some(fence)) => {
                        stable_adam_step(&mut self.temperature_opt, self.temperature.clone(), t_grads, &c.temperature, scale, 0.0, r, fence)
                    }
                    _ => adam_step(&mut self.temperature_opt, self.temperature.clone(), t_grads, &all, scale, 0.0, r),
                };
            }
            metrics.actor_loss = Some(a_loss.detach());
            metrics.alpha_loss = Some(t_loss.detach());
            metrics.actor_entropy = Some(pi.log_prob.detach().mean_dims(&[1, 2]).flatten(0, 2).neg());
        }

        match apply {
            Apply::Eager { target: true, .. } => {
                phase("target critic: Polyak average", d);
                self.critic_target = polyak_update(self.critic_target.clone(), &self.critic, self.cfg.critic_tau);
            }
            Apply::Eager { target: false, .. } => {}
            Apply::Stable(c) => {
                phase("target critic: Polyak average", d);
                self.critic_target = polyak_stable(self.critic_target.clone(), &self.critic, &c.polyak);
            }
        }
        phase("metrics (the caller's read-back)", d);
        metrics
    }
}

/// The metrics packed by a stable step (`[6 R]`, in a buffer of the caller's) as [`UpdateMetrics`].
#[cfg(feature = "cuda")]
fn unpack_metrics(packed: Tensor<1>, r: usize) -> UpdateMetrics {
    let part = |i: usize| Tensor::from_inner(packed.clone().slice([i * r..(i + 1) * r]));
    UpdateMetrics {
        critic_loss: part(0),
        actor_loss: Some(part(1)),
        alpha_loss: Some(part(2)),
        alpha_value: part(3),
        actor_entropy: Some(part(4)),
        batch_reward: part(5),
    }
}

/// [`adam_step`] with the step's coefficients on the device ([`MaskedAdam::step_stable`]).
#[allow(clippy::too_many_arguments)]
fn stable_adam_step<M: burn::module::Module>(
    opt: &mut MaskedAdam,
    module: M,
    grads: GradientsParams,
    rows: &Tensor<2>,
    scale: f64,
    clip: f64,
    runs: usize,
    fence: &Tensor<3>,
) -> M {
    if clip > 0.0 {
        let grads = clip_grad_norm_per_run(&module, unscale(&module, grads, scale), runs, clip);
        opt.step_stable(module, grads, rows, 1.0, fence)
    } else {
        opt.step_stable(module, grads, rows, scale, fence)
    }
}

/// The gradient of `mlp`'s first layer weight: the one a backward pass computes last, after every product
/// that reads a later layer's weight.
fn last_gradient(grads: &GradientsParams, mlp: &BatchedMlp) -> Tensor<3> {
    grads.get::<3>(mlp.layers[0].weight.id).expect("the first layer's weight has a gradient")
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
        self.stable = None;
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
        self.stable = None;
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
    use crate::stable::UpdateWay;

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
    fn the_stable_update_matches_the_eager_update_bit_for_bit() {
        // (the stable way without a graph: the CPU runs the captured update's ops, coefficients read from
        // the device, the target averaged at every update with (1, 0) where it should not move)
        let (cfg, batch) = tiny();
        let device = Device::flex().autodiff();
        for clip in [0.0, 0.5] {
            let cfg = SacConfig { grad_clip_norm: clip, ..cfg.clone() };
            let mut eager = Sac::new(&cfg, 2, 1, &[0, 1], &device);
            let mut stable = Sac::new(&cfg, 2, 1, &[0, 1], &device);
            assert_eq!(eager.next_update_way(), UpdateWay::Eager, "a learner off CUDA updates eagerly by default");
            stable.set_update_way(UpdateWay::Stable);
            // the first update makes the moments, eagerly; the stable buffers take over from the second
            assert_eq!(stable.next_update_way(), UpdateWay::Eager);
            for u in 0..5 {
                let noise = |k: f32| (0..8).map(|i| ((i as f32 + k) * 0.37 + u as f32).sin()).collect::<Vec<f32>>();
                let a = eager.update(&batch, noise(0.0), noise(1.0)).to_host();
                let b = stable.update(&batch, noise(0.0), noise(1.0)).to_host();
                assert_eq!(a, b, "update {u}, clip {clip}");
                assert_eq!(stable.next_update_way(), UpdateWay::Stable);
                assert_eq!(eager.snapshot(), stable.snapshot(), "update {u}, clip {clip}");
            }
            assert!(!stable.replays_graph(), "no graph off CUDA");
        }
    }

    #[test]
    fn acting_and_updating_in_overlapped_halves_matches_one_call_each() {
        // the training loop's order: actions queued, the next update prepared, the actions read, the
        // update run; against act, then update, on a twin learner, each way
        let (cfg, batch) = tiny();
        let device = Device::flex().autodiff();
        for way in [UpdateWay::Eager, UpdateWay::Stable] {
            let mut whole = Sac::new(&cfg, 2, 1, &[0, 1], &device);
            let mut halves = Sac::new(&cfg, 2, 1, &[0, 1], &device);
            whole.set_update_way(way);
            halves.set_update_way(way);
            for u in 0..4 {
                let noise = |k: f32| (0..8).map(|i| ((i as f32 + k) * 0.37 + u as f32).sin()).collect::<Vec<f32>>();
                let obs: Vec<f32> = (0..4).map(|i| (i as f32 + u as f32).cos()).collect();
                let eps: Vec<f32> = noise(2.0)[..2].to_vec();
                let a = whole.act(obs.clone(), 1, Some(eps.clone()));
                let ma = whole.update(&batch, noise(0.0), noise(1.0)).to_host();
                let queued = halves.act_queued(obs, 1, eps);
                let prepared = halves.prepare_update(&batch, noise(0.0), noise(1.0));
                assert_eq!(a, queued.read(), "{way:?}, update {u}: the actions");
                let mb = halves.run_update(prepared).to_host();
                assert_eq!(ma, mb, "{way:?}, update {u}: the metrics");
                assert_eq!(whole.snapshot(), halves.snapshot(), "{way:?}, update {u}: the state");
            }
        }
    }

    #[test]
    #[should_panic(expected = "an update run after another was prepared")]
    fn running_an_update_prepared_before_the_latest_one_panics() {
        let (cfg, batch) = tiny();
        let mut sac = Sac::new(&cfg, 2, 1, &[0, 1], &Device::flex().autodiff());
        let older = sac.prepare_update(&batch, vec![0.1; 8], vec![0.2; 8]);
        let _newer = sac.prepare_update(&batch, vec![0.3; 8], vec![0.4; 8]);
        sac.run_update(older);
    }

    #[test]
    fn an_actor_that_skips_updates_keeps_the_eager_update() {
        let (cfg, batch) = tiny();
        let device = Device::flex().autodiff();
        let mut sac = Sac::new(&SacConfig { actor_update_freq: 2, ..cfg }, 2, 1, &[0, 1], &device);
        sac.set_update_way(UpdateWay::Stable);
        for _ in 0..3 {
            sac.update(&batch, vec![0.1; 8], vec![0.2; 8]);
            assert_eq!(sac.next_update_way(), UpdateWay::Eager);
        }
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
