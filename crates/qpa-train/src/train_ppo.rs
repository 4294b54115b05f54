//! PrefPPO's training loop (B-Pref's `train_PrefPPO.py` on stable-baselines3's `PPO_REWARD`): one group of
//! runs, each with `run.envs_per_run` environments, collecting `ppo.n_steps` steps per environment before
//! every PPO update. The preference sessions are [`crate::pref`]'s, shared with the SAC methods.
//!
//! Schedule, as the reference: rollouts that start before `ppo.unsup_steps` are rewarded by the kNN state
//! entropy (divided by its running std) and trained for `ppo.unsup_epochs` passes; the next rollout starts
//! with the first (uniform) session and a fresh value head. After that the agent's reward is r̂ at the time
//! of the step (an on-policy rollout is never relabelled), and a session follows any step that ends an
//! episode once `query.every` steps have passed since the last one, while budget is left. The clip range
//! decays linearly to 0 over `ppo.clip_decay_steps` (default `run.total_steps`). Observations are normalised for the networks only: the
//! reward model and the query buffer see the raw ones (B-Pref feeds its reward model the normalised
//! observations, whose statistics drift under it; the SAC methods here use raw observations too).
//! Evaluation is the deterministic (mean) policy, as for the SAC methods. `train.csv` keeps the SAC
//! columns: `critic_loss`, `actor_loss` and `actor_entropy` hold the value loss, the policy-gradient loss
//! and the policy's entropy at the last minibatch, `batch_reward` the mean reward of the last rollout.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use burn::tensor::Device;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

use qpa_core::config::{PpoConfig, RunPlan};
use qpa_core::rng::{Rng, Stream, stream};
use qpa_learn::PolicyLogProb;
use qpa_learn::entropy::{RunningStd, knn_distance};
use qpa_learn::ppo::{Minibatch, Ppo, PpoMetrics, PpoState, gae};

use crate::checkpoint::{self, VERSION};
use crate::envs::make_envs;
use crate::eval::evaluate;
use crate::options::TrainOptions;
use crate::pref::{Prefs, PrefsState};
use crate::progress::{Timing, close, progress_bar, report};
use crate::runs::{RunLogs, RunRecords, RunSummary, contain_non_finite_actions, open_logs, stop_non_finite, stop_runs};
use crate::train::normals;

/// Train a group of PrefPPO runs that share a batch key, each writing into its own directory.
pub fn train_group(plans: &[RunPlan], dirs: &[PathBuf], device: &Device, opts: &TrainOptions) -> Result<Vec<RunSummary>> {
    assert!(!plans.is_empty() && plans.len() == dirs.len());
    let cfg = &plans[0].config;
    let p = &cfg.ppo;
    let (runs, e) = (plans.len(), cfg.run.envs_per_run);
    let seeds: Vec<u64> = plans.iter().map(|p| p.seed).collect();
    let (mut env, mut eval_env) = make_envs(cfg, &seeds)?;
    let n_eval = cfg.run.eval_episodes;
    let spec = env.spec().clone();
    let (o, a) = (spec.obs_dim, spec.act_dim);

    let mut ppo = Ppo::new(p, o, a, &seeds, device);
    let run_names: Vec<String> = plans.iter().map(|p| p.dir_name()).collect();
    if opts.checkpoint.is_some() {
        // find out now, not at the first checkpoint hours later
        env.save_state().with_context(|| {
            format!("`qpa sweep` checkpoints every group, and {} cannot be saved: train it with `qpa train`", cfg.run.task)
        })?;
    }
    let resume_from = match &opts.checkpoint {
        Some(c) if opts.resume && c.path.exists() => Some(PpoCheckpoint::load(&c.path, &run_names)?),
        _ => None,
    };
    let mut norm = ObsNorm::new(runs, o, p.normalize_obs);
    let mut act_rngs: Vec<Rng> = seeds.iter().map(|&s| stream(s, Stream::Act, 0)).collect();
    let mut mb_rngs: Vec<Rng> = seeds.iter().map(|&s| stream(s, Stream::Replay, 0)).collect();
    let mut unsup_obs: Vec<Vec<f32>> = vec![Vec::new(); runs];
    let mut ent_std = RunningStd::new(runs);

    let info_cols: Vec<String> = spec.eval_columns();
    let (mut train_logs, mut eval_logs) = open_logs(dirs, &info_cols, resume_from.as_ref().map(|ck| &ck.state.records))?;
    let mut summaries: Vec<RunSummary> = plans.iter().zip(dirs).map(|(p, d)| RunSummary::new(d.clone(), p.seed)).collect();

    let total = cfg.run.total_steps;
    let bar = progress_bar(opts.progress, total, runs);
    let t_start = Instant::now();
    let mut timing = Timing::default();
    let (t_len, n) = (p.n_steps, runs * e);
    let noise_len = ppo.noise_per_env();
    let mut raw = env.reset();
    norm.update(&raw, e);
    let mut ep_reward = vec![0f64; n];
    let mut ep_truth = vec![0f64; n];
    let mut next_id = vec![e as u64; runs];
    let mut episodes = vec![0u64; runs];
    let mut last_row = vec![Instant::now(); runs];
    let mut last: Option<PpoMetrics> = None;
    let mut batch_reward = vec![f32::NAN; runs];
    let (mut steps, mut next_eval) = (0u64, cfg.run.eval_every);
    let (mut first_done, mut last_session) = (false, 0u64);
    let mut resumed_rollout: Option<PpoRollout> = None;
    let mut prefs = match resume_from {
        None => Prefs::new(plans, dirs, o, a, spec.episode_len, device)?,
        Some(ck) => {
            let s = ck.state;
            ppo.restore(ck.ppo)?;
            env.load_state(&ck.env)?;
            eval_env.load_state(&ck.eval_env)?;
            (steps, next_eval, first_done, last_session) = (s.steps, s.next_eval, s.first_done, s.last_session);
            (episodes, next_id, raw, ep_reward, ep_truth) = (s.episodes, s.next_id, s.raw, s.ep_reward, s.ep_truth);
            (batch_reward, last, norm, act_rngs, mb_rngs) = (s.batch_reward, s.last, s.norm, s.act_rngs, s.mb_rngs);
            (unsup_obs, ent_std) = (s.unsup_obs, s.ent_std);
            s.records.restore(&mut summaries);
            resumed_rollout = ck.rollout;
            match &resumed_rollout {
                Some(ro) => eprintln!("resumed {runs} runs at step {steps}, {}", ro.position(p)),
                None => eprintln!("resumed {runs} runs at step {steps}"),
            }
            Prefs::resumed(plans, dirs, o, a, spec.episode_len, device, ck.prefs)?
        }
    };
    // the timing counts the steps this process trains (a resumed group's start at its checkpoint's step)
    let steps_from = steps;
    let every = opts.checkpoint.as_ref().map_or(0, |c| c.every);
    // (counted from the rollout's start when resumed inside one: periodic checkpoints fall between rollouts)
    let rollout_start = steps - resumed_rollout.as_ref().map_or(0, |ro| (ro.t * e) as u64);
    let mut next_ckpt = rollout_start.checked_div(every).map_or(u64::MAX, |k| (k + 1) * every);

    // A stop request is honoured at the next environment step or minibatch. Between rollouts the checkpoint
    // is the loop's state; inside one it also keeps the rollout so far and, once its update has begun, the
    // update's progress ([`PpoRollout`]), and the resume goes on from there. (One rollout and its passes
    // can take minutes: B-Pref's walker preset is 16,000 steps a run and then 250 minibatches a pass, 50
    // passes while pretraining and 20 after.)
    macro_rules! save_checkpoint {
        ($c:expr, $rollout:expr) => {{
            let state = PpoLoopState {
                steps,
                next_eval,
                first_done,
                last_session,
                episodes: episodes.clone(),
                next_id: next_id.clone(),
                raw: raw.clone(),
                ep_reward: ep_reward.clone(),
                ep_truth: ep_truth.clone(),
                batch_reward: batch_reward.clone(),
                last: last.clone(),
                norm: norm.clone(),
                act_rngs: act_rngs.clone(),
                mb_rngs: mb_rngs.clone(),
                unsup_obs: unsup_obs.clone(),
                ent_std: ent_std.clone(),
                records: RunRecords::capture(&summaries, &mut train_logs, &mut eval_logs)?,
            };
            let ck = PpoCheckpoint {
                version: VERSION,
                runs: run_names.clone(),
                state,
                ppo: ppo.snapshot(),
                env: env.save_state()?,
                eval_env: eval_env.save_state()?,
                prefs: prefs.snapshot()?,
                rollout: $rollout,
            };
            ck.save(&$c.path)?;
        }};
    }
    // (`$rollout`: the rollout under way, `None` between rollouts)
    macro_rules! stop_here {
        ($signal:expr, $rollout:expr) => {{
            let ro: Option<PpoRollout> = $rollout;
            if let Some(ro) = &ro {
                eprintln!("{}", ro.position(p));
            }
            if let Some(c) = opts.checkpoint.as_ref() {
                save_checkpoint!(c, ro);
            }
            close(&bar, &mut train_logs, &mut eval_logs)?;
            let checkpoint = opts.checkpoint.as_ref().map(|c| c.path.clone());
            return Err(crate::stop::Stopped { signal: $signal, step: Some(steps), checkpoint, labelling: false }.into());
        }};
    }

    'rollouts: while steps < total {
        let mut ro = match resumed_rollout.take() {
            // resumed inside a rollout: its start's checkpoint and session are behind it
            Some(ro) => ro,
            None => {
                // Between rollouts: at once on SIGINT/SIGTERM a checkpoint and stop, else one every `every` steps.
                if let Some(signal) = crate::stop::requested() {
                    stop_here!(signal, None);
                }
                if let Some(c) = opts.checkpoint.as_ref().filter(|_| steps >= next_ckpt) {
                    save_checkpoint!(c, None);
                    while next_ckpt <= steps {
                        next_ckpt += every;
                    }
                }
                if !first_done && p.unsup_steps > 0 && steps >= p.unsup_steps {
                    let ts = Instant::now();
                    let diverged = prefs.session_with(steps, true, &Normalized(&ppo, &norm), None)?;
                    stop_runs(diverged, &mut summaries)?;
                    (first_done, last_session) = (true, steps);
                    ppo.reset_value();
                    timing.sessions += ts.elapsed().as_secs_f64();
                }
                PpoRollout::new(steps < p.unsup_steps, t_len * n, o, a)
            }
        };
        // the rollout, rows [t, R·E]
        while ro.t < t_len {
            if let Some(signal) = crate::stop::requested() {
                stop_here!(signal, Some(ro));
            }
            let t = ro.t;
            // gSDE keeps its exploration matrices for `sde_freq` steps; plain Gaussian noise is fresh each step
            if !p.use_sde || t % p.sde_freq == 0 {
                ro.noise = normals(&mut act_rngs, e * noise_len);
            }
            let t0 = Instant::now();
            let nobs = norm.normalize(&raw, e);
            let acted = ppo.act(nobs.clone(), e, Some(&ro.noise));
            let mut clipped: Vec<f32> = acted.action.iter().map(|x| x.clamp(-1.0, 1.0)).collect();
            contain_non_finite_actions(&mut clipped, e * a, steps, &mut summaries)?;
            let t1 = Instant::now();
            timing.act += (t1 - t0).as_secs_f64();
            let res = env.step(&clipped)?;
            steps += e as u64;
            let t2 = Instant::now();
            timing.env += (t2 - t1).as_secs_f64();
            // the agent's reward (state entropy, or r̂) counts as update work, as in the SAC loop
            let reward = if ro.unsup {
                state_entropy(&raw, &mut unsup_obs, &mut ent_std, runs, e, o, cfg.pebble.knn_k, device)
            } else {
                prefs.predict_step(&raw, &clipped).0
            };
            timing.updates += t2.elapsed().as_secs_f64();
            let mut any_done = false;
            for i in 0..n {
                let r = i / e;
                let done = res.terminated[i] || res.truncated[i] || res.diverged(i);
                any_done |= done;
                if res.diverged(i) {
                    summaries[r].nan_resets += 1;
                    prefs.discard_open_episode(i, next_id[r]);
                } else {
                    let state = env.states().map_or(&[][..], |(s, k)| &s[i * k..(i + 1) * k]);
                    prefs.record(i, &raw[i * o..(i + 1) * o], &clipped[i * a..(i + 1) * a], res.reward[i], done, next_id[r], state);
                }
                ep_reward[i] += reward[i] as f64;
                ep_truth[i] += res.reward[i] as f64;
                if done {
                    episodes[r] += 1;
                    if summaries[r].error.is_none() && !res.diverged(i) {
                        let pick = |v: Option<&Vec<f32>>| v.and_then(|v| v.get(r)).map(|x| *x as f64);
                        let m = last.as_ref();
                        let now = Instant::now();
                        let fb = prefs.budgets[r];
                        train_logs[r].row(&[
                            Some(episodes[r] as f64),
                            Some(steps as f64),
                            Some(now.duration_since(last_row[r]).as_secs_f64()),
                            Some(ep_reward[i]),
                            Some(ep_truth[i]),
                            Some(fb.total as f64),
                            Some(fb.labeled as f64),
                            Some(fb.noisy as f64),
                            Some(batch_reward[r] as f64).filter(|x| x.is_finite()),
                            pick(m.map(|m| &m.value_loss)),
                            pick(m.map(|m| &m.policy_loss)),
                            None,
                            None,
                            pick(m.map(|m| &m.entropy)),
                        ])?;
                        last_row[r] = now;
                    }
                    ep_reward[i] = 0.0;
                    ep_truth[i] = 0.0;
                    next_id[r] += 1;
                }
            }
            ro.obs.extend_from_slice(&nobs);
            ro.act.extend_from_slice(&acted.action);
            ro.rew.extend_from_slice(&reward);
            ro.val.extend_from_slice(&acted.value);
            ro.logp.extend_from_slice(&acted.log_prob);
            ro.done.extend((0..n).map(|i| res.terminated[i] || res.truncated[i] || res.diverged(i)));
            ro.t += 1;
            raw = res.obs;
            norm.update(&raw, e);

            let ts = Instant::now();
            if any_done {
                if !first_done && p.unsup_steps == 0 {
                    let diverged = prefs.session_with(steps, true, &Normalized(&ppo, &norm), None)?;
                    stop_runs(diverged, &mut summaries)?;
                    (first_done, last_session) = (true, steps);
                } else if first_done && prefs.any_budget_left() && steps - last_session >= cfg.query.every {
                    let diverged = prefs.session_with(steps, false, &Normalized(&ppo, &norm), None)?;
                    stop_runs(diverged, &mut summaries)?;
                    last_session = steps;
                }
            }
            timing.sessions += ts.elapsed().as_secs_f64();
            if steps >= next_eval || steps >= total {
                let t_eval = Instant::now();
                let results = evaluate(eval_env.as_mut(), &spec, n_eval, runs, |o| {
                    ppo.act(norm.normalize(&o, n_eval), n_eval, None).action.iter().map(|x| x.clamp(-1.0, 1.0)).collect()
                })?;
                let mut logs = RunLogs { train: &mut train_logs, eval: &mut eval_logs, summaries: &mut summaries };
                logs.evaluation(results, steps, &episodes, &prefs.budgets, &spec)?;
                while next_eval <= steps {
                    next_eval += cfg.run.eval_every;
                }
                timing.eval += t_eval.elapsed().as_secs_f64();
            }
            report(opts, steps, e, total, || timing.so_far(t_start, steps - steps_from).line());
            bar.set_position(steps.min(total));
            if steps >= total {
                break 'rollouts;
            }
        }

        // Advantages, then `epochs` passes of per-run shuffled minibatches.
        let t_upd = Instant::now();
        if ro.update.is_none() {
            let last_values = ppo.values(norm.normalize(&raw, e), e);
            let (adv, ret) = gae(&ro.rew, &ro.val, &ro.done, &last_values, n, p.gamma, p.gae_lambda);
            for r in 0..runs {
                let sum: f64 = (0..t_len).flat_map(|t| (0..e).map(move |k| t * n + r * e + k)).map(|j| ro.rew[j] as f64).sum();
                batch_reward[r] = (sum / (t_len * e) as f64) as f32;
            }
            let clip = clip_range(p.clip_init, p.clip_decay_steps, total, steps);
            ro.update = Some(UpdateProgress { adv, ret, clip, epoch: 0, start: 0, perms: Vec::new() });
        }
        let epochs = if ro.unsup { p.unsup_epochs } else { p.n_epochs };
        let rows = t_len * e;
        loop {
            let u = ro.update.as_mut().expect("set above");
            if u.epoch == epochs {
                break;
            }
            if u.perms.is_empty() {
                u.perms = mb_rngs
                    .iter_mut()
                    .map(|rng| {
                        let mut v: Vec<usize> = (0..rows).collect();
                        v.shuffle(rng);
                        v
                    })
                    .collect();
            }
            if let Some(signal) = crate::stop::requested() {
                stop_here!(signal, Some(ro));
            }
            let size = p.batch_size.min(rows - u.start);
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
            let m = ppo.update(&mb, u.clip);
            if opts.trace_losses {
                for (r, s) in summaries.iter_mut().enumerate() {
                    s.loss_trace.push([m.value_loss[r], m.policy_loss[r]]);
                }
            }
            last = Some(m);
            u.start += size;
            if u.start == rows {
                (u.epoch, u.start) = (u.epoch + 1, 0);
                u.perms.clear();
            }
        }
        if let Some(m) = &last {
            stop_diverged_runs(m, steps, &mut summaries)?;
        }
        timing.updates += t_upd.elapsed().as_secs_f64();
    }
    close(&bar, &mut train_logs, &mut eval_logs)?;
    let timing = timing.so_far(t_start, steps - steps_from);
    summaries.iter_mut().for_each(|s| s.timing = timing.clone());
    Ok(summaries)
}

/// PrefPPO's loop state (a rollout in flight, when there is one, is the checkpoint's `rollout`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PpoLoopState {
    pub steps: u64,
    pub next_eval: u64,
    pub first_done: bool,
    pub last_session: u64,
    pub episodes: Vec<u64>,
    /// The id the next episode of each run gets (its preference recorder's episode ids).
    pub next_id: Vec<u64>,
    /// The environments' current observations (raw, before normalisation).
    pub raw: Vec<f32>,
    pub ep_reward: Vec<f64>,
    pub ep_truth: Vec<f64>,
    pub batch_reward: Vec<f32>,
    pub last: Option<PpoMetrics>,
    pub norm: ObsNorm,
    pub act_rngs: Vec<Rng>,
    pub mb_rngs: Vec<Rng>,
    /// Observations of the unsupervised phase (its kNN state entropy's memory).
    pub unsup_obs: Vec<Vec<f32>>,
    pub ent_std: RunningStd,
    pub records: RunRecords,
}

/// A PrefPPO group's checkpoint: the same file, version and guarantees as [`GroupCheckpoint`], with PPO's
/// learner and loop instead of SAC's and no replay buffer.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PpoCheckpoint {
    pub version: u32,
    pub runs: Vec<String>,
    pub state: PpoLoopState,
    pub ppo: PpoState,
    pub env: Vec<u8>,
    pub eval_env: Vec<u8>,
    pub prefs: PrefsState,
    /// The rollout under way when a stop request came inside it (`None` for a checkpoint between rollouts).
    pub rollout: Option<PpoRollout>,
}

impl PpoCheckpoint {
    pub fn save(&self, path: &Path) -> Result<()> {
        checkpoint::write_atomic(self, path)
    }

    pub fn load(path: &Path, runs: &[String]) -> Result<Self> {
        let ck: PpoCheckpoint = checkpoint::read(path)?;
        checkpoint::check(path, &ck.runs, runs)?;
        Ok(ck)
    }
}

/// A rollout under way, as a checkpoint made inside it keeps it: its steps so far (`t` of `ppo.n_steps`;
/// rows `[t, R·E]` of each buffer, the observations normalised as the networks saw them), gSDE's current
/// exploration noise and, once every step is taken, its update's progress.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct PpoRollout {
    /// A pretraining rollout (decided when it began: its reward is the state entropy, its passes `unsup_epochs`).
    unsup: bool,
    t: usize,
    obs: Vec<f32>,
    act: Vec<f32>,
    rew: Vec<f32>,
    val: Vec<f32>,
    logp: Vec<f32>,
    done: Vec<bool>,
    noise: Vec<f32>,
    update: Option<UpdateProgress>,
}

/// A rollout's update under way: its advantages, returns and clip range, the pass and the first row of its
/// next minibatch, and that pass's per-run shuffles of the rows (empty between passes: the next pass draws
/// them from the minibatch streams).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct UpdateProgress {
    adv: Vec<f32>,
    ret: Vec<f32>,
    clip: f64,
    epoch: usize,
    start: usize,
    perms: Vec<Vec<usize>>,
}

impl PpoRollout {
    /// An empty rollout with room for `rows` = `n_steps` · R·E transitions of `o`-dim observations, `a`-dim actions.
    fn new(unsup: bool, rows: usize, o: usize, a: usize) -> Self {
        PpoRollout {
            unsup,
            t: 0,
            obs: Vec::with_capacity(rows * o),
            act: Vec::with_capacity(rows * a),
            rew: Vec::with_capacity(rows),
            val: Vec::with_capacity(rows),
            logp: Vec::with_capacity(rows),
            done: Vec::with_capacity(rows),
            noise: Vec::new(),
            update: None,
        }
    }

    /// Where in the rollout this is, for the stop and resume lines.
    fn position(&self, p: &PpoConfig) -> String {
        let passes = if self.unsup { p.unsup_epochs } else { p.n_epochs };
        match &self.update {
            None => format!("inside a rollout (after {} of its {} steps)", self.t, p.n_steps),
            Some(u) => format!("inside a rollout's update (pass {} of {passes}, at row {})", u.epoch + 1, u.start),
        }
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

/// Stop every run whose last update produced a non-finite loss; record why in `error.txt`.
fn stop_diverged_runs(m: &PpoMetrics, step: u64, summaries: &mut [RunSummary]) -> Result<()> {
    stop_non_finite(&[("value_loss", &m.value_loss), ("policy_loss", &m.policy_loss)], step, summaries)
}

/// Running mean and variance of each run's observations (stable-baselines3's `VecNormalize`: pseudo-count
/// 1e-4, ε = 1e-8, clipped to ±10), or the identity when off.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct ObsNorm {
    on: bool,
    dim: usize,
    mean: Vec<f64>,
    var: Vec<f64>,
    count: Vec<f64>,
}

impl ObsNorm {
    fn new(runs: usize, dim: usize, on: bool) -> Self {
        ObsNorm { on, dim, mean: vec![0.0; runs * dim], var: vec![1.0; runs * dim], count: vec![1e-4; runs] }
    }

    /// Add `obs` `[R·per_run, dim]`, each run's rows as one batch.
    fn update(&mut self, obs: &[f32], per_run: usize) {
        if !self.on {
            return;
        }
        let d = self.dim;
        for r in 0..self.count.len() {
            let rows = &obs[r * per_run * d..(r + 1) * per_run * d];
            let nb = per_run as f64;
            let tot = self.count[r] + nb;
            for j in 0..d {
                let bm = rows.chunks(d).map(|x| x[j] as f64).sum::<f64>() / nb;
                let bv = rows.chunks(d).map(|x| (x[j] as f64 - bm).powi(2)).sum::<f64>() / nb;
                let (m, v) = (self.mean[r * d + j], self.var[r * d + j]);
                let delta = bm - m;
                self.mean[r * d + j] = m + delta * nb / tot;
                self.var[r * d + j] = (v * self.count[r] + bv * nb + delta * delta * self.count[r] * nb / tot) / tot;
            }
            self.count[r] = tot;
        }
    }

    /// `obs` `[R·per_run, dim]` normalised by each run's statistics.
    fn normalize(&self, obs: &[f32], per_run: usize) -> Vec<f32> {
        if !self.on {
            return obs.to_vec();
        }
        let d = self.dim;
        obs.chunks(d)
            .enumerate()
            .flat_map(|(i, x)| {
                let r = i / per_run;
                (0..d).map(move |j| ((x[j] as f64 - self.mean[r * d + j]) / (self.var[r * d + j] + 1e-8).sqrt()).clamp(-10.0, 10.0) as f32)
            })
            .collect()
    }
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

    #[test]
    fn observation_statistics_are_kept_per_run() {
        let mut norm = ObsNorm::new(2, 1, true);
        // run 0 sees 1, 3 and run 1 sees 10, 30 (two envs each)
        norm.update(&[1.0, 3.0, 10.0, 30.0], 2);
        let z = norm.normalize(&[2.0, 3.0, 20.0, 30.0], 2);
        // means 2 and 20 (up to the 1e-4 pseudo-count), stds 1 and 10
        assert!(z[0].abs() < 1e-3 && (z[1] - 1.0).abs() < 1e-3, "{z:?}");
        assert!(z[2].abs() < 1e-3 && (z[3] - 1.0).abs() < 1e-3, "{z:?}");
    }
}
