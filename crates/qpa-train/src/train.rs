//! The training loop: one group of runs that share network shapes trains as one batch. This is the one
//! place that owns the learner, the environments, the replay buffer, the run directories and the logs.
//!
//! Per iteration every run's `E` environments take one step; after `run.seed_steps` environment steps
//! each step is followed by `E × sac.updates_per_step` batched SAC updates. Evaluation runs all of a run's
//! `run.eval_episodes` deterministic episodes in parallel every `run.eval_every` steps and at the end.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use burn::tensor::Device;
use indicatif::ProgressBar;
use rand::Rng as _;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use qpa_core::config::{Config, RunPlan};
use qpa_core::query::Budget;
use qpa_core::replay::ReplayBuffer;
use qpa_core::rng::{Rng, Stream, stream};
use qpa_learn::entropy::{RunningStd, knn_distance};
use qpa_learn::sac::{HostMetrics, Sac, SacState};

use crate::checkpoint::{self, VERSION};
use crate::csvlog::CsvLog;
use crate::envs::make_envs;
use crate::eval::evaluate;
use crate::options::TrainOptions;
use crate::pref::{Prefs, PrefsState, SessionStopped, uses_preferences};
use crate::progress::{Timing, close, progress_bar, report};
use crate::runs::{RunLogs, RunRecords, RunSummary, contain_non_finite_actions, open_logs, stop_non_finite, stop_runs};

/// Train runs that share a batch key, each writing into its own directory (which must exist).
pub fn train_group(plans: &[RunPlan], dirs: &[PathBuf], device: &Device, opts: &TrainOptions) -> Result<Vec<RunSummary>> {
    assert!(!plans.is_empty() && plans.len() == dirs.len());
    let key = plans[0].batch_key();
    assert!(plans.iter().all(|p| p.batch_key() == key), "a group shares its batch key");
    let cfg: &Config = &plans[0].config;
    let (runs, e) = (plans.len(), cfg.run.envs_per_run);
    let seeds: Vec<u64> = plans.iter().map(|p| p.seed).collect();
    // (before the environments: an MJX task compiles for minutes)
    qpa_learn::device::check_sac_group_fits(device, runs, cfg.sac.batch_size, cfg.sac.hidden_dim)?;

    let (mut env, mut eval_env) = make_envs(cfg, &seeds)?;
    let n_eval = cfg.run.eval_episodes;
    let spec = env.spec().clone();
    let (o, a) = (spec.obs_dim, spec.act_dim);

    let mut sac = Sac::new(&cfg.sac, o, a, &seeds, device);
    let mut replay = ReplayBuffer::new(runs, cfg.sac.replay_capacity, o, a);
    if cfg.run.method == qpa_core::config::Method::Rune {
        replay.enable_bonus(); // the ensemble's std, weighted by β_t when sampled
    }
    let mut act_rngs: Vec<Rng> = seeds.iter().map(|&s| stream(s, Stream::Act, 0)).collect();
    let mut replay_rngs: Vec<Rng> = seeds.iter().map(|&s| stream(s, Stream::Replay, 0)).collect();

    let info_cols: Vec<String> = spec.eval_columns();
    let run_names: Vec<String> = plans.iter().map(|p| p.dir_name()).collect();
    if opts.checkpoint.is_some() {
        // find out now, not at the first checkpoint hours later
        env.save_state().with_context(|| {
            format!("`qpa sweep` checkpoints every group, and {} cannot be saved: train it with `qpa train`", cfg.run.task)
        })?;
    }
    let mut resume_from = match &opts.checkpoint {
        Some(c) if opts.resume && c.path.exists() => Some(GroupCheckpoint::load(&c.path, &run_names)?),
        _ => None,
    };
    let (mut train_logs, mut eval_logs) = open_logs(dirs, &info_cols, resume_from.as_ref().map(|ck| &ck.state.records))?;

    let total = cfg.run.total_steps;
    let bar = progress_bar(opts.progress, total, runs);
    let mut summaries: Vec<RunSummary> = plans.iter().zip(dirs).map(|(p, d)| RunSummary::new(d.clone(), p.seed)).collect();

    let mut prefs = match (uses_preferences(cfg), resume_from.as_mut().map(|ck| ck.prefs.take())) {
        (false, None | Some(None)) => None,
        (true, None) => Some(Prefs::new(plans, dirs, o, a, spec.episode_len, device)?),
        (true, Some(Some(state))) => Some(Prefs::resumed(plans, dirs, o, a, spec.episode_len, device, state)?),
        _ => bail!("the checkpoint and the config disagree on whether this group learns from preferences"),
    };
    // a sweep checkpoints before every session (below), so a stop request inside one may end it at once
    if let Some(p) = prefs.as_mut() {
        p.stop_inside_sessions = opts.checkpoint.is_some();
    }
    // PEBBLE's schedule: seed steps, then unsupervised steps, then the first session; sessions follow
    // every `query.every` steps while budget is left.
    let pref_start = preference_start(cfg);
    let mut first_done = false;
    let mut last_session = 0u64;
    let mut ent_std = RunningStd::new(runs);

    let mut obs = env.reset();
    let mut open = OpenEpisodes::new(runs, e);
    let mut episodes = vec![0u64; runs];
    let mut last_row = vec![Instant::now(); runs];
    let mut last: Option<HostMetrics> = None;
    let mut pending = None;
    let mut steps: u64 = 0;
    let mut next_eval = cfg.run.eval_every;
    let mut timing = Timing::default();
    let t_start = Instant::now();
    if let Some(ck) = resume_from {
        let s = ck.state;
        sac.restore(ck.sac)?;
        replay = ck.replay;
        env.load_state(&ck.env)?;
        eval_env.load_state(&ck.eval_env)?;
        steps = s.steps;
        next_eval = s.next_eval;
        first_done = s.first_done;
        last_session = s.last_session;
        episodes = s.episodes;
        obs = s.obs;
        open = s.open;
        ent_std = s.ent_std;
        act_rngs = s.act_rngs;
        replay_rngs = s.replay_rngs;
        last = s.last;
        pending = s.pending.as_ref().map(|h| qpa_learn::sac::UpdateMetrics::from_host(h, device));
        s.records.restore(&mut summaries);
        eprintln!("resumed {} runs at step {steps}", runs);
    }
    // the timing counts the steps this process trains (a resumed group's start at its checkpoint's step)
    let steps_from = steps;
    let every = opts.checkpoint.as_ref().map_or(0, |c| c.every);
    let mut next_ckpt = steps.checked_div(every).map_or(u64::MAX, |k| (k + 1) * every);

    let mut timing_at_mark = None;
    while steps < total {
        if timing_at_mark.is_none() && opts.mark_step.is_some_and(|m| steps >= m) {
            timing_at_mark = Some(timing.so_far(t_start, steps - steps_from));
        }
        let t0 = Instant::now();
        let mut actions = if steps < cfg.run.seed_steps {
            uniform_actions(&mut act_rngs, e * a)
        } else {
            sac.act(obs.clone(), e, Some(normals(&mut act_rngs, e * a)))
        };
        contain_non_finite_actions(&mut actions, e * a, steps, &mut summaries)?;
        timing.act += t0.elapsed().as_secs_f64();

        // B-Pref's order: the action is chosen, then the updates on the buffer as it is (`steps` transitions
        // a run, counted before this step), then the environment steps and the transition is stored. So the
        // queued GPU update runs while the environment steps, and the next action waits for it. Updates
        // start once more than `seed_steps` transitions are stored.
        // The agent's reward: the truth for SAC, the current r̂ for preference methods (B-Pref's reward_hat).
        let predict = |p: &Prefs| p.predict_step(&obs, &actions);
        let mut learned = None;
        let t_upd = Instant::now();
        let mut t_sessions = 0.0;
        if steps > cfg.run.seed_steps {
            let b = cfg.sac.batch_size;
            let mut updates = e * cfg.sac.updates_per_step;
            let mut hybrid = None;
            if let Some(p) = prefs.as_mut() {
                if steps <= pref_start {
                    // Unsupervised pretraining on the kNN state-entropy reward.
                    for _ in 0..updates {
                        let mut batch = replay.sample(b, &mut replay_rngs);
                        let full: Vec<&[f32]> = (0..runs).map(|r| replay.observations(r)).collect();
                        let dist = knn_distance(&batch.obs, &full, runs, b, o, cfg.pebble.knn_k, device);
                        for r in 0..runs {
                            ent_std.update(r, &dist[r * b..(r + 1) * b]);
                            let sd = ent_std.std(r).max(1e-8);
                            for j in 0..b {
                                batch.reward[r * b + j] = (dist[r * b + j] as f64 / sd) as f32;
                            }
                        }
                        pending = Some(sac_update(&mut sac, &batch, &mut replay_rngs, a, opts, &mut summaries));
                    }
                    updates = 0;
                } else if session_due(cfg, steps, pref_start, first_done, last_session, p.any_budget_left()) {
                    let first = !first_done;
                    let ts = Instant::now();
                    let diverged = match p.session(steps, first, &sac, &mut replay) {
                        Err(e) if e.is::<SessionStopped>() => {
                            // the checkpoint is the one made just before this session: the resume runs it again
                            timing.sessions += ts.elapsed().as_secs_f64();
                            let signal = crate::stop::requested().expect("a session stops inside only on a stop request");
                            let so_far = timing.so_far(t_start, steps - steps_from);
                            return Err(stopped(signal, steps, &so_far, opts, &bar, &mut train_logs, &mut eval_logs));
                        }
                        r => r?,
                    };
                    stop_runs(diverged, &mut summaries)?;
                    t_sessions += ts.elapsed().as_secs_f64();
                    first_done = true;
                    last_session = steps;
                    if first {
                        // after the first session: reset the critic, `reset_update` uniform updates (B-Pref's
                        // `update_after_reset`); no regular update at this step
                        sac.reset_critic();
                        for _ in 0..cfg.pebble.reset_update {
                            let mut batch = replay.sample(b, &mut replay_rngs);
                            p.weight_bonus(&mut batch, steps);
                            pending = Some(sac_update(&mut sac, &batch, &mut replay_rngs, a, opts, &mut summaries));
                        }
                        updates = 0;
                    }
                }
                hybrid = Some(p.hybrid());
            }
            let meta = crate::mrn::due(cfg, steps, e as u64, pref_start);
            for u in 0..updates {
                let mut batch = match &hybrid {
                    Some((ratio, windows)) => replay.sample_hybrid(b, ratio, windows, &mut replay_rngs),
                    None => replay.sample(b, &mut replay_rngs),
                };
                if let Some(p) = prefs.as_ref() {
                    p.weight_bonus(&mut batch, steps);
                }
                if let (true, 0, Some(p)) = (meta, u, prefs.as_mut()) {
                    crate::mrn::bilevel_update(&sac, p, cfg, &mut batch, &mut replay, &mut replay_rngs);
                }
                if u == 0 {
                    // r̂ of this step's transition once the reward model's work of this step is done and
                    // before the SAC update is queued: its read-back does not wait for the update
                    learned = prefs.as_ref().map(predict);
                }
                pending = Some(sac_update(&mut sac, &batch, &mut replay_rngs, a, opts, &mut summaries));
            }
        }
        let learned = learned.or_else(|| prefs.as_ref().map(predict));
        timing.sessions += t_sessions;
        timing.updates += t_upd.elapsed().as_secs_f64() - t_sessions;

        let t1 = Instant::now();
        let res = env.step(&actions)?;
        timing.env += t1.elapsed().as_secs_f64();
        steps += e as u64;
        for r in 0..runs {
            for k in 0..e {
                let i = r * e + k;
                let truth = res.reward[i];
                let reward = learned.as_ref().map_or(truth, |l| l.0[i]);
                let done = res.terminated[i] || res.truncated[i] || res.diverged(i);
                if res.diverged(i) {
                    // A non-finite state never enters a buffer; the environment has reset itself, and the
                    // episode it was in is dropped from the query buffer too.
                    summaries[r].nan_resets += 1;
                    if let Some(p) = prefs.as_mut() {
                        p.discard_open_episode(i, open.next_id[r]);
                    }
                    open.restart(i, r);
                    continue;
                }
                replay.push(
                    r,
                    &obs[i * o..(i + 1) * o],
                    &actions[i * a..(i + 1) * a],
                    reward,
                    truth,
                    &res.next_obs[i * o..(i + 1) * o],
                    res.terminated[i],
                    open.id[i],
                );
                if let Some((_, Some(std))) = &learned {
                    replay.set_last_bonus(r, std[i]);
                }
                if let Some(p) = prefs.as_mut() {
                    let state = env.states().map_or(&[][..], |(s, k)| &s[i * k..(i + 1) * k]);
                    p.record(i, &obs[i * o..(i + 1) * o], &actions[i * a..(i + 1) * a], truth, done, open.next_id[r], state);
                }
                open.reward[i] += reward as f64;
                open.truth[i] += truth as f64;
                if done {
                    episodes[r] += 1;
                    if pending.is_some() {
                        last = pending.take().map(|m: qpa_learn::sac::UpdateMetrics| m.to_host());
                        if let Some(h) = &last {
                            stop_diverged_runs(h, steps, &mut summaries)?;
                        }
                    }
                    if summaries[r].error.is_some() {
                        // a stopped run logs nothing more; its slot keeps computing, contained to itself
                        open.restart(i, r);
                        continue;
                    }
                    let m = last.as_ref();
                    let pick = |v: Option<&Vec<f32>>| v.and_then(|v| v.get(r)).map(|x| *x as f64);
                    let now = Instant::now();
                    let fb = prefs.as_ref().map(|p| p.budgets[r]).unwrap_or_default();
                    train_logs[r].row(&[
                        Some(episodes[r] as f64),
                        Some(steps as f64),
                        Some(now.duration_since(last_row[r]).as_secs_f64()),
                        Some(open.reward[i]),
                        Some(open.truth[i]),
                        Some(fb.total as f64),
                        Some(fb.labeled as f64),
                        Some(fb.noisy as f64),
                        pick(m.map(|m| &m.batch_reward)),
                        pick(m.map(|m| &m.critic_loss)),
                        pick(m.map(|m| &m.actor_loss)),
                        pick(m.map(|m| &m.alpha_loss)),
                        pick(m.map(|m| &m.alpha_value)),
                        pick(m.map(|m| &m.actor_entropy)),
                    ])?;
                    last_row[r] = now;
                    open.restart(i, r);
                }
            }
        }
        obs = res.obs;

        if steps >= next_eval || steps >= total {
            let t_eval = Instant::now();
            let results = evaluate(eval_env.as_mut(), &spec, n_eval, runs, |o| sac.act(o, n_eval, None))?;
            let budgets = prefs.as_ref().map_or_else(|| vec![Budget::default(); runs], |p| p.budgets.clone());
            let mut logs = RunLogs { train: &mut train_logs, eval: &mut eval_logs, summaries: &mut summaries };
            logs.evaluation(results, steps, &episodes, &budgets, &spec)?;
            while next_eval <= steps {
                next_eval += cfg.run.eval_every;
            }
            timing.eval += t_eval.elapsed().as_secs_f64();
        }
        // SIGINT/SIGTERM: checkpoint now (a sweep) and stop; `qpa sweep --resume` goes on from here. A sweep
        // also checkpoints when the next step begins with a session: a stop request inside that session's
        // reward training (minutes for SURF on the GPU) then ends it there, and the resume runs it again.
        let stop = crate::stop::requested();
        let session_next = prefs.as_ref().is_some_and(|p| {
            steps > cfg.run.seed_steps && session_due(cfg, steps, pref_start, first_done, last_session, p.any_budget_left())
        });
        if let Some(c) = opts.checkpoint.as_ref().filter(|_| (steps >= next_ckpt || stop.is_some() || session_next) && steps < total) {
            let state = LoopState {
                steps,
                next_eval,
                first_done,
                last_session,
                episodes: episodes.clone(),
                obs: obs.clone(),
                open: open.clone(),
                ent_std: ent_std.clone(),
                act_rngs: act_rngs.clone(),
                replay_rngs: replay_rngs.clone(),
                last: last.clone(),
                pending: pending.as_ref().map(|m| m.to_host()),
                records: RunRecords::capture(&summaries, &mut train_logs, &mut eval_logs)?,
            };
            let ps = match prefs.as_mut() {
                Some(p) => Some(p.snapshot()?),
                None => None,
            };
            let (sac_state, env_state, eval_state) = (sac.snapshot(), env.save_state()?, eval_env.save_state()?);
            let parts = CheckpointParts {
                runs: &run_names,
                state: &state,
                sac: &sac_state,
                replay: &replay,
                env: &env_state,
                eval_env: &eval_state,
                prefs: ps.as_ref(),
            };
            GroupCheckpoint::save(&parts, &c.path)?;
            while next_ckpt <= steps {
                next_ckpt += every;
            }
        }
        if let Some(signal) = stop.filter(|_| steps < total) {
            let so_far = timing.so_far(t_start, steps - steps_from);
            return Err(stopped(signal, steps, &so_far, opts, &bar, &mut train_logs, &mut eval_logs));
        }
        if let Some((r, at)) = opts.poison
            && steps == at
        {
            let n = replay.len(r);
            replay.relabel(r, &vec![f32::NAN; n]);
        }
        report(opts, steps, e, total, || timing.so_far(t_start, steps - steps_from).line());
        bar.set_position(steps.min(total));
    }
    close(&bar, &mut train_logs, &mut eval_logs)?;
    let timing = timing.so_far(t_start, steps - steps_from);
    for s in summaries.iter_mut() {
        s.timing = timing.clone();
        s.timing_at_mark = timing_at_mark.clone();
    }
    if let Some(p) = &prefs {
        summaries.iter_mut().enumerate().for_each(|(r, s)| s.labels = p.labels(r).to_vec());
    }
    Ok(summaries)
}

/// The episode each environment is in: running returns and run-local episode ids.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct OpenEpisodes {
    /// `[R·E]` return under the agent's reward so far.
    reward: Vec<f64>,
    /// `[R·E]` ground-truth return so far.
    truth: Vec<f64>,
    /// `[R·E]` run-local id of the episode.
    id: Vec<u64>,
    /// `[R]` the id the run's next episode gets.
    next_id: Vec<u64>,
}

impl OpenEpisodes {
    fn new(runs: usize, envs_per_run: usize) -> Self {
        let n = runs * envs_per_run;
        OpenEpisodes {
            reward: vec![0.0; n],
            truth: vec![0.0; n],
            id: (0..n).map(|i| (i % envs_per_run) as u64).collect(),
            next_id: vec![envs_per_run as u64; runs],
        }
    }

    /// Env `i` (of run `r`) starts a new episode.
    fn restart(&mut self, i: usize, r: usize) {
        self.reward[i] = 0.0;
        self.truth[i] = 0.0;
        self.id[i] = self.next_id[r];
        self.next_id[r] += 1;
    }
}

/// The training loop's own state.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LoopState {
    pub steps: u64,
    pub next_eval: u64,
    pub first_done: bool,
    pub last_session: u64,
    pub episodes: Vec<u64>,
    pub obs: Vec<f32>,
    pub open: OpenEpisodes,
    pub ent_std: RunningStd,
    pub act_rngs: Vec<Rng>,
    pub replay_rngs: Vec<Rng>,
    pub last: Option<HostMetrics>,
    pub pending: Option<HostMetrics>,
    pub records: RunRecords,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct GroupCheckpoint {
    pub version: u32,
    /// The run directories' names, in batch order: a checkpoint only resumes the group it was made by.
    pub runs: Vec<String>,
    pub state: LoopState,
    pub sac: SacState,
    pub replay: ReplayBuffer,
    pub env: Vec<u8>,
    pub eval_env: Vec<u8>,
    pub prefs: Option<PrefsState>,
}

/// What [`GroupCheckpoint`] holds, borrowed from the running group: saving copies nothing (the replay
/// buffers are the bulk of a checkpoint). Preceded by the version, it has [`GroupCheckpoint`]'s fields in
/// the same order, and postcard encodes a struct as its fields in order, so it reads back as one.
#[derive(Serialize)]
pub struct CheckpointParts<'a> {
    pub runs: &'a [String],
    pub state: &'a LoopState,
    pub sac: &'a SacState,
    pub replay: &'a ReplayBuffer,
    pub env: &'a [u8],
    pub eval_env: &'a [u8],
    pub prefs: Option<&'a PrefsState>,
}

impl GroupCheckpoint {
    /// Write `parts` atomically, streamed: `path.tmp`, fsync, rename over `path`, fsync the directory.
    pub fn save(parts: &CheckpointParts, path: &Path) -> Result<()> {
        checkpoint::write_atomic(&(VERSION, parts), path)
    }

    /// Read a checkpoint made by the group whose run directories are `runs`.
    pub fn load(path: &Path, runs: &[String]) -> Result<Self> {
        let ck: GroupCheckpoint = checkpoint::read(path)?;
        checkpoint::check(path, &ck.runs, runs)?;
        Ok(ck)
    }
}

/// Stop every run whose latest update produced a non-finite loss or temperature: record why in its
/// summary and `error.txt`. Runs share no arithmetic, so the others go on unaffected.
fn stop_diverged_runs(m: &HostMetrics, step: u64, summaries: &mut [RunSummary]) -> Result<()> {
    stop_non_finite(&[("critic_loss", &m.critic_loss), ("actor_loss", &m.actor_loss), ("alpha_value", &m.alpha_value)], step, summaries)
}

/// One SAC update with fresh policy noise from the runs' replay streams; records losses when tracing.
fn sac_update(
    sac: &mut Sac,
    batch: &qpa_core::replay::Batch,
    rngs: &mut [Rng],
    act_dim: usize,
    opts: &TrainOptions,
    summaries: &mut [RunSummary],
) -> qpa_learn::sac::UpdateMetrics {
    let noise_next = normals(rngs, batch.batch * act_dim);
    let noise_pi = normals(rngs, batch.batch * act_dim);
    let metrics = sac.update(batch, noise_next, noise_pi);
    if opts.trace_losses {
        let h = metrics.to_host();
        for (r, s) in summaries.iter_mut().enumerate() {
            let al = h.actor_loss.get(r).copied().unwrap_or(f32::NAN);
            s.loss_trace.push([h.critic_loss[r], al]);
        }
    }
    metrics
}

/// `per_run` uniform values in [-1, 1] for each run, run-major.
fn uniform_actions(rngs: &mut [Rng], per_run: usize) -> Vec<f32> {
    rngs.iter_mut().flat_map(|rng| (0..per_run).map(|_| rng.random_range(-1.0f32..=1.0)).collect::<Vec<_>>()).collect()
}

/// `per_run` standard-normal values for each run, run-major.
pub(crate) fn normals(rngs: &mut [Rng], per_run: usize) -> Vec<f32> {
    rngs.iter_mut().flat_map(|rng| (0..per_run).map(|_| StandardNormal.sample(rng)).collect::<Vec<f32>>()).collect()
}

/// The step of the first preference session: after the random seed steps and, for the methods that learn
/// from preferences, PEBBLE's unsupervised pretraining.
pub fn preference_start(cfg: &Config) -> u64 {
    cfg.run.seed_steps + if uses_preferences(cfg) { cfg.pebble.unsup_steps } else { 0 }
}

/// Whether the step at `steps` (past the seed steps) runs a feedback session, by PEBBLE's schedule: the first
/// once unsupervised pretraining is over, then one every `query.every` steps while budget is left.
fn session_due(cfg: &Config, steps: u64, pref_start: u64, first_done: bool, last_session: u64, budget_left: bool) -> bool {
    steps > pref_start && (!first_done || (budget_left && steps - last_session >= cfg.query.every))
}

/// The error a group ends with on a stop request at `steps`, its checkpoint (in a sweep) the one for that
/// step: where this process's time went printed as a finished group prints it (a GPU call's groups always
/// stop), the progress bar cleared and every log flushed.
fn stopped(
    signal: crate::stop::Signal,
    steps: u64,
    so_far: &Timing,
    opts: &TrainOptions,
    bar: &ProgressBar,
    train_logs: &mut [CsvLog],
    eval_logs: &mut [CsvLog],
) -> anyhow::Error {
    eprintln!("until the stop: {}", so_far.line());
    if let Err(e) = close(bar, train_logs, eval_logs) {
        return e;
    }
    let checkpoint = opts.checkpoint.as_ref().map(|c| c.path.clone());
    crate::stop::Stopped { signal, step: Some(steps), checkpoint, labelling: false }.into()
}
