//! PrefPPO's training loop (B-Pref's `train_PrefPPO.py` on stable-baselines3's `PPO_REWARD`): one group of
//! runs, each with `run.envs_per_run` environments, collecting `ppo.n_steps` steps per environment before
//! every PPO update. The preference sessions are [`crate::feedback`]'s, shared with the SAC methods.
//!
//! Schedule, as the reference: rollouts that start before `ppo.unsup_steps` are rewarded by the kNN state
//! entropy (divided by its running std) and trained for `ppo.unsup_epochs` passes; the next rollout starts
//! with the first (uniform) session and a fresh value head. After that the agent's reward is r̂ at the time
//! of the step (an on-policy rollout is never relabelled), and a session follows any step that ends an
//! episode once `query.every` steps have passed since the last one, while budget is left. The clip range
//! decays linearly to 0 over `ppo.clip_decay_steps` (default `run.total_steps`). Observations are
//! normalised for the networks only: the reward model and the query buffer see the raw ones (B-Pref feeds
//! its reward model the normalised observations, whose statistics drift under it; the SAC methods here use
//! raw observations too). Evaluation is the deterministic (mean) policy, as for the SAC methods.
//! `train.csv` keeps the SAC columns: `critic_loss`, `actor_loss` and `actor_entropy` hold the value loss,
//! the policy-gradient loss and the policy's entropy at the last minibatch, `batch_reward` the mean reward
//! of the last rollout.

use std::path::PathBuf;
use std::time::Instant;

use crate::error::{Context, Result};
use burn::tensor::Device;
use indicatif::ProgressBar;
use rand::seq::SliceRandom;

use qpa_core::config::{Config, RunPlan};
use qpa_env::{BatchEnv, EnvSpec, StepResult};
use qpa_learn::PolicyLogProb;
use qpa_learn::entropy::{RunningStd, knn_distance};
use qpa_learn::ppo::{Acted, Minibatch, Ppo, gae};

use crate::checkpoint::CheckpointSpec;
use crate::envs::make_envs;
use crate::eval::evaluate;
use crate::feedback::Feedback;
use crate::noise::normals;
use crate::options::TrainOptions;
use crate::progress::{Timing, close, progress_bar, report};
use crate::runs::{RunLogs, RunSummary};
use crate::stop::{self, Signal, Stopped};

mod state;

pub use state::{ObsNorm, PpoCheckpoint, PpoCheckpointParts, PpoLoopState, PpoRollout, UpdateProgress};

/// Train a group of PrefPPO runs that share a batch key, each writing into its own directory: from the
/// checkpoint `opts.checkpoint` names where `opts.resume` and it exists, else from the start.
///
/// A stop request is honoured at the next environment step or minibatch. Between rollouts the checkpoint
/// is the loop's state; inside one it also keeps the rollout so far and, once its update has begun, the
/// update's progress ([`PpoRollout`]), and the resume goes on from there. (One rollout and its passes can
/// take minutes: B-Pref's walker preset is 16,000 steps a run and then 250 minibatches a pass, 50 passes
/// while pretraining and 20 after.)
pub fn train_group(plans: &[RunPlan], dirs: &[PathBuf], device: &Device, opts: &TrainOptions) -> Result<Vec<RunSummary>> {
    let mut g = match &opts.checkpoint {
        Some(c) if opts.resume && c.path.exists() => {
            let ck = PpoCheckpoint::load(&c.path, &plans.iter().map(|p| p.dir_name()).collect::<Vec<_>>())?;
            PpoGroup::resume(plans, dirs, device, opts, ck)?
        }
        _ => PpoGroup::new(plans, dirs, device, opts)?,
    };
    let (total, e) = (g.cfg.run.total_steps, g.cfg.run.envs_per_run);
    let bar = progress_bar(opts.progress, total, plans.len());
    while !g.done() {
        if g.rollout.is_none() {
            // between rollouts: at once on SIGINT/SIGTERM a checkpoint and stop, else one every `every` steps
            if let Some(signal) = stop::requested() {
                return Err(g.stopped(signal, &bar));
            }
            g.checkpoint_if_due()?;
            g.start_rollout()?;
        }
        while g.collecting() {
            if let Some(signal) = stop::requested() {
                return Err(g.stopped(signal, &bar));
            }
            g.rollout_step()?;
            g.evaluate_if_due()?;
            let steps = g.state.steps;
            report(opts, steps, e, total, || g.timing().line());
            bar.set_position(steps.min(total));
            if g.done() {
                return g.finish(&bar);
            }
        }
        // advantages, then `epochs` passes of per-run shuffled minibatches
        g.prepare_update();
        while g.next_minibatch() {
            if let Some(signal) = stop::requested() {
                return Err(g.stopped(signal, &bar));
            }
            g.minibatch_update();
        }
        g.end_update()?;
    }
    g.finish(&bar)
}

/// A group of PrefPPO runs that trains as one batch.
pub struct PpoGroup {
    cfg: Config,
    names: Vec<String>,
    spec: EnvSpec,
    env: Box<dyn BatchEnv>,
    eval_env: Box<dyn BatchEnv>,
    ppo: Ppo,
    feedback: Feedback,
    state: PpoLoopState,
    /// The rollout under way (`None` between rollouts).
    rollout: Option<PpoRollout>,
    logs: RunLogs,
    device: Device,
    checkpoint: Option<CheckpointSpec>,
    next_checkpoint: u64,
    loss_trace: Option<Vec<Vec<[f32; 2]>>>,
    last_row: Vec<Instant>,
    timing: Timing,
    started: Instant,
    steps_from: u64,
}

impl PpoGroup {
    /// A group that starts from the beginning.
    pub fn new(plans: &[RunPlan], dirs: &[PathBuf], device: &Device, opts: &TrainOptions) -> Result<Self> {
        Self::build(plans, dirs, device, opts, None)
    }

    /// A group that goes on from its checkpoint `ck`, inside the rollout it was in, if any.
    pub fn resume(plans: &[RunPlan], dirs: &[PathBuf], device: &Device, opts: &TrainOptions, ck: PpoCheckpoint) -> Result<Self> {
        Self::build(plans, dirs, device, opts, Some(ck))
    }

    fn build(plans: &[RunPlan], dirs: &[PathBuf], device: &Device, opts: &TrainOptions, ck: Option<PpoCheckpoint>) -> Result<Self> {
        assert!(!plans.is_empty() && plans.len() == dirs.len());
        let cfg = plans[0].config.clone();
        let (runs, e) = (plans.len(), cfg.run.envs_per_run);
        let seeds: Vec<u64> = plans.iter().map(|p| p.seed).collect();
        let (mut env, mut eval_env) = make_envs(&cfg, &seeds)?;
        let spec = env.spec().clone();
        let (o, a) = (spec.obs_dim, spec.act_dim);
        let mut ppo = Ppo::new(&cfg.ppo, o, a, &seeds, device);
        if opts.checkpoint.is_some() {
            // find out now, not at the first checkpoint hours later
            env.save_state().with_context(|| {
                format!("`qpa sweep` checkpoints every group, and {} cannot be saved: train it with `qpa train`", cfg.run.task)
            })?;
        }
        let logs = RunLogs::open(dirs, &seeds, &spec.eval_columns(), ck.as_ref().map(|ck| &ck.state.records))?;
        let mut state = PpoLoopState::new(&cfg, &seeds, o, env.reset());
        let (feedback, rollout) = match ck {
            None => (Feedback::new(plans, dirs, o, a, spec.episode_len, device)?, None),
            Some(ck) => {
                ppo.restore(ck.ppo)?;
                env.load_state(&ck.env)?;
                eval_env.load_state(&ck.eval_env)?;
                state = ck.state;
                match &ck.rollout {
                    Some(ro) => eprintln!("resumed {runs} runs at step {}, {}", state.steps, ro.position(&cfg.ppo)),
                    None => eprintln!("resumed {runs} runs at step {}", state.steps),
                }
                (Feedback::resumed(plans, dirs, o, a, spec.episode_len, device, ck.prefs)?, ck.rollout)
            }
        };
        // periodic checkpoints fall between rollouts: counted from the rollout's start when resumed inside one
        let every = opts.checkpoint.as_ref().map_or(0, |c| c.every);
        let rollout_start = state.steps - rollout.as_ref().map_or(0, |ro| (ro.t * e) as u64);
        Ok(PpoGroup {
            names: plans.iter().map(|p| p.dir_name()).collect(),
            device: device.clone(),
            checkpoint: opts.checkpoint.clone(),
            next_checkpoint: rollout_start.checked_div(every).map_or(u64::MAX, |k| (k + 1) * every),
            loss_trace: opts.trace_losses.then(|| vec![vec![]; runs]),
            last_row: vec![Instant::now(); runs],
            timing: Timing::default(),
            started: Instant::now(),
            steps_from: state.steps,
            cfg,
            spec,
            env,
            eval_env,
            ppo,
            feedback,
            state,
            rollout,
            logs,
        })
    }

    /// Whether every step is taken.
    pub fn done(&self) -> bool {
        self.state.steps >= self.cfg.run.total_steps
    }

    /// Whether the rollout under way has steps left to collect.
    pub fn collecting(&self) -> bool {
        self.rollout.as_ref().is_some_and(|ro| ro.t < self.cfg.ppo.n_steps)
    }

    /// The loop's timing so far.
    pub fn timing(&self) -> Timing {
        self.timing.so_far(self.started, self.state.steps - self.steps_from)
    }

    /// Between rollouts, a checkpoint every `every` steps (a sweep).
    pub fn checkpoint_if_due(&mut self) -> Result<()> {
        if self.checkpoint.is_none() || self.state.steps < self.next_checkpoint {
            return Ok(());
        }
        self.save()?;
        let every = self.checkpoint.as_ref().map_or(0, |c| c.every);
        while self.next_checkpoint <= self.state.steps {
            self.next_checkpoint += every;
        }
        Ok(())
    }

    /// A new rollout; the first one after `ppo.unsup_steps` of pretraining begins with the first (uniform)
    /// session and a fresh value head.
    pub fn start_rollout(&mut self) -> Result<()> {
        let (p, s) = (&self.cfg.ppo, &mut self.state);
        if !s.first_done && p.unsup_steps > 0 && s.steps >= p.unsup_steps {
            let t0 = Instant::now();
            let diverged = self.feedback.session_with(s.steps, true, &Normalized(&self.ppo, &s.norm), None)?;
            self.logs.stop_runs(&mut s.records, diverged)?;
            (s.first_done, s.last_session) = (true, s.steps);
            self.ppo.reset_value();
            self.timing.sessions += t0.elapsed().as_secs_f64();
        }
        let rows = p.n_steps * self.names.len() * self.cfg.run.envs_per_run;
        self.rollout = Some(PpoRollout::new(s.steps < p.unsup_steps, rows, self.spec.obs_dim, self.spec.act_dim));
        Ok(())
    }

    /// One step of the rollout: act, step the environments, the agent's reward (the state entropy while
    /// pretraining, else r̂), the transitions recorded, a session where an episode ended and one is due.
    pub fn rollout_step(&mut self) -> Result<()> {
        let (p, e) = (&self.cfg.ppo, self.cfg.run.envs_per_run);
        let ro = self.rollout.as_mut().expect("a rollout is under way");
        // gSDE keeps its exploration matrices for `sde_freq` steps; plain Gaussian noise is fresh each step
        if !p.use_sde || ro.t.is_multiple_of(p.sde_freq) {
            ro.noise = normals(&mut self.state.act_rngs, e * self.ppo.noise_per_env());
        }
        let (nobs, acted, clipped) = self.act()?;
        let res = self.env_step(&clipped)?;
        let reward = self.agent_reward(&clipped);
        let any_done = self.store(&clipped, &reward, &res)?;
        let (ro, s) = (self.rollout.as_mut().expect("a rollout is under way"), &mut self.state);
        let n = self.names.len() * e;
        ro.obs.extend_from_slice(&nobs);
        ro.act.extend_from_slice(&acted.action);
        ro.rew.extend_from_slice(&reward);
        ro.val.extend_from_slice(&acted.value);
        ro.logp.extend_from_slice(&acted.log_prob);
        ro.done.extend((0..n).map(|i| res.terminated[i] || res.truncated[i] || res.diverged(i)));
        ro.t += 1;
        s.raw = res.obs;
        s.norm.update(&s.raw, e);
        self.sessions_if_due(any_done)
    }

    /// Every `run.eval_every` steps and at the end: every run's deterministic episodes, a row of its
    /// `eval.csv`.
    pub fn evaluate_if_due(&mut self) -> Result<()> {
        let (steps, total) = (self.state.steps, self.cfg.run.total_steps);
        if steps < self.state.next_eval && steps < total {
            return Ok(());
        }
        let t0 = Instant::now();
        let (n, runs) = (self.cfg.run.eval_episodes, self.names.len());
        let (ppo, norm) = (&self.ppo, &self.state.norm);
        let results = evaluate(self.eval_env.as_mut(), &self.spec, n, runs, |o| {
            ppo.act(norm.normalize(&o, n), n, None).action.iter().map(|x| x.clamp(-1.0, 1.0)).collect()
        })?;
        let s = &mut self.state;
        self.logs.evaluation(&mut s.records, results, steps, &s.episodes, &self.feedback.budgets, &self.spec)?;
        while s.next_eval <= steps {
            s.next_eval += self.cfg.run.eval_every;
        }
        self.timing.eval += t0.elapsed().as_secs_f64();
        Ok(())
    }

    /// The rollout's advantages, returns and clip range, and the reward it logs (once: a resumed update
    /// has them).
    pub fn prepare_update(&mut self) {
        let t0 = Instant::now();
        let (p, s, e) = (&self.cfg.ppo, &mut self.state, self.cfg.run.envs_per_run);
        let ro = self.rollout.as_mut().expect("a rollout is under way");
        if ro.update.is_none() {
            let (runs, t_len) = (self.names.len(), p.n_steps);
            let n = runs * e;
            let last_values = self.ppo.values(s.norm.normalize(&s.raw, e), e);
            let (adv, ret) = gae(&ro.rew, &ro.val, &ro.done, &last_values, n, p.gamma, p.gae_lambda);
            for r in 0..runs {
                let sum: f64 = (0..t_len).flat_map(|t| (0..e).map(move |k| t * n + r * e + k)).map(|j| ro.rew[j] as f64).sum();
                s.batch_reward[r] = (sum / (t_len * e) as f64) as f32;
            }
            let clip = clip_range(p.clip_init, p.clip_decay_steps, self.cfg.run.total_steps, s.steps);
            ro.update = Some(UpdateProgress { adv, ret, clip, epoch: 0, start: 0, perms: Vec::new() });
        }
        self.timing.updates += t0.elapsed().as_secs_f64();
    }

    /// Whether the update has a minibatch left; a pass begins by drawing every run's shuffle of the rows.
    pub fn next_minibatch(&mut self) -> bool {
        let p = &self.cfg.ppo;
        let ro = self.rollout.as_mut().expect("a rollout is under way");
        let epochs = if ro.unsup { p.unsup_epochs } else { p.n_epochs };
        let u = ro.update.as_mut().expect("prepared");
        if u.epoch == epochs {
            return false;
        }
        if u.perms.is_empty() {
            let rows = p.n_steps * self.cfg.run.envs_per_run;
            u.perms = self
                .state
                .mb_rngs
                .iter_mut()
                .map(|rng| {
                    let mut v: Vec<usize> = (0..rows).collect();
                    v.shuffle(rng);
                    v
                })
                .collect();
        }
        true
    }

    /// One PPO update on the next minibatch of every run.
    pub fn minibatch_update(&mut self) {
        let t0 = Instant::now();
        let (e, o, a) = (self.cfg.run.envs_per_run, self.spec.obs_dim, self.spec.act_dim);
        let (runs, rows) = (self.names.len(), self.cfg.ppo.n_steps * e);
        let n = runs * e;
        let ro = self.rollout.as_mut().expect("a rollout is under way");
        let u = ro.update.as_mut().expect("prepared");
        let size = self.cfg.ppo.batch_size.min(rows - u.start);
        let mut mb = Minibatch {
            batch: size,
            obs: Vec::with_capacity(runs * size * o),
            act: Vec::with_capacity(runs * size * a),
            old_log_prob: Vec::with_capacity(runs * size),
            advantages: Vec::with_capacity(runs * size),
            returns: Vec::with_capacity(runs * size),
        };
        for (r, perm) in u.perms.iter().enumerate() {
            for &idx in &perm[u.start..u.start + size] {
                // rollout row of run r's transition idx = (t, k)
                let j = (idx / e) * n + r * e + idx % e;
                mb.obs.extend_from_slice(&ro.obs[j * o..(j + 1) * o]);
                mb.act.extend_from_slice(&ro.act[j * a..(j + 1) * a]);
                mb.old_log_prob.push(ro.logp[j]);
                mb.advantages.push(u.adv[j]);
                mb.returns.push(u.ret[j]);
            }
        }
        let m = self.ppo.update(&mb, u.clip);
        if let Some(trace) = self.loss_trace.as_mut() {
            for (r, t) in trace.iter_mut().enumerate() {
                t.push([m.value_loss[r], m.policy_loss[r]]);
            }
        }
        self.state.last = Some(m);
        u.start += size;
        if u.start == rows {
            (u.epoch, u.start) = (u.epoch + 1, 0);
            u.perms.clear();
        }
        self.timing.updates += t0.elapsed().as_secs_f64();
    }

    /// The update is over: every run whose last update produced a non-finite loss stops; the rollout ends.
    pub fn end_update(&mut self) -> Result<()> {
        let s = &mut self.state;
        if let Some(m) = &s.last {
            let checks = [("value_loss", &m.value_loss[..]), ("policy_loss", &m.policy_loss[..])];
            self.logs.stop_non_finite(&mut s.records, &checks, s.steps)?;
        }
        self.rollout = None;
        Ok(())
    }

    /// The error the group ends with on a stop request: its checkpoint (in a sweep) written with the
    /// rollout under way, the progress bar cleared and every log flushed.
    pub fn stopped(&mut self, signal: Signal, bar: &ProgressBar) -> crate::error::TrainError {
        if let Some(ro) = &self.rollout {
            eprintln!("{}", ro.position(&self.cfg.ppo));
        }
        if self.checkpoint.is_some()
            && let Err(e) = self.save()
        {
            return e;
        }
        if let Err(e) = close(bar, &mut self.logs) {
            return e;
        }
        let checkpoint = self.checkpoint.as_ref().map(|c| c.path.clone());
        Stopped { signal, step: Some(self.state.steps), checkpoint, labelling: false }.into()
    }

    /// The end of the loop: logs flushed, what every run leaves besides its files.
    pub fn finish(mut self, bar: &ProgressBar) -> Result<Vec<RunSummary>> {
        close(bar, &mut self.logs)?;
        let mut out = self.logs.summaries(&self.state.records, &self.timing(), None);
        for (r, s) in out.iter_mut().enumerate() {
            s.loss_trace = self.loss_trace.as_mut().map(|t| std::mem::take(&mut t[r])).unwrap_or_default();
        }
        Ok(out)
    }

    /// The checkpoint of this moment, with the rollout under way.
    fn save(&mut self) -> Result<()> {
        let path = self.checkpoint.as_ref().map(|c| c.path.clone()).expect("a checkpointing group");
        self.logs.record_lengths(&mut self.state.records)?;
        let (ppo, env, eval_env) = (self.ppo.snapshot(), self.env.save_state()?, self.eval_env.save_state()?);
        let prefs = self.feedback.snapshot()?;
        let parts = PpoCheckpointParts {
            runs: &self.names,
            state: &self.state,
            ppo: &ppo,
            env: &env,
            eval_env: &eval_env,
            prefs: &prefs,
            rollout: self.rollout.as_ref(),
        };
        PpoCheckpoint::save(&parts, &path)
    }

    /// The policy's actions for the current observations: `(normalised observations, what the policy gave,
    /// the actions clipped to [-1, 1])`. A run whose action is not finite stops.
    fn act(&mut self) -> Result<(Vec<f32>, Acted, Vec<f32>)> {
        let t0 = Instant::now();
        let (s, e) = (&mut self.state, self.cfg.run.envs_per_run);
        let ro = self.rollout.as_ref().expect("a rollout is under way");
        let nobs = s.norm.normalize(&s.raw, e);
        let acted = self.ppo.act(nobs.clone(), e, Some(&ro.noise));
        let mut clipped: Vec<f32> = acted.action.iter().map(|x| x.clamp(-1.0, 1.0)).collect();
        self.logs.contain_non_finite_actions(&mut s.records, &mut clipped, e * self.spec.act_dim, s.steps)?;
        self.timing.act += t0.elapsed().as_secs_f64();
        Ok((nobs, acted, clipped))
    }

    /// Every run's environments take `actions`; the steps are counted.
    fn env_step(&mut self, actions: &[f32]) -> Result<StepResult> {
        let t0 = Instant::now();
        let res = self.env.step(actions)?;
        self.state.steps += self.cfg.run.envs_per_run as u64;
        self.timing.env += t0.elapsed().as_secs_f64();
        Ok(res)
    }

    /// The agent's reward of this step's transitions `[R·E]`: the state entropy in a pretraining rollout,
    /// else r̂ (counted as update work, as in the SAC loop).
    fn agent_reward(&mut self, actions: &[f32]) -> Vec<f32> {
        let t0 = Instant::now();
        let s = &mut self.state;
        let (runs, e, o) = (self.names.len(), self.cfg.run.envs_per_run, self.spec.obs_dim);
        let reward = if self.rollout.as_ref().is_some_and(|ro| ro.unsup) {
            state_entropy(&s.raw, &mut s.unsup_obs, &mut s.ent_std, runs, e, o, self.cfg.pebble.knn_k, &self.device)
        } else {
            self.feedback.predict_step(&s.raw, actions).0
        };
        self.timing.updates += t0.elapsed().as_secs_f64();
        reward
    }

    /// Every environment's transition into its run's query buffer and episode counts, and the `train.csv`
    /// row of every episode that ended. Returns whether any did.
    fn store(&mut self, actions: &[f32], reward: &[f32], res: &StepResult) -> Result<bool> {
        let (e, o, a) = (self.cfg.run.envs_per_run, self.spec.obs_dim, self.spec.act_dim);
        let s = &mut self.state;
        let mut any_done = false;
        for i in 0..self.names.len() * e {
            let r = i / e;
            let done = res.terminated[i] || res.truncated[i] || res.diverged(i);
            any_done |= done;
            if res.diverged(i) {
                s.records.nan_resets[r] += 1;
                self.feedback.discard_open_episode(i, s.next_id[r]);
            } else {
                let state = self.env.states().map_or(&[][..], |(x, k)| &x[i * k..(i + 1) * k]);
                let (obs, act) = (&s.raw[i * o..(i + 1) * o], &actions[i * a..(i + 1) * a]);
                self.feedback.record(i, obs, act, res.reward[i], done, s.next_id[r], state);
            }
            s.ep_reward[i] += reward[i] as f64;
            s.ep_truth[i] += res.reward[i] as f64;
            if !done {
                continue;
            }
            s.episodes[r] += 1;
            if !s.records.stopped(r) && !res.diverged(i) {
                let pick = |v: Option<&Vec<f32>>| v.and_then(|v| v.get(r)).map(|x| *x as f64);
                let m = s.last.as_ref();
                let now = Instant::now();
                let fb = self.feedback.budgets[r];
                self.logs.train_row(
                    r,
                    &[
                        Some(s.episodes[r] as f64),
                        Some(s.steps as f64),
                        Some(now.duration_since(self.last_row[r]).as_secs_f64()),
                        Some(s.ep_reward[i]),
                        Some(s.ep_truth[i]),
                        Some(fb.total as f64),
                        Some(fb.labeled as f64),
                        Some(fb.noisy as f64),
                        Some(s.batch_reward[r] as f64).filter(|x| x.is_finite()),
                        pick(m.map(|m| &m.value_loss)),
                        pick(m.map(|m| &m.policy_loss)),
                        None,
                        None,
                        pick(m.map(|m| &m.entropy)),
                    ],
                )?;
                self.last_row[r] = now;
            }
            (s.ep_reward[i], s.ep_truth[i]) = (0.0, 0.0);
            s.next_id[r] += 1;
        }
        Ok(any_done)
    }

    /// After a step that ended an episode: the first session where there is no pretraining, else one once
    /// `query.every` steps have passed since the last, while budget is left.
    fn sessions_if_due(&mut self, any_done: bool) -> Result<()> {
        let t0 = Instant::now();
        let s = &mut self.state;
        let first = !s.first_done && self.cfg.ppo.unsup_steps == 0;
        let later = s.first_done && self.feedback.any_budget_left() && s.steps - s.last_session >= self.cfg.query.every;
        if any_done && (first || later) {
            let diverged = self.feedback.session_with(s.steps, first, &Normalized(&self.ppo, &s.norm), None)?;
            self.logs.stop_runs(&mut s.records, diverged)?;
            (s.first_done, s.last_session) = (true, s.steps);
        }
        self.timing.sessions += t0.elapsed().as_secs_f64();
        Ok(())
    }
}

/// The policy as the sessions' log-likelihood diagnostic sees it: on raw observations, normalised here.
struct Normalized<'a>(&'a Ppo, &'a ObsNorm);

impl PolicyLogProb for Normalized<'_> {
    fn log_prob(&self, obs: Vec<f32>, act: Vec<f32>, n: usize) -> Vec<f32> {
        self.0.log_prob(self.1.normalize(&obs, n), act, n)
    }
}

/// The pretraining reward of each env's observation `obs` `[R·E, o]`: its distance to the (k+1)-th nearest
/// of the run's observations so far (itself included, as B-Pref's `EntReplayBuffer`), over the running std.
fn state_entropy(
    obs: &[f32],
    seen: &mut [Vec<f32>],
    stats: &mut RunningStd,
    runs: usize,
    e: usize,
    o: usize,
    k: usize,
    device: &Device,
) -> Vec<f32> {
    for r in 0..runs {
        seen[r].extend_from_slice(&obs[r * e * o..(r + 1) * e * o]);
    }
    let stored = seen[0].len() / o;
    if stored < 2 {
        return vec![0.0; runs * e];
    }
    let full: Vec<&[f32]> = seen.iter().map(|v| v.as_slice()).collect();
    let dist = knn_distance(obs, &full, runs, e, o, k.min(stored - 1), device);
    let mut out = vec![0f32; runs * e];
    for r in 0..runs {
        stats.update(r, &dist[r * e..(r + 1) * e]);
        let sd = stats.std(r).max(1e-8);
        for j in 0..e {
            out[r * e + j] = (dist[r * e + j] as f64 / sd) as f32;
        }
    }
    out
}

/// The clip range at `steps`: `clip_init` decaying linearly to 0 over `decay_steps` (0: the run's `total`),
/// stable-baselines3's `linear_schedule` of its progress remaining.
fn clip_range(clip_init: f64, decay_steps: u64, total: u64, steps: u64) -> f64 {
    let horizon = if decay_steps > 0 { decay_steps } else { total };
    clip_init * (1.0 - steps as f64 / horizon as f64).max(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_clip_range_decays_over_the_named_horizon_else_over_the_run() {
        assert_eq!(clip_range(0.4, 4_000_000, 500_000, 250_000), 0.4 * (1.0 - 250_000.0 / 4_000_000.0));
        assert!((clip_range(0.4, 4_000_000, 500_000, 500_000) - 0.35).abs() < 1e-12);
        assert!((clip_range(0.4, 0, 500_000, 250_000) - 0.2).abs() < 1e-12);
        assert_eq!(clip_range(0.4, 100, 500_000, 200), 0.0);
    }
}
