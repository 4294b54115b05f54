//! The SAC methods' training loop (SAC, PEBBLE, SURF, QPA, MRN, RUNE): a [`Group`] of runs that share
//! network shapes trains as one batch, owning the learner, the environments, the replay buffer and the
//! feedback side. [`Group::step`] is one iteration of the paper's Algorithm 1 for every run; evaluation,
//! checkpoints, saves of every run's networks (`crate::saved`), stop requests and the progress bar wrap it
//! ([`train_group`]), and each part of the step keeps its own time ([`Timing`]).
//!
//! Per iteration every run's `E` environments take one step; after `run.seed_steps` environment steps
//! each step is preceded by `E × sac.updates_per_step` batched SAC updates. Evaluation runs all of a run's
//! `run.eval_episodes` deterministic episodes in parallel every `run.eval_every` steps and at the end.

use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::bail;
use crate::error::{Context, Result};
use burn::tensor::Device;
use indicatif::ProgressBar;

use qpa_core::config::{Config, InitPart, Method, RunPlan};
use qpa_core::query::Budget;
use qpa_core::replay::{Batch, ReplayBuffer};
use qpa_env::{BatchEnv, EnvSpec, StepResult, Stepping};
use qpa_learn::entropy::knn_distance;
use qpa_learn::sac::{PreparedUpdate, QueuedActions, Sac};

use crate::checkpoint::CheckpointSpec;
use crate::envs::make_envs;
use crate::eval::evaluate;
use crate::feedback::{Feedback, uses_preferences};
use crate::noise::{normals, uniform_actions};
use crate::options::TrainOptions;
use crate::progress::{Part, StepTrace, Timing, close, progress_bar, report};
use crate::qpa;
use crate::runs::{RunLogs, RunSummary};
use crate::saved::{self, SavedAgent};
use crate::stop::{self, Signal, Stopped};

mod state;

pub use state::{CheckpointParts, GroupCheckpoint, LoopState, OpenEpisodes, Pending};

/// Train runs that share a batch key, each writing into its own directory (which must exist): from the
/// checkpoint `opts.checkpoint` names where `opts.resume` and it exists, else from the start.
pub fn train_group(plans: &[RunPlan], dirs: &[PathBuf], device: &Device, opts: &TrainOptions) -> Result<Vec<RunSummary>> {
    let mut group = match &opts.checkpoint {
        Some(c) if opts.resume && c.path.exists() => {
            let ck = GroupCheckpoint::load(&c.path, &plans.iter().map(|p| p.dir_name()).collect::<Vec<_>>())?;
            Group::resume(plans, dirs, device, opts, ck)?
        }
        _ => Group::new(plans, dirs, device, opts)?,
    };
    let bar = progress_bar(opts.progress, group.cfg.run.total_steps, plans.len());
    // (a group started from a saved agent evaluates it at step 0 first)
    group.evaluate_if_due()?;
    let mut at_mark = None;
    while !group.done() {
        if at_mark.is_none() && opts.mark_step.is_some_and(|m| group.state.steps >= m) {
            at_mark = Some(group.timing());
        }
        if let Err(e) = group.step() {
            if !e.is_session_stop() {
                return Err(e);
            }
            // the checkpoint is the one made just before this session: the resume runs it again
            let signal = stop::requested().expect("a session stops inside only on a stop request");
            return Err(group.stopped(signal, &bar));
        }
        group.evaluate_if_due()?;
        group.save_if_due()?;
        // SIGINT/SIGTERM: checkpoint now (a sweep) and stop; `qpa sweep --resume` goes on from here
        let signal = stop::requested();
        group.checkpoint_if_due(signal.is_some())?;
        if let Some(signal) = signal.filter(|_| !group.done()) {
            return Err(group.stopped(signal, &bar));
        }
        #[cfg(feature = "fault-injection")]
        group.poison_if_due(opts);
        let steps = group.state.steps;
        report(opts, steps, group.cfg.run.envs_per_run, group.cfg.run.total_steps, || group.timing().line());
        bar.set_position(steps.min(group.cfg.run.total_steps));
    }
    group.finish(&bar, at_mark)
}

/// r̂ of this step's transitions `[R·E]`, and for RUNE the ensemble's std `[R·E]` (the bonus before its weight).
type Learned = (Vec<f32>, Option<Vec<f32>>);

/// A step's actions before they are read: drawn on the host, or queued on the device.
enum Queued {
    Host(Vec<f32>),
    Device(Box<QueuedActions>),
}

/// A group of runs that trains as one batch: its learner, environments, replay buffer, feedback side,
/// state and logs.
pub struct Group {
    cfg: Config,
    /// The run directories' names, in batch order (a checkpoint resumes only its own group).
    names: Vec<String>,
    /// The run directories, in batch order.
    dirs: Vec<PathBuf>,
    /// Each run's own config (its `config.toml`), kept with its saved networks.
    configs: Vec<Config>,
    spec: EnvSpec,
    env: Box<dyn BatchEnv>,
    eval_env: Box<dyn BatchEnv>,
    sac: Sac,
    replay: ReplayBuffer,
    /// The preference side: teachers, query buffers, the reward model, the sessions (`None`: SAC on the
    /// task's reward).
    feedback: Option<Feedback>,
    state: LoopState,
    logs: RunLogs,
    /// The step after which the first session comes: seed steps, then PEBBLE's unsupervised steps.
    pref_start: u64,
    checkpoint: Option<CheckpointSpec>,
    next_checkpoint: u64,
    /// The step of the next `run.save_every` save of every run's networks (`u64::MAX`: none).
    next_save: u64,
    /// `[R]` each run's evaluation environments as the final evaluation began, where the backend can save
    /// them: kept with the final networks, so `qpa eval` replays that evaluation.
    final_eval_state: Vec<Option<Vec<u8>>>,
    /// `[R]` per-run losses of every update, where [`TrainOptions::trace_losses`] asks for them.
    loss_trace: Option<Vec<Vec<[f32; 2]>>>,
    /// `[R]` when each run's last `train.csv` row was written (its `duration` column).
    last_row: Vec<Instant>,
    timing: Timing,
    /// Each timed part's start and end where `QPA_STEP_TRACE` asks for them.
    trace: Option<StepTrace>,
    /// [`TrainOptions::overlap_env`].
    overlap_env: bool,
    started: Instant,
    /// The step this process started at (a resumed group's checkpoint step).
    steps_from: u64,
}

impl Group {
    /// A group that starts from the beginning; its run directories get fresh logs.
    pub fn new(plans: &[RunPlan], dirs: &[PathBuf], device: &Device, opts: &TrainOptions) -> Result<Self> {
        Self::build(plans, dirs, device, opts, None)
    }

    /// A group that goes on from its checkpoint `ck` as if never stopped; its logs are cut back to the
    /// checkpoint's lengths.
    pub fn resume(plans: &[RunPlan], dirs: &[PathBuf], device: &Device, opts: &TrainOptions, ck: GroupCheckpoint) -> Result<Self> {
        Self::build(plans, dirs, device, opts, Some(ck))
    }

    fn build(plans: &[RunPlan], dirs: &[PathBuf], device: &Device, opts: &TrainOptions, mut ck: Option<GroupCheckpoint>) -> Result<Self> {
        assert!(!plans.is_empty() && plans.len() == dirs.len());
        let key = plans[0].batch_key();
        assert!(plans.iter().all(|p| p.batch_key() == key), "a group shares its batch key");
        let cfg = plans[0].config.clone();
        let runs = plans.len();
        let seeds: Vec<u64> = plans.iter().map(|p| p.seed).collect();
        // (before the environments: an MJX task compiles for minutes)
        qpa_learn::device::check_sac_group_fits(device, runs, cfg.sac.batch_size, cfg.sac.hidden_dim)?;
        let (mut env, mut eval_env) = make_envs(&cfg, &seeds)?;
        let spec = env.spec().clone();
        let (o, a) = (spec.obs_dim, spec.act_dim);
        let mut sac = Sac::new(&cfg.sac, o, a, &seeds, device);
        let mut replay = ReplayBuffer::new(runs, cfg.sac.replay_capacity, o, a);
        if cfg.run.method == Method::Rune {
            replay.enable_bonus(); // the ensemble's std, weighted by β_t when sampled
        }
        if opts.checkpoint.is_some() {
            // find out now, not at the first checkpoint hours later
            env.save_state().with_context(|| {
                format!("`qpa sweep` checkpoints every group, and {} cannot be saved: train it with `qpa train`", cfg.run.task)
            })?;
        }
        let logs = RunLogs::open(dirs, &seeds, &spec.eval_columns(), ck.as_ref().map(|ck| &ck.state.records))?;
        let mut feedback = match (uses_preferences(&cfg), ck.as_mut().map(|ck| ck.prefs.take())) {
            (false, None | Some(None)) => None,
            (true, None) => Some(Feedback::new(plans, dirs, o, a, spec.episode_len, device)?),
            (true, Some(Some(state))) => Some(Feedback::resumed(plans, dirs, o, a, spec.episode_len, device, state)?),
            _ => bail!("the checkpoint and the config disagree on whether this group learns from preferences"),
        };
        // a sweep checkpoints before every session, so a stop request inside one may end it at once
        if let Some(f) = feedback.as_mut() {
            f.stop_inside_sessions = opts.checkpoint.is_some();
        }
        let mut state = LoopState::new(&cfg, &seeds, env.reset());
        if ck.is_none() && !cfg.run.init_from.is_empty() {
            let (agent, file) = SavedAgent::load_from(Path::new(&cfg.run.init_from)).context("run.init_from")?;
            agent.check_dims(&file, &cfg.run.task, o, a)?;
            agent.load_into(&file, &cfg.run.init_parts, &mut sac, feedback.as_mut().map(|f| &mut f.reward))?;
            eprintln!("{runs} runs start from {} ({})", file.display(), parts_named(&cfg.run.init_parts));
        }
        if let Some(ck) = ck {
            sac.restore(ck.sac)?;
            replay = ck.replay;
            env.load_state(&ck.env)?;
            eval_env.load_state(&ck.eval_env)?;
            state = ck.state;
            eprintln!("resumed {runs} runs at step {}", state.steps);
        }
        let every = opts.checkpoint.as_ref().map_or(0, |c| c.every);
        let save_every = cfg.run.save_every;
        Ok(Group {
            names: plans.iter().map(|p| p.dir_name()).collect(),
            dirs: dirs.to_vec(),
            configs: plans.iter().map(|p| p.config.clone()).collect(),
            next_save: state.steps.checked_div(save_every).map_or(u64::MAX, |k| (k + 1) * save_every),
            final_eval_state: vec![None; runs],
            pref_start: preference_start(&cfg),
            checkpoint: opts.checkpoint.clone(),
            next_checkpoint: state.steps.checked_div(every).map_or(u64::MAX, |k| (k + 1) * every),
            loss_trace: opts.trace_losses.then(|| vec![vec![]; runs]),
            last_row: vec![Instant::now(); runs],
            timing: Timing::default(),
            trace: StepTrace::from_env()?,
            overlap_env: opts.overlap_env,
            started: Instant::now(),
            steps_from: state.steps,
            cfg,
            spec,
            env,
            eval_env,
            sac,
            replay,
            feedback,
            state,
            logs,
        })
    }

    /// One iteration of Algorithm 1 for every run: act; a feedback session if one is due; the agent's
    /// minibatches and SAC updates; the environment step; the transitions stored. B-Pref's order: the
    /// updates see the buffer as it is (`steps` transitions a run, counted before this step), and the
    /// actions come from the policy before them. Updates start once more than `run.seed_steps` transitions
    /// are stored.
    ///
    /// What the device and the host do at once: the actions are queued behind the last step's update, the
    /// host draws and uploads the first minibatch while the device computes both, and only then reads the
    /// actions back; the updates it queues then run while the environments step (with `QPA_ENV_OVERLAP=1`
    /// the environments begin their step first, and the host queues the updates and computes r̂ while they
    /// step). The random streams are drawn in the same order as one phase after the other would draw them.
    pub fn step(&mut self) -> Result<()> {
        let queued = self.queue_act();
        let mut updates = 0;
        let mut first = None;
        if self.state.steps > self.cfg.run.seed_steps {
            updates = self.cfg.run.envs_per_run * self.cfg.sac.updates_per_step;
            if self.pretraining() {
                // PEBBLE's unsupervised pretraining, on the state entropy instead of r̂
                self.pretrain(updates);
                updates = 0;
            } else if self.session_due() {
                // select, label, train r̂, relabel the replay buffer
                if self.feedback_session()? {
                    // the critic reset and B-Pref's `update_after_reset` uniform updates; no regular update
                    self.reset_critic();
                    updates = 0;
                }
            }
            if updates > 0 {
                let mut batch = self.agent_batch();
                // MRN's bilevel step on the first batch where due
                self.reward_model_step(&mut batch);
                first = Some(self.prepare_update(&batch));
            }
        }
        let actions = self.read_actions(queued)?;
        // (QPA_ENV_OVERLAP=1) the environments step while the updates are queued and r̂ is computed: none of
        // them reads the other
        let stepping = if self.overlap_env { Some(self.env_step_begin(&actions)?) } else { None };
        if let Some(prepared) = first {
            self.run_update(prepared);
            for _ in 1..updates {
                let batch = self.agent_batch();
                self.sac_update(&batch);
            }
        }
        // the agent's reward: the truth for SAC, the current r̂ for preference methods (B-Pref's reward_hat)
        let reward = self.learned_reward(&actions);
        let stepping = match stepping {
            Some(s) => s,
            None => self.env_step_begin(&actions)?,
        };
        let res = self.env_step_end(stepping)?;
        self.store(&actions, reward, res)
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
        if steps >= total {
            // (a backend that cannot save part of its batch keeps none: `qpa eval` then runs fresh episodes)
            self.final_eval_state = (0..runs).map(|r| self.eval_env.save_state_of(r * n..(r + 1) * n).ok()).collect();
        }
        let sac = &self.sac;
        let results = evaluate(self.eval_env.as_mut(), &self.spec, n, runs, |o| sac.act(o, n, None))?;
        let budgets = self.feedback.as_ref().map_or_else(|| vec![Budget::default(); runs], |f| f.budgets.clone());
        self.logs.evaluation(&mut self.state.records, results, steps, &self.state.episodes, &budgets, &self.spec)?;
        while self.state.next_eval <= steps {
            self.state.next_eval += self.cfg.run.eval_every;
        }
        self.spent(Part::Eval, t0);
        Ok(())
    }

    /// Where the group checkpoints (a sweep), a checkpoint every `every` steps, at a stop request
    /// (`stopping`), and before a step that begins with a feedback session: a stop request inside that
    /// session's reward training (minutes for SURF on the GPU) then ends it there, and the resume runs it
    /// again. None after the last step.
    pub fn checkpoint_if_due(&mut self, stopping: bool) -> Result<()> {
        let Some(path) = self.checkpoint.as_ref().map(|c| c.path.clone()) else { return Ok(()) };
        let steps = self.state.steps;
        let session_next = steps > self.cfg.run.seed_steps && self.session_due();
        if self.done() || !(steps >= self.next_checkpoint || stopping || session_next) {
            return Ok(());
        }
        self.logs.record_lengths(&mut self.state.records)?;
        let prefs = self.feedback.as_mut().map(|f| f.snapshot()).transpose()?;
        let (sac, env, eval_env) = (self.sac.snapshot(), self.env.save_state()?, self.eval_env.save_state()?);
        let parts = CheckpointParts {
            runs: &self.names,
            state: &self.state,
            sac: &sac,
            replay: &self.replay,
            env: &env,
            eval_env: &eval_env,
            prefs: prefs.as_ref(),
        };
        GroupCheckpoint::save(&parts, &path)?;
        let every = self.checkpoint.as_ref().map_or(0, |c| c.every);
        while self.next_checkpoint <= steps {
            self.next_checkpoint += every;
        }
        Ok(())
    }

    /// Every `run.save_every` steps: every run's networks, `agent-<step>.safetensors` in its directory.
    pub fn save_if_due(&mut self) -> Result<()> {
        let steps = self.state.steps;
        if steps < self.next_save || self.done() {
            return Ok(());
        }
        self.save_agents(|dir| saved::periodic_path(dir, steps), false)?;
        while self.next_save <= steps {
            self.next_save += self.cfg.run.save_every;
        }
        Ok(())
    }

    /// Every run's networks (of runs still going) to `path(run dir)`, with the final evaluation's
    /// environment state where `final_save`.
    fn save_agents(&self, path: impl Fn(&Path) -> PathBuf, final_save: bool) -> Result<()> {
        let dims = (self.spec.obs_dim, self.spec.act_dim);
        let reward = self.feedback.as_ref().map(|f| &f.reward);
        for (r, dir) in self.dirs.iter().enumerate() {
            if self.state.records.stopped(r) {
                continue; // its networks diverged
            }
            let mut agent = SavedAgent::of_run(&self.configs[r], self.state.steps, dims, &self.sac, reward, r);
            if final_save {
                agent.eval_state = self.final_eval_state[r].clone();
            }
            agent.save(&path(dir))?;
        }
        Ok(())
    }

    /// Whether every step is taken.
    pub fn done(&self) -> bool {
        self.state.steps >= self.cfg.run.total_steps
    }

    /// The loop's timing so far (its `total`: this process's seconds in the loop).
    pub fn timing(&self) -> Timing {
        self.timing.so_far(self.started, self.state.steps - self.steps_from)
    }

    /// The error the group ends with on a stop request, its checkpoint (in a sweep) the one for this step:
    /// where this process's time went printed as a finished group prints it (a GPU call's groups always
    /// stop), the progress bar cleared and every log flushed.
    pub fn stopped(&mut self, signal: Signal, bar: &ProgressBar) -> crate::error::TrainError {
        eprintln!("until the stop: {}", self.timing().line());
        if let Err(e) = close(bar, &mut self.logs) {
            return e;
        }
        let checkpoint = self.checkpoint.as_ref().map(|c| c.path.clone());
        Stopped { signal, step: Some(self.state.steps), checkpoint, labelling: false }.into()
    }

    /// The end of the loop: logs flushed, what every run leaves besides its files.
    pub fn finish(mut self, bar: &ProgressBar, timing_at_mark: Option<Timing>) -> Result<Vec<RunSummary>> {
        // the loop's timing ends with its last step and evaluation: the final save and the flush below are
        // once a training, and counted in the loop's steps they would be spread over them
        let timing = self.timing();
        close(bar, &mut self.logs)?;
        self.save_agents(|dir| dir.join(saved::FINAL), true)?;
        let mut out = self.logs.summaries(&self.state.records, &timing, timing_at_mark.as_ref());
        for (r, s) in out.iter_mut().enumerate() {
            s.loss_trace = self.loss_trace.as_mut().map(|t| std::mem::take(&mut t[r])).unwrap_or_default();
            s.labels = self.feedback.as_ref().map(|f| f.labels(r).to_vec()).unwrap_or_default();
        }
        Ok(out)
    }

    /// Fault injection for tests ([`TrainOptions::poison`]): at its step, run `r`'s replay rewards become NaN.
    #[cfg(feature = "fault-injection")]
    pub fn poison_if_due(&mut self, opts: &TrainOptions) {
        if let Some((r, at)) = opts.poison
            && self.state.steps == at
        {
            let n = self.replay.len(r);
            self.replay.relabel(r, &vec![f32::NAN; n]);
        }
    }

    /// The time since `t0` added to `part` (and to the step trace).
    fn spent(&mut self, part: Part, t0: Instant) {
        self.spent_in(&[part], t0);
    }

    /// The time since `t0`, read once, added to each of `parts` (one within another, as `update_prepare`
    /// within `updates`).
    fn spent_in(&mut self, parts: &[Part], t0: Instant) {
        let secs = t0.elapsed().as_secs_f64();
        for &part in parts {
            self.timing.add(part, secs);
            if let Some(trace) = self.trace.as_mut() {
                trace.record(part, t0, secs);
            }
        }
    }

    /// Algorithm 1's act, queued: uniform actions in [-1, 1] for the seed steps, else samples of the policy
    /// on the device, read by [`Group::read_actions`].
    fn queue_act(&mut self) -> Queued {
        let t0 = Instant::now();
        let (s, e) = (&mut self.state, self.cfg.run.envs_per_run);
        let per_run = e * self.spec.act_dim;
        let queued = if s.steps < self.cfg.run.seed_steps {
            Queued::Host(uniform_actions(&mut s.act_rngs, per_run))
        } else {
            Queued::Device(Box::new(self.sac.act_queued(s.obs.clone(), e, normals(&mut s.act_rngs, per_run))))
        };
        self.spent(Part::Act, t0);
        queued
    }

    /// The queued actions on the host. A run whose action is not finite stops (the physics steps it as
    /// zeros).
    fn read_actions(&mut self, queued: Queued) -> Result<Vec<f32>> {
        let t0 = Instant::now();
        let mut actions = match queued {
            Queued::Host(a) => a,
            Queued::Device(q) => q.read(),
        };
        self.spent(Part::ActRead, t0);
        let per_run = self.cfg.run.envs_per_run * self.spec.act_dim;
        let s = &mut self.state;
        self.logs.contain_non_finite_actions(&mut s.records, &mut actions, per_run, s.steps)?;
        self.spent(Part::Act, t0);
        Ok(actions)
    }

    /// Whether this step (past the seed steps) is still PEBBLE's unsupervised pretraining.
    fn pretraining(&self) -> bool {
        self.feedback.is_some() && self.state.steps <= self.pref_start
    }

    /// Whether this step (past the seed steps) runs a feedback session, by PEBBLE's schedule: the first once
    /// unsupervised pretraining is over, then one every `query.every` steps while budget is left.
    fn session_due(&self) -> bool {
        let (Some(f), s) = (&self.feedback, &self.state) else { return false };
        s.steps > self.pref_start && (!s.first_done || (f.any_budget_left() && s.steps - s.last_session >= self.cfg.query.every))
    }

    /// One feedback session of every run with budget left; `true` when it was the first (PEBBLE's: uniform
    /// queries). A run whose reward model diverged in it stops.
    fn feedback_session(&mut self) -> Result<bool> {
        let t0 = Instant::now();
        let first = !self.state.first_done;
        let f = self.feedback.as_mut().expect("a session needs the feedback side");
        let diverged = f.session(self.state.steps, first, &self.sac, &mut self.replay);
        self.spent(Part::Sessions, t0);
        let s = &mut self.state;
        self.logs.stop_runs(&mut s.records, diverged?)?;
        (s.first_done, s.last_session) = (true, s.steps);
        Ok(first)
    }

    /// PEBBLE's unsupervised pretraining: `updates` SAC updates on the kNN state-entropy reward, each row's
    /// distance to its k-th nearest of the run's stored observations over the running std of those distances.
    fn pretrain(&mut self, updates: usize) {
        let (runs, b, o) = (self.names.len(), self.cfg.sac.batch_size, self.spec.obs_dim);
        for _ in 0..updates {
            let t0 = Instant::now();
            let s = &mut self.state;
            let mut batch = self.replay.sample(b, &mut s.replay_rngs);
            let full: Vec<&[f32]> = (0..runs).map(|r| self.replay.observations(r)).collect();
            let dist = knn_distance(&batch.obs, &full, runs, b, o, self.cfg.pebble.knn_k, self.sac.device());
            for r in 0..runs {
                s.ent_std.update(r, &dist[r * b..(r + 1) * b]);
                let sd = s.ent_std.std(r).max(1e-8);
                for j in 0..b {
                    batch.reward[r * b + j] = (dist[r * b + j] as f64 / sd) as f32;
                }
            }
            self.spent(Part::Updates, t0);
            self.sac_update(&batch);
        }
    }

    /// After the first session: the critic reset and `pebble.reset_update` updates on uniform batches.
    fn reset_critic(&mut self) {
        self.sac.reset_critic();
        for _ in 0..self.cfg.pebble.reset_update {
            let t0 = Instant::now();
            let mut batch = self.replay.sample(self.cfg.sac.batch_size, &mut self.state.replay_rngs);
            if let Some(f) = &self.feedback {
                f.weight_bonus(&mut batch, self.state.steps);
            }
            self.spent(Part::Updates, t0);
            self.sac_update(&batch);
        }
    }

    /// The agent's minibatch of one update: QPA's hybrid experience replay where `qpa.hybrid_ratio` turns
    /// it on, else uniform over the whole buffer; RUNE's bonus weighted in.
    fn agent_batch(&mut self) -> Batch {
        let t0 = Instant::now();
        let (b, rngs) = (self.cfg.sac.batch_size, &mut self.state.replay_rngs);
        let mut batch = match &self.feedback {
            Some(f) if self.cfg.qpa.hybrid_ratio > 0.0 => {
                qpa::hybrid_experience_replay(&self.replay, b, &self.cfg.qpa, self.spec.episode_len, &f.recent_episodes(), rngs)
            }
            _ => self.replay.sample(b, rngs),
        };
        if let Some(f) = &self.feedback {
            f.weight_bonus(&mut batch, self.state.steps);
        }
        self.spent(Part::Sample, t0);
        batch
    }

    /// MRN's bilevel reward step on the step's first batch where due (the batch's rewards become the
    /// updated r̂). Nothing for the other methods.
    fn reward_model_step(&mut self, batch: &mut Batch) {
        let Some(f) = self.feedback.as_mut() else { return };
        let s = &mut self.state;
        if crate::mrn::due(&self.cfg, s.steps, self.cfg.run.envs_per_run as u64, self.pref_start) {
            let t0 = Instant::now();
            crate::mrn::bilevel_update(&self.sac, f, &self.cfg, batch, &mut self.replay, &mut s.replay_rngs);
            self.spent(Part::Reward, t0);
        }
    }

    /// r̂ of this step's transitions. Nothing for SAC.
    fn learned_reward(&mut self, actions: &[f32]) -> Option<Learned> {
        let t0 = Instant::now();
        let learned = self.feedback.as_ref().map(|f| f.predict_step(&self.state.obs, actions));
        self.spent(Part::Reward, t0);
        learned
    }

    /// One SAC update on `batch` with fresh policy noise from the runs' replay streams.
    fn sac_update(&mut self, batch: &Batch) {
        let prepared = self.prepare_update(batch);
        self.run_update(prepared);
    }

    /// [`Group::sac_update`]'s first half: the policy noise drawn, the batch and noise on their way to the
    /// device.
    fn prepare_update(&mut self, batch: &Batch) -> PreparedUpdate {
        let t0 = Instant::now();
        let (a, rngs) = (self.spec.act_dim, &mut self.state.replay_rngs);
        let noise_next = normals(rngs, batch.batch * a);
        let noise_pi = normals(rngs, batch.batch * a);
        let prepared = self.sac.prepare_update(batch, noise_next, noise_pi);
        self.spent_in(&[Part::Updates, Part::UpdatePrepare], t0);
        prepared
    }

    /// The prepared update queued on the device.
    fn run_update(&mut self, prepared: PreparedUpdate) {
        let t0 = Instant::now();
        let metrics = self.sac.run_update(prepared);
        if let Some(trace) = self.loss_trace.as_mut() {
            let h = metrics.to_host();
            for (r, t) in trace.iter_mut().enumerate() {
                t.push([h.critic_loss[r], h.actor_loss.get(r).copied().unwrap_or(f32::NAN)]);
            }
        }
        self.state.pending = Some(Pending::Device(metrics));
        self.spent(Part::Updates, t0);
    }

    /// Algorithm 1's environment step begun: every run's environments take `actions`.
    fn env_step_begin(&mut self, actions: &[f32]) -> Result<Stepping> {
        let t0 = Instant::now();
        let stepping = self.env.step_begin(actions)?;
        self.spent(Part::Env, t0);
        Ok(stepping)
    }

    /// The environment step [`Group::env_step_begin`] began, waited for; the steps are counted.
    fn env_step_end(&mut self, stepping: Stepping) -> Result<StepResult> {
        let t0 = Instant::now();
        let res = self.env.step_end(stepping)?;
        self.state.steps += self.cfg.run.envs_per_run as u64;
        self.spent(Part::Env, t0);
        Ok(res)
    }

    /// Algorithm 1's store: every environment's transition, under the agent's reward (`learned`, else the
    /// truth), into the replay buffer and the run's query buffer. A transition whose state went non-finite
    /// is dropped with its episode (the environment has reset itself).
    fn store(&mut self, actions: &[f32], learned: Option<Learned>, res: StepResult) -> Result<()> {
        let t0 = Instant::now();
        let (e, o, a) = (self.cfg.run.envs_per_run, self.spec.obs_dim, self.spec.act_dim);
        for i in 0..self.names.len() * e {
            let (r, s) = (i / e, &mut self.state);
            let (obs, act) = (&s.obs[i * o..(i + 1) * o], &actions[i * a..(i + 1) * a]);
            let truth = res.reward[i];
            let reward = learned.as_ref().map_or(truth, |l| l.0[i]);
            let done = res.terminated[i] || res.truncated[i] || res.diverged(i);
            if res.diverged(i) {
                s.records.nan_resets[r] += 1;
                if let Some(f) = self.feedback.as_mut() {
                    f.discard_open_episode(i, s.open.next_id[r]);
                }
                s.open.restart(i, r);
                continue;
            }
            let next_obs = &res.next_obs[i * o..(i + 1) * o];
            self.replay.push(r, obs, act, reward, truth, next_obs, res.terminated[i], s.open.id[i]);
            if let Some((_, Some(std))) = &learned {
                self.replay.set_last_bonus(r, std[i]);
            }
            if let Some(f) = self.feedback.as_mut() {
                let state = self.env.states().map_or(&[][..], |(x, k)| &x[i * k..(i + 1) * k]);
                f.record(i, obs, act, truth, done, s.open.next_id[r], state);
            }
            s.open.reward[i] += reward as f64;
            s.open.truth[i] += truth as f64;
            if done {
                self.end_episode(r, i)?;
            }
        }
        self.state.obs = res.obs;
        self.spent(Part::Store, t0);
        Ok(())
    }

    /// Environment `i` of run `r` ended its episode: the latest update's metrics are read back (a run whose
    /// losses went non-finite stops) and the run's `train.csv` gets the episode's row.
    fn end_episode(&mut self, r: usize, i: usize) -> Result<()> {
        let s = &mut self.state;
        s.episodes[r] += 1;
        if let Some(m) = s.pending.take() {
            let h = m.to_host();
            let checks = [("critic_loss", &h.critic_loss[..]), ("actor_loss", &h.actor_loss[..]), ("alpha_value", &h.alpha_value[..])];
            self.logs.stop_non_finite(&mut s.records, &checks, s.steps)?;
            s.last = Some(h);
        }
        if !s.records.stopped(r) {
            // (a stopped run logs nothing more; its slot keeps computing, contained to itself)
            let pick = |v: Option<&Vec<f32>>| v.and_then(|v| v.get(r)).map(|x| *x as f64);
            let m = s.last.as_ref();
            let now = Instant::now();
            let fb = self.feedback.as_ref().map(|f| f.budgets[r]).unwrap_or_default();
            self.logs.train_row(
                r,
                &[
                    Some(s.episodes[r] as f64),
                    Some(s.steps as f64),
                    Some(now.duration_since(self.last_row[r]).as_secs_f64()),
                    Some(s.open.reward[i]),
                    Some(s.open.truth[i]),
                    Some(fb.total as f64),
                    Some(fb.labeled as f64),
                    Some(fb.noisy as f64),
                    pick(m.map(|m| &m.batch_reward)),
                    pick(m.map(|m| &m.critic_loss)),
                    pick(m.map(|m| &m.actor_loss)),
                    pick(m.map(|m| &m.alpha_loss)),
                    pick(m.map(|m| &m.alpha_value)),
                    pick(m.map(|m| &m.actor_entropy)),
                ],
            )?;
            self.last_row[r] = now;
        }
        s.open.restart(i, r);
        Ok(())
    }
}

/// `run.init_parts` as a reader says them.
fn parts_named(parts: &[InitPart]) -> String {
    parts.iter().map(|p| if *p == InitPart::Policy { "policy" } else { "reward model" }).collect::<Vec<_>>().join(" and ")
}

/// The step of the first preference session: after the random seed steps and, for the methods that learn
/// from preferences, PEBBLE's unsupervised pretraining.
pub fn preference_start(cfg: &Config) -> u64 {
    cfg.run.seed_steps + if uses_preferences(cfg) { cfg.pebble.unsup_steps } else { 0 }
}
