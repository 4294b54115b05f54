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
use indicatif::{ProgressBar, ProgressStyle};
use rand::Rng as _;
use rand_distr::{Distribution, StandardNormal};

use qpa_core::config::{Config, RunPlan};
use qpa_core::query::Budget;
use qpa_core::replay::ReplayBuffer;
use qpa_core::rng::{Rng, Stream, stream};
use qpa_env::{BatchEnv, EnvSpec};
use qpa_learn::sac::{HostMetrics, Sac};

use qpa_learn::entropy::{RunningStd, knn_distance};

use crate::checkpoint::{CheckpointParts, CheckpointSpec, GroupCheckpoint, LoopState, RunRecords, open_logs};
use crate::csvlog::CsvLog;
use crate::pref::{Prefs, SessionStopped, uses_preferences};

/// One finished evaluation of one run.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EvalResult {
    pub step: u64,
    /// Mean ground-truth return over the evaluation episodes.
    pub true_return: f64,
    /// Mean over episodes of each info value at the episode's last step (`final_<name>`).
    pub final_info: Vec<f64>,
}

/// What a run leaves besides its files.
#[derive(Debug, Clone)]
pub struct RunSummary {
    pub dir: PathBuf,
    pub seed: u64,
    pub evals: Vec<EvalResult>,
    /// Per-run losses of every update, when asked for (tests compare runs alone and in a batch).
    pub loss_trace: Vec<[f32; 2]>,
    /// Environments reset because their state went non-finite (`env/nan_resets`): training environments
    /// and evaluation episodes (those also in `eval.csv`'s `diverged_episodes`).
    pub nan_resets: u64,
    /// Why the run stopped early (a non-finite loss or parameter), if it did; also in `error.txt`.
    pub error: Option<String>,
    /// Wall-clock seconds of the group's loop by phase (the same for every run of a group).
    pub timing: Timing,
    /// `timing` as it stood when the loop reached [`TrainOptions::mark_step`] (`total` then: the loop's
    /// seconds so far), where one was asked for and reached.
    pub timing_at_mark: Option<Timing>,
    /// y of every pair in the run's preference buffer at the end, in labelling order (empty for SAC).
    pub labels: Vec<f32>,
}

impl RunSummary {
    /// A run that has not trained yet.
    pub fn new(dir: PathBuf, seed: u64) -> Self {
        RunSummary {
            dir,
            seed,
            evals: vec![],
            loss_trace: vec![],
            nan_resets: 0,
            error: None,
            timing: Timing::default(),
            timing_at_mark: None,
            labels: vec![],
        }
    }
}

/// The training and the evaluation environments of a group: `run.envs_per_run` and `run.eval_episodes`
/// per run, each environment's resets drawn from its run's own stream.
pub(crate) fn make_envs(cfg: &Config, seeds: &[u64]) -> Result<(Box<dyn BatchEnv>, Box<dyn BatchEnv>)> {
    let (e, n_eval) = (cfg.run.envs_per_run as u64, cfg.run.eval_episodes as u64);
    let env_seeds: Vec<u64> = seeds.iter().flat_map(|&s| (0..e).map(move |i| env_seed(s, Stream::Env, i))).collect();
    let eval_seeds: Vec<u64> = seeds.iter().flat_map(|&s| (0..n_eval).map(move |i| env_seed(s, Stream::EvalEnv, i))).collect();
    let python_path = python_path();
    let env_opts = qpa_env::EnvOptions {
        task: &cfg.run.task,
        // `auto` decides on the training batch; the evaluation environments follow it
        backend: crate::env_backend::choose(cfg, env_seeds.len()),
        solver: cfg.env.solver.name(),
        episode_len: cfg.env.episode_len,
        threads: cfg.env.threads,
        python_path: &python_path,
        host: (&cfg.env).into(),
    };
    Ok((qpa_env::make(&env_opts, &env_seeds)?, qpa_env::make(&env_opts, &eval_seeds)?))
}

/// Where a group's wall-clock time went. A GPU computes asynchronously: queued update work is waited
/// for by the next read-back (usually the next `act`), so `act` absorbs some of `updates` there.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Timing {
    pub env: f64,
    pub act: f64,
    pub updates: f64,
    pub sessions: f64,
    pub eval: f64,
    pub total: f64,
    /// Environment steps per run this process trained (a resumed group counts from its checkpoint's step).
    pub steps: u64,
}

impl Timing {
    /// This timing with the loop's wall-clock since `start` and the `steps` per run it trained.
    pub fn so_far(&self, start: Instant, steps: u64) -> Timing {
        Timing { total: start.elapsed().as_secs_f64(), steps, ..self.clone() }
    }

    /// What the loop spent after `earlier` (a copy of this timing taken sooner), part by part.
    pub fn since(&self, earlier: &Timing) -> Timing {
        Timing {
            env: self.env - earlier.env,
            act: self.act - earlier.act,
            updates: self.updates - earlier.updates,
            sessions: self.sessions - earlier.sessions,
            eval: self.eval - earlier.eval,
            total: self.total - earlier.total,
            steps: self.steps - earlier.steps,
        }
    }

    pub fn line(&self) -> String {
        let pct = |x: f64| 100.0 * x / self.total.max(1e-9);
        format!(
            "{} steps per run in {:.1} s ({:.0} steps/s per run): env {:.0}%, act {:.0}%, updates {:.0}%, sessions {:.0}%, eval {:.0}%",
            self.steps,
            self.total,
            self.steps as f64 / self.total.max(1e-9),
            pct(self.env),
            pct(self.act),
            pct(self.updates),
            pct(self.sessions),
            pct(self.eval)
        )
    }
}

/// Options of a training call that are not part of the config.
#[derive(Debug, Clone, Default)]
pub struct TrainOptions {
    pub progress: bool,
    /// Record every update's (critic, actor) loss per run in [`RunSummary::loss_trace`].
    pub trace_losses: bool,
    /// Fault injection for tests: at environment step `.1`, overwrite run `.0`'s replay rewards with NaN.
    pub poison: Option<(usize, u64)>,
    /// Save the group every so many steps (and go on from that file when `resume` and it exists).
    pub checkpoint: Option<CheckpointSpec>,
    pub resume: bool,
    /// Keep a copy of the loop's timing when it first reaches this step (`qpa bench --iteration`: the
    /// steady cost per step is what the loop spends after the mark).
    pub mark_step: Option<u64>,
    /// Print the loop's timing so far to stderr every so many steps (a log that is not a terminal shows no
    /// progress bar: `qpa bench --iteration` reports this way, so a cut-off call still says how far it got).
    pub report_every: Option<u64>,
}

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

/// The logs of a group's runs, as the training loops write them.
pub(crate) struct RunLogs<'a> {
    pub train: &'a mut [CsvLog],
    pub eval: &'a mut [CsvLog],
    pub summaries: &'a mut [RunSummary],
}

impl RunLogs<'_> {
    /// One evaluation of every run still going: its `eval.csv` row (both logs flushed) and its summary.
    pub fn evaluation(&mut self, results: Vec<Evaluation>, steps: u64, episodes: &[u64], budgets: &[Budget], spec: &EnvSpec) -> Result<()> {
        for (r, e) in results.into_iter().enumerate() {
            if self.summaries[r].error.is_some() {
                continue;
            }
            let (ret, info) = (e.mean_return, e.mean_info);
            if e.diverged > 0 {
                let s = &mut self.summaries[r];
                s.nan_resets += e.diverged as u64;
                eprintln!(
                    "warning: run {} (seed {}): {} evaluation episode(s) at step {steps} diverged (non-finite physics); {}",
                    s.dir.display(),
                    s.seed,
                    e.diverged,
                    if e.diverged < e.episodes {
                        "left out of the means"
                    } else {
                        "every one did: the return is the mean of the returns up to the divergence, the final info is empty"
                    }
                );
            }
            let fb = budgets[r];
            let mut row = vec![
                Some(episodes[r] as f64),
                Some(steps as f64),
                Some(ret),
                Some(ret),
                Some(fb.total as f64),
                Some(fb.labeled as f64),
                Some(e.diverged as f64),
            ];
            // no episode reached its end: no final info (an empty cell, not a made-up value)
            row.extend(spec.eval_values(&info).into_iter().map(|v| v.is_finite().then_some(v)));
            self.eval[r].row(&row)?;
            self.eval[r].flush()?;
            self.train[r].flush()?;
            self.summaries[r].evals.push(EvalResult { step: steps, true_return: ret, final_info: info });
        }
        Ok(())
    }
}

/// Stop every run whose latest update produced a non-finite loss or temperature: record why in its
/// summary and `error.txt`. Runs share no arithmetic, so the others go on unaffected.
fn stop_diverged_runs(m: &HostMetrics, step: u64, summaries: &mut [RunSummary]) -> Result<()> {
    stop_non_finite(&[("critic_loss", &m.critic_loss), ("actor_loss", &m.actor_loss), ("alpha_value", &m.alpha_value)], step, summaries)
}

/// Stop every run whose value in one of the named per-run `checks` is not finite, naming the first such.
pub(crate) fn stop_non_finite(checks: &[(&str, &[f32])], step: u64, summaries: &mut [RunSummary]) -> Result<()> {
    let bad = (0..summaries.len())
        .filter_map(|r| {
            let (name, v) = checks.iter().find(|(_, v)| v.get(r).is_some_and(|x| !x.is_finite()))?;
            Some((r, format!("non-finite {name} ({}) by step {step}", v[r])))
        })
        .collect();
    stop_runs(bad, summaries)
}

/// [`stop_run`] for each `(run, why)` whose run is still going.
pub(crate) fn stop_runs(which: Vec<(usize, String)>, summaries: &mut [RunSummary]) -> Result<()> {
    for (r, why) in which {
        if summaries[r].error.is_none() {
            stop_run(&mut summaries[r], why)?;
        }
    }
    Ok(())
}

/// Stop run `s` because of `why`: the reason goes to its summary, `error.txt` and stderr; it logs nothing
/// more, and its slot keeps computing, contained to itself.
pub(crate) fn stop_run(s: &mut RunSummary, why: String) -> Result<()> {
    let msg = format!("run {} (seed {}): {why}; run stopped", s.dir.display(), s.seed);
    std::fs::write(s.dir.join("error.txt"), format!("{msg}\n")).with_context(|| format!("cannot write {}/error.txt", s.dir.display()))?;
    eprintln!("error: {msg}");
    s.error = Some(msg);
    Ok(())
}

/// Set every non-finite value of `actions` (`per_run` values a run, run-major) to 0 and return the runs
/// that had one. A diverged run's actor gives NaN actions, and a physics engine given a NaN control
/// raises (dm_control's `PhysicsError`), which would end every run of the group.
pub(crate) fn zero_non_finite_actions(actions: &mut [f32], per_run: usize) -> Vec<usize> {
    let mut runs = Vec::new();
    for (r, chunk) in actions.chunks_mut(per_run).enumerate() {
        let mut bad = false;
        for x in chunk.iter_mut().filter(|x| !x.is_finite()) {
            *x = 0.0;
            bad = true;
        }
        if bad {
            runs.push(r);
        }
    }
    runs
}

/// [`zero_non_finite_actions`] in a training loop: a run with a non-finite action that is still going
/// stops (its actor diverged before its losses were read back, at its episode's end).
pub(crate) fn contain_non_finite_actions(actions: &mut [f32], per_run: usize, step: u64, summaries: &mut [RunSummary]) -> Result<()> {
    let bad = zero_non_finite_actions(actions, per_run);
    stop_runs(bad.into_iter().map(|r| (r, format!("non-finite action at step {step} (its networks diverged)"))).collect(), summaries)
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

/// One run's evaluation: the mean return and the mean final info values over its episodes that ended,
/// and how many of its episodes diverged (non-finite physics, reset by the environment mid-episode).
/// Where every episode diverged, `mean_return` is the mean of the returns up to the divergence and
/// `mean_info` is NaN (no episode reached a final step).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Evaluation {
    pub mean_return: f64,
    pub mean_info: Vec<f64>,
    pub episodes: usize,
    pub diverged: usize,
}

/// Run every run's evaluation episodes in parallel with the deterministic actions `policy` gives for
/// `[R, n, obs]` observations. An episode whose physics went non-finite ends there (the environment reset
/// it, so it would otherwise run past the time limit) and is left out of its run's means, as the
/// simulator's failure and not the policy's return; only where every episode of a run diverged does the
/// return fall back to the returns up to the divergence (the final info is then NaN).
pub(crate) fn evaluate(
    env: &mut dyn BatchEnv,
    spec: &EnvSpec,
    n: usize,
    runs: usize,
    mut policy: impl FnMut(Vec<f32>) -> Vec<f32>,
) -> Result<Vec<Evaluation>> {
    let k = spec.info_names.len();
    let mut obs = env.reset();
    let mut ret = vec![0f64; runs * n];
    let mut info = vec![0f64; runs * n * k];
    let mut done = vec![false; runs * n];
    let mut diverged = vec![false; runs * n];
    let mut guard = 0;
    while !done.iter().all(|d| *d) {
        let mut actions = policy(obs.clone());
        // a stopped (diverged) run's NaN actions would make the physics raise
        let per_run = actions.len() / runs.max(1);
        zero_non_finite_actions(&mut actions, per_run);
        let res = env.step(&actions)?;
        for i in 0..runs * n {
            if done[i] {
                continue;
            }
            if res.diverged(i) {
                (done[i], diverged[i]) = (true, true);
                continue;
            }
            ret[i] += res.reward[i] as f64;
            if res.terminated[i] || res.truncated[i] {
                done[i] = true;
                for j in 0..k {
                    info[i * k + j] = res.info[i * k + j] as f64;
                }
            }
        }
        obs = res.obs;
        guard += 1;
        if guard > spec.episode_len + 1 {
            bail!("evaluation ran past the episode length ({}) without every episode ending", spec.episode_len);
        }
    }
    Ok((0..runs)
        .map(|r| {
            let eps = r * n..(r + 1) * n;
            let ended: Vec<usize> = eps.clone().filter(|&i| !diverged[i]).collect();
            let mean = |of: &[usize], f: &dyn Fn(usize) -> f64| of.iter().map(|&i| f(i)).sum::<f64>() / of.len() as f64;
            let returned = if ended.is_empty() { eps.collect() } else { ended.clone() };
            Evaluation {
                mean_return: mean(&returned, &|i| ret[i]),
                // an empty `ended` gives 0 / 0 = NaN: no final info exists
                mean_info: (0..k).map(|j| mean(&ended, &|i| info[i * k + j])).collect(),
                episodes: n,
                diverged: n - ended.len(),
            }
        })
        .collect())
}

/// Where `jax_env/` is imported from: `QPA_PYTHON_PATH`, else this source tree's root.
pub(crate) fn python_path() -> String {
    std::env::var("QPA_PYTHON_PATH").unwrap_or_else(|_| concat!(env!("CARGO_MANIFEST_DIR"), "/../..").to_string())
}

pub(crate) fn env_seed(seed: u64, s: Stream, i: u64) -> u64 {
    stream(seed, s, i).random()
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
pub(crate) fn preference_start(cfg: &Config) -> u64 {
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

/// The end of a training loop, finished or stopped: the progress bar cleared, every log flushed.
pub(crate) fn close(bar: &ProgressBar, train_logs: &mut [CsvLog], eval_logs: &mut [CsvLog]) -> Result<()> {
    bar.finish_and_clear();
    for log in train_logs.iter_mut().chain(eval_logs.iter_mut()) {
        log.flush()?;
    }
    Ok(())
}

/// [`TrainOptions::report_every`]'s line, when `steps` (just advanced by `e`) crossed a multiple of it.
pub(crate) fn report(opts: &TrainOptions, steps: u64, e: usize, total: u64, line: impl FnOnce() -> String) {
    if opts.report_every.is_some_and(|k| k > 0 && steps / k != steps.saturating_sub(e as u64) / k) {
        eprintln!("step {steps}/{total}: {}", line());
    }
}

pub(crate) fn progress_bar(show: bool, total: u64, runs: usize) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{{elapsed_precise}} [{{bar:40}}] {{pos}}/{{len}} steps x {runs} runs  {{per_sec}}  eta {{eta}}"
        ))
        .expect("static template"),
    );
    bar
}

/// Create the run directories of `plans` under `out`, each with its resolved `config.toml`. Checks every
/// directory first: if any exists, nothing is created and nothing is overwritten.
pub fn create_run_dirs(out: &Path, plans: &[RunPlan]) -> Result<Vec<PathBuf>> {
    let dirs: Vec<PathBuf> = plans.iter().map(|p| out.join(p.dir_name())).collect();
    for d in &dirs {
        if d.exists() {
            bail!("run directory {} already exists: choose another --out or move it away (nothing was written)", d.display());
        }
    }
    for (d, p) in dirs.iter().zip(plans) {
        std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?;
        let text = toml::to_string(&p.config).context("serialising the resolved config")?;
        std::fs::write(d.join("config.toml"), text).with_context(|| format!("cannot write {}/config.toml", d.display()))?;
    }
    Ok(dirs)
}

/// Split plans into groups that can share one batch, keeping the config's order.
pub fn group_plans(plans: Vec<RunPlan>) -> Vec<Vec<RunPlan>> {
    let mut groups: Vec<(String, Vec<RunPlan>)> = Vec::new();
    for p in plans {
        let key = p.batch_key();
        match groups.iter_mut().find(|(k, _)| *k == key) {
            Some((_, g)) => g.push(p),
            None => groups.push((key, vec![p])),
        }
    }
    groups.into_iter().map(|(_, g)| g).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use qpa_env::StepResult;

    /// Reward 1 a step, a 5-step time limit, one info value (the step of the episode); the environments in
    /// `diverge_at` (env, step) go non-finite at that step of their episode and are reset by the environment
    /// (their clock starts again), as jax_env does.
    struct Diverging {
        spec: EnvSpec,
        t: Vec<usize>,
        diverge_at: Vec<(usize, usize)>,
    }

    impl BatchEnv for Diverging {
        fn spec(&self) -> &EnvSpec {
            &self.spec
        }
        fn num_envs(&self) -> usize {
            self.t.len()
        }
        fn reset(&mut self) -> Vec<f32> {
            self.t.iter_mut().for_each(|t| *t = 0);
            vec![0.0; self.t.len()]
        }
        fn step(&mut self, actions: &[f32]) -> qpa_env::Result<StepResult> {
            // as dm_control's physics: a non-finite control raises
            if let Some(i) = actions.iter().position(|x| !x.is_finite()) {
                return Err(qpa_env::EnvError::Python(format!("PhysicsError: non-finite control of env {i}")));
            }
            let n = self.t.len();
            let mut res = StepResult {
                next_obs: vec![0.0; n],
                obs: vec![0.0; n],
                reward: vec![1.0; n],
                terminated: vec![false; n],
                truncated: vec![false; n],
                info: vec![0.0; n],
                nan_reset: vec![false; n],
            };
            for i in 0..n {
                self.t[i] += 1;
                res.info[i] = self.t[i] as f32;
                if self.diverge_at.contains(&(i, self.t[i])) {
                    (res.nan_reset[i], res.reward[i], res.info[i], self.t[i]) = (true, f32::NAN, f32::NAN, 0);
                } else if self.t[i] == self.spec.episode_len {
                    (res.truncated[i], self.t[i]) = (true, 0);
                }
            }
            Ok(res)
        }
    }

    #[test]
    fn an_evaluation_episode_whose_physics_diverged_ends_there_and_is_left_out_of_the_means() {
        let spec = EnvSpec { name: "diverging".into(), obs_dim: 1, act_dim: 1, episode_len: 5, info_names: vec!["t".into()] };
        // run 0: its first episode diverges at step 3; run 1: both of its episodes diverge (steps 2 and 4)
        let mut env = Diverging { spec: spec.clone(), t: vec![0; 4], diverge_at: vec![(0, 3), (2, 2), (3, 4)] };
        let out = evaluate(&mut env, &spec, 2, 2, |o| vec![0.0; o.len()]).unwrap();
        assert_eq!(out[0], Evaluation { mean_return: 5.0, mean_info: vec![5.0], episodes: 2, diverged: 1 });
        // every episode diverged: the return is the mean of the returns before the divergence, (1 + 3) / 2,
        // and there is no final info
        assert_eq!((out[1].mean_return, out[1].episodes, out[1].diverged), (2.0, 2, 2));
        assert!(out[1].mean_info[0].is_nan());

        // eval.csv: the count of diverged episodes, an empty final info where none ended; env/nan_resets
        let tmp = tempfile::tempdir().unwrap();
        let dirs: Vec<PathBuf> = (0..2).map(|r| tmp.path().join(format!("run{r}"))).collect();
        dirs.iter().for_each(|d| std::fs::create_dir(d).unwrap());
        let (mut train, mut eval) = open_logs(&dirs, &spec.eval_columns(), None).unwrap();
        let mut summaries: Vec<RunSummary> = dirs.iter().map(|d| RunSummary::new(d.clone(), 0)).collect();
        summaries[0].nan_resets = 4; // from training
        let mut logs = RunLogs { train: &mut train, eval: &mut eval, summaries: &mut summaries };
        logs.evaluation(out, 100, &[7, 8], &[Budget::new(10, 5); 2], &spec).unwrap();
        let rows: Vec<String> = dirs.iter().map(|d| std::fs::read_to_string(d.join("eval.csv")).unwrap()).collect();
        assert_eq!(
            rows[0],
            "episode,step,episode_reward,true_episode_reward,total_feedback,labeled_feedback,diverged_episodes,final_t\n7,100,5,5,0,0,1,5\n"
        );
        assert_eq!(rows[1].lines().nth(1), Some("8,100,2,2,0,0,2,"));
        assert_eq!((summaries[0].nan_resets, summaries[1].nan_resets), (5, 2));
        assert_eq!(summaries[1].evals[0].true_return, 2.0);
    }

    #[test]
    fn a_diverged_runs_nan_actions_step_the_physics_as_zeros_and_stop_that_run_alone() {
        let tmp = tempfile::tempdir().unwrap();
        let mut summaries: Vec<RunSummary> = (0..3)
            .map(|r| {
                let d = tmp.path().join(format!("run{r}"));
                std::fs::create_dir(&d).unwrap();
                RunSummary::new(d, r as u64)
            })
            .collect();
        // 2 values a run; run 1's actor diverged, run 2 had stopped before
        summaries[2].error = Some("stopped earlier".into());
        let mut actions = vec![0.5, -0.25, f32::NAN, 0.75, f32::INFINITY, f32::NAN];
        contain_non_finite_actions(&mut actions, 2, 1234, &mut summaries).unwrap();
        assert_eq!(actions, vec![0.5, -0.25, 0.0, 0.75, 0.0, 0.0]);
        assert!(summaries[0].error.is_none());
        let why = summaries[1].error.clone().unwrap();
        assert!(why.contains("non-finite action at step 1234") && why.contains("seed 1"), "{why}");
        assert_eq!(std::fs::read_to_string(summaries[1].dir.join("error.txt")).unwrap(), format!("{why}\n"));
        assert_eq!(summaries[2].error.as_deref(), Some("stopped earlier"));
        assert!(!summaries[2].dir.join("error.txt").exists());

        // an evaluation of the batch goes on where one run's policy gives NaN (the physics raises on NaN)
        let spec = EnvSpec { name: "diverging".into(), obs_dim: 1, act_dim: 1, episode_len: 5, info_names: vec!["t".into()] };
        let mut env = Diverging { spec: spec.clone(), t: vec![0; 4], diverge_at: vec![] };
        let out = evaluate(&mut env, &spec, 2, 2, |o| vec![0.1, 0.2, f32::NAN, f32::NAN][..o.len()].to_vec()).unwrap();
        assert_eq!((out[0].mean_return, out[1].mean_return), (5.0, 5.0));
    }
}
