//! The feedback side of a training loop (preference learning): per-run query buffers, teachers, budgets, preference
//! buffers and the batched reward ensembles, and what a feedback session does (select, label, train,
//! relabel). The schedule (when a session happens) stays with the loops.

use std::collections::VecDeque;

use crate::error::Result;
use burn::tensor::Device;

use qpa_core::config::{Config, Method, QueryMethod, RunPlan, RuneConfig};
use qpa_core::preference::PreferenceBuffer;
use qpa_core::query::{Budget, disagreement, entropy, kcenter_greedy, state_features, top_k};
use qpa_core::replay::{Batch, ReplayBuffer};
use qpa_core::rng::{Rng, Stream, stream};
use qpa_core::segments::{EpisodeFifo, EpisodeRecorder, SegRef, Segments, Window};
use qpa_core::teacher::{Answer, Teacher};
use qpa_learn::PolicyLogProb;
use qpa_learn::reward::{RewardModel, RunData, SemiSupervised, TrainSpec, TrainStats, WindowSpec};
use qpa_learn::sac::Sac;

use crate::csvlog::{CsvLog, columns};
use crate::human::Labellers;
use crate::qpa;
use crate::reward_diag::RewardDiag;

/// Columns of `sessions.csv`, one row per feedback session of a run.
pub const SESSION_COLUMNS: &[&str] = &[
    "session",
    "step",
    "total_feedback",
    "labeled_feedback",
    "noisy_feedback",
    "reward_accuracy",
    "reward_loss",
    "reward_iterations",
    "query_log_likelihood",
];

/// The preference-learning state of a group of runs.
/// [`Feedback`]' state on the host (checkpoints).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct FeedbackState {
    reward: Vec<qpa_learn::snapshot::HostTensor>,
    reward_opt: qpa_learn::snapshot::AdamState,
    teachers: Vec<Teacher>,
    oracle: Teacher,
    budgets: Vec<Budget>,
    fifos: Vec<EpisodeFifo>,
    recorder: EpisodeRecorder,
    prefs: Vec<PreferenceBuffer>,
    unlabeled: Vec<Vec<f32>>,
    rngs: Vec<Rng>,
    recent_returns: Vec<VecDeque<f64>>,
    open_returns: Vec<f64>,
    log_offsets: Vec<u64>,
}

pub struct Feedback {
    pub reward: RewardModel,
    query_methods: Vec<QueryMethod>,
    explore: Vec<f64>,
    teachers: Vec<Teacher>,
    /// Human and replay teachers (`teacher.kind`); scripted runs go to `teachers`.
    labellers: Labellers,
    oracle: Teacher,
    pub budgets: Vec<Budget>,
    fifos: Vec<EpisodeFifo>,
    recorder: EpisodeRecorder,
    prefs: Vec<PreferenceBuffer>,
    unlabeled: Vec<Vec<f32>>,
    rngs: Vec<Rng>,
    recent_returns: Vec<VecDeque<f64>>,
    open_returns: Vec<f64>,
    logs: Vec<CsvLog>,
    cfg: Config,
    stored_len: usize,
    label_window: Window,
    obs_dim: usize,
    act_dim: usize,
    envs_per_run: usize,
    episode_len: usize,
    /// RUNE's bonus schedule, where the method is RUNE.
    rune: Option<RuneConfig>,
    /// `reward.diagnostic_pairs`: r̂'s ranking accuracy after every session, where it is on.
    diag: Option<RewardDiag>,
    /// A stop request may end a session inside its reward training ([`SessionStopped`]): set by a loop that
    /// checkpoints before every session and so can run it again on resume. Only where every run's teacher
    /// is scripted: a person's answers are not asked twice.
    pub stop_inside_sessions: bool,
}

/// A stop request (SIGINT/SIGTERM) ended a session inside its reward training; the caller's checkpoint from
/// just before the session is where a resume goes on, running the session again.
#[derive(Debug)]
pub struct SessionStopped;

impl std::fmt::Display for SessionStopped {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "a stop request ended the feedback session inside its reward training")
    }
}

impl std::error::Error for SessionStopped {}

fn stop_requested() -> bool {
    crate::stop::requested().is_some()
}

impl Feedback {
    pub fn new(
        plans: &[RunPlan],
        dirs: &[std::path::PathBuf],
        obs_dim: usize,
        act_dim: usize,
        episode_len: usize,
        device: &Device,
    ) -> Result<Self> {
        let mut logs = Vec::new();
        for d in dirs {
            logs.push(CsvLog::create(&d.join("sessions.csv"), columns(SESSION_COLUMNS))?);
        }
        let mut p = Self::build(plans, logs, Labellers::new(plans, dirs)?, obs_dim, act_dim, episode_len, device);
        p.diag = RewardDiag::new(plans, dirs, None)?;
        Ok(p)
    }

    /// The preference state of a checkpoint, its session logs reopened at their saved length.
    pub fn resumed(
        plans: &[RunPlan],
        dirs: &[std::path::PathBuf],
        obs_dim: usize,
        act_dim: usize,
        episode_len: usize,
        device: &Device,
        state: FeedbackState,
    ) -> Result<Self> {
        let mut p = Self::build(plans, vec![], Labellers::new(plans, dirs)?, obs_dim, act_dim, episode_len, device);
        p.restore(state, dirs)?;
        let sessions: Vec<u64> = p.budgets.iter().map(|b| b.sessions).collect();
        p.diag = RewardDiag::new(plans, dirs, Some(&sessions))?;
        Ok(p)
    }

    fn build(
        plans: &[RunPlan],
        logs: Vec<CsvLog>,
        labellers: Labellers,
        obs_dim: usize,
        act_dim: usize,
        episode_len: usize,
        device: &Device,
    ) -> Self {
        let cfg = plans[0].config.clone();
        let seeds: Vec<u64> = plans.iter().map(|p| p.seed).collect();
        let dim = obs_dim + act_dim;
        let seg = cfg.query.segment_len;
        let stored_len = segment_windows(&cfg).0;
        let e = cfg.run.envs_per_run;
        let first_ids: Vec<u64> = (0..plans.len() * e).map(|i| (i % e) as u64).collect();
        Feedback {
            reward: RewardModel::new(&cfg.reward, dim, &seeds, device),
            query_methods: plans.iter().map(|p| p.config.query.method).collect(),
            explore: plans.iter().map(|p| p.config.qpa.explore_fraction).collect(),
            teachers: plans.iter().map(|p| Teacher::new(&p.config.teacher)).collect(),
            labellers,
            oracle: Teacher::new(&Default::default()),
            budgets: plans.iter().map(|p| Budget::new(p.config.query.max_feedback, p.config.query.per_session)).collect(),
            fifos: (0..plans.len()).map(|_| EpisodeFifo::new(cfg.query.buffer_episodes, dim)).collect(),
            recorder: EpisodeRecorder::new(plans.len() * e, dim, &first_ids),
            prefs: (0..plans.len()).map(|_| PreferenceBuffer::new(stored_len, dim)).collect(),
            unlabeled: vec![Vec::new(); plans.len()],
            rngs: seeds.iter().map(|&s| stream(s, Stream::Feedback, 0)).collect(),
            recent_returns: vec![VecDeque::with_capacity(10); plans.len()],
            open_returns: vec![0.0; plans.len() * e],
            logs,
            label_window: Window { start: (stored_len - seg) / 2, len: seg },
            rune: (cfg.run.method == Method::Rune).then(|| cfg.rune.clone()),
            diag: None,
            stop_inside_sessions: false,
            stored_len,
            cfg,
            obs_dim,
            act_dim,
            envs_per_run: e,
            episode_len,
        }
    }

    /// Everything a session changes, on the host (checkpoints), with the session logs' lengths.
    pub fn snapshot(&mut self) -> Result<FeedbackState> {
        let (reward, reward_opt) = self.reward.snapshot();
        Ok(FeedbackState {
            reward,
            reward_opt,
            teachers: self.teachers.clone(),
            oracle: self.oracle.clone(),
            budgets: self.budgets.clone(),
            fifos: self.fifos.clone(),
            recorder: self.recorder.clone(),
            prefs: self.prefs.clone(),
            unlabeled: self.unlabeled.clone(),
            rngs: self.rngs.clone(),
            recent_returns: self.recent_returns.clone(),
            open_returns: self.open_returns.clone(),
            log_offsets: self.logs.iter_mut().map(|l| l.offset()).collect::<Result<_>>()?,
        })
    }

    /// Continue from a [`Feedback::snapshot`]; `dirs` are the runs' directories (their `sessions.csv` is cut
    /// back to the checkpoint's length).
    fn restore(&mut self, s: FeedbackState, dirs: &[std::path::PathBuf]) -> Result<()> {
        if s.budgets.len() != self.budgets.len() || s.log_offsets.len() != dirs.len() {
            crate::bail!("checkpoint has preference state for {} runs, the group has {}", s.budgets.len(), self.budgets.len());
        }
        self.reward.restore(s.reward, s.reward_opt)?;
        self.teachers = s.teachers;
        self.oracle = s.oracle;
        self.budgets = s.budgets;
        self.fifos = s.fifos;
        self.recorder = s.recorder;
        self.prefs = s.prefs;
        self.unlabeled = s.unlabeled;
        self.rngs = s.rngs;
        self.recent_returns = s.recent_returns;
        self.open_returns = s.open_returns;
        self.logs = dirs
            .iter()
            .zip(s.log_offsets)
            .map(|(d, off)| CsvLog::resume(&d.join("sessions.csv"), columns(SESSION_COLUMNS), off))
            .collect::<Result<_>>()?;
        Ok(())
    }

    /// y of every pair in run `r`'s preference buffer, in the order they were labelled.
    pub fn labels(&self, r: usize) -> &[f32] {
        self.prefs[r].labels()
    }

    /// r̂ for every environment's (obs, act), `obs` `[R·E, o]`, `act` `[R·E, a]`: the ensemble's mean
    /// `[R·E]`, and for RUNE the ensemble's std `[R·E]` (the exploration bonus before its weight, which
    /// [`Feedback::weight_bonus`] applies when a batch is sampled).
    pub fn predict_step(&self, obs: &[f32], act: &[f32]) -> (Vec<f32>, Option<Vec<f32>>) {
        let (o, a, e) = (self.obs_dim, self.act_dim, self.envs_per_run);
        let runs = self.budgets.len();
        let rows: Vec<Vec<f32>> = (0..runs)
            .map(|r| {
                (0..e)
                    .flat_map(|k| {
                        let i = r * e + k;
                        obs[i * o..(i + 1) * o].iter().chain(&act[i * a..(i + 1) * a]).copied().collect::<Vec<_>>()
                    })
                    .collect()
            })
            .collect();
        let refs: Vec<&[f32]> = rows.iter().map(|x| x.as_slice()).collect();
        // (a few rows a run: on the host's copy of r̂, with no launch and no read-back)
        let (mean, std) = self.reward.predict_few(&refs, self.rune.is_some());
        (mean.concat(), self.rune.as_ref().map(|_| std.concat()))
    }

    /// RUNE: a sampled batch's reward becomes mean + β_t · std with the β_t of environment step `step` (as
    /// the reference's update, so old transitions carry today's weight); nothing for the other methods.
    pub fn weight_bonus(&self, batch: &mut Batch, step: u64) {
        if let Some(rune) = &self.rune {
            batch.add_bonus(rune.beta(step) as f32);
        }
    }

    /// The ensemble's mean for `rows[r]` (`[n, o + a]`), and for RUNE its std.
    fn reward_parts(&self, rows: &[&[f32]]) -> (Vec<Vec<f32>>, Option<Vec<Vec<f32>>>) {
        match &self.rune {
            Some(_) => {
                let (mean, std) = self.reward.predict_with_std(rows);
                (mean, Some(std))
            }
            None => (self.reward.predict(rows), None),
        }
    }

    /// Relabel the replay buffers of the runs with `which[r]`: r̂'s mean, and for RUNE the bonus (std).
    pub fn relabel(&self, replay: &mut ReplayBuffer, which: &[bool]) {
        let rows: Vec<Vec<f32>> = (0..which.len()).map(|r| if which[r] { replay.obs_act(r) } else { vec![] }).collect();
        let refs: Vec<&[f32]> = rows.iter().map(|x| x.as_slice()).collect();
        let (mean, std) = self.reward_parts(&refs);
        for (r, rewards) in mean.into_iter().enumerate() {
            if which[r] {
                replay.relabel(r, &rewards);
                if let Some(std) = &std {
                    replay.relabel_bonus(r, &std[r]);
                }
            }
        }
    }

    /// Run `r`'s last `k` labelled pairs (fewer while it has fewer): `([n, 2, len, o + a], [n])`.
    pub fn recent_pairs(&self, r: usize, k: usize) -> (&[f32], &[f32]) {
        let p = &self.prefs[r];
        let n = p.len().min(k);
        let w = 2 * p.segment_len() * p.dim();
        (&p.pairs()[(p.len() - n) * w..], &p.labels()[p.len() - n..])
    }

    /// Record env `i` (run-major) stepping, with the physics state it reached (`&[]` if none); finished
    /// episodes enter the run's query buffer. States are kept only where a human teacher renders them.
    pub fn record(&mut self, i: usize, obs: &[f32], act: &[f32], true_reward: f32, done: bool, next_id: u64, state: &[f32]) {
        let r = i / self.envs_per_run;
        self.open_returns[i] += true_reward as f64;
        let state = if self.labellers.renders_states(r) { state } else { &[] };
        if let Some(ep) = self.recorder.step(i, obs, act, true_reward, done, next_id, state) {
            self.fifos[r].push(ep);
            let q = &mut self.recent_returns[r];
            if q.len() == 10 {
                q.pop_front();
            }
            q.push_back(self.open_returns[i]);
            self.open_returns[i] = 0.0;
        }
    }

    /// Drop env `i`'s unfinished episode (its state diverged) and open `next_id`.
    pub fn discard_open_episode(&mut self, i: usize, next_id: u64) {
        self.recorder.discard(i, next_id);
        self.open_returns[i] = 0.0;
    }

    /// Whether any run still has feedback to ask for.
    pub fn any_budget_left(&self) -> bool {
        self.budgets.iter().any(|b| !b.spent())
    }

    /// Per run, how many finished episodes its query buffer holds while it still has feedback to ask for,
    /// `None` once its budget is spent: where QPA's hybrid replay finds the policy-aligned transitions
    /// ([`qpa::hybrid_experience_replay`]).
    pub fn recent_episodes(&self) -> Vec<Option<usize>> {
        (0..self.budgets.len()).map(|r| (!self.budgets[r].spent()).then(|| self.fifos[r].len())).collect()
    }

    /// One feedback session of every run with budget left: select, label, train the reward models, relabel
    /// the replay buffers. `first` is PEBBLE's first session (uniform queries, thresholds with ε once).
    /// Returns the runs whose reward model diverged in it, with why (see [`diverged_reward_models`]).
    pub fn session(&mut self, step: u64, first: bool, sac: &Sac, replay: &mut ReplayBuffer) -> Result<Vec<(usize, String)>> {
        self.session_with(step, first, sac, Some(replay))
    }

    /// [`Feedback::session`] for any policy (the log-likelihood diagnostic) and an optional replay buffer to
    /// relabel (on-policy PrefPPO has none).
    pub fn session_with(
        &mut self,
        step: u64,
        first: bool,
        policy: &dyn PolicyLogProb,
        mut replay: Option<&mut ReplayBuffer>,
    ) -> Result<Vec<(usize, String)>> {
        let runs = self.budgets.len();
        // (a log that is not a terminal, a sweep group's or a cluster job's, gets a line as each session starts
        // and one with its phases' times as it ends: a session that stalls shows which part it is in)
        let log_phases = crate::progress::stderr_is_a_log();
        let t0 = std::time::Instant::now();
        if log_phases {
            eprintln!("session at step {step}: selecting queries and labelling");
        }
        let sizes: Vec<usize> = self.budgets.iter().map(|b| b.next_session() as usize).collect();
        let methods: Vec<QueryMethod> = self.query_methods.iter().map(|&m| if first { QueryMethod::Uniform } else { m }).collect();
        let selected = self.select(&sizes, &methods);
        let t_selected = t0.elapsed().as_secs_f64();

        // Label.
        let mut trained = vec![false; runs];
        let loglik = self.log_likelihood(policy, &selected);
        let t_loglik = t0.elapsed().as_secs_f64();
        let mut given = self.labellers.answer(&selected, self.label_window, self.obs_dim, step, &self.budgets)?;
        let mut gaps = vec![None; runs];
        for r in 0..runs {
            let Some((s0, s1)) = &selected[r] else { continue };
            gaps[r] = Some(self.label(r, s0, s1, given[r].take(), first));
            trained[r] = !self.prefs[r].is_empty();
            if self.cfg.run.method == Method::Surf {
                self.add_unlabeled(r, sizes[r] * self.cfg.surf.inv_label_ratio);
            }
        }
        if !trained.iter().any(|t| *t) {
            return Ok(vec![]);
        }

        // Train every run's ensemble that has labels and asked something now, in one batch.
        let t_labelled = t0.elapsed().as_secs_f64();
        let spec = self.train_spec();
        let stats = {
            let data: Vec<RunData> = (0..runs)
                .map(|r| RunData {
                    prefs: &self.prefs[r],
                    labeled: self.budgets[r].labeled,
                    unlabeled: Some(self.unlabeled[r].as_slice()),
                    train: trained[r],
                })
                .collect();
            self.reward.train(&data, &spec, &mut self.rngs)
        };
        if stats.stopped {
            return Err(SessionStopped.into());
        }

        let t_trained = t0.elapsed().as_secs_f64();
        // Relabel every run's whole replay buffer with its ensemble's mean (RUNE: plus the bonus).
        if let Some(replay) = replay.as_deref_mut() {
            self.relabel(replay, &vec![true; runs]);
        }
        if log_phases {
            let iterations = stats.iterations.iter().max().copied().unwrap_or(0);
            eprintln!(
                "session at step {step}: labelled in {t_labelled:.1} s (queries selected in {t_selected:.1} s, the policy's log-likelihood of them in {:.1} s), reward models trained ({iterations} iterations at most) in {:.1} s, relabelled in {:.1} s",
                t_loglik - t_selected,
                t_trained - t_labelled,
                t0.elapsed().as_secs_f64() - t_trained
            );
        }
        if let (Some(diag), Some(replay)) = (self.diag.as_mut(), replay.as_deref()) {
            diag.record(step, &self.budgets, &trained, &gaps, &self.reward, replay)?;
        }

        self.log_session(step, &selected, &trained, &stats, &loglik)?;
        let sessions: Vec<u64> = self.budgets.iter().map(|b| b.sessions).collect();
        Ok(diverged_reward_models(&stats.loss, &trained, &sessions, step))
    }

    /// Run `r`'s answers to its queries `s0`/`s1` (a person's or a label log's where `given`, else its
    /// scripted teacher's) into its preference buffer and budget, with how many were noisy (differ from a
    /// rational teacher's). Returns the queries' mean true-return gap (the reward diagnostic's).
    fn label(&mut self, r: usize, s0: &Segments, s1: &Segments, given: Option<Vec<Answer>>, first: bool) -> f64 {
        let (l, d, seg) = (self.stored_len, self.obs_dim + self.act_dim, self.cfg.query.segment_len);
        let margin = match self.recent_returns[r].len() {
            0 => 0.0,
            k => self.recent_returns[r].iter().sum::<f64>() / k as f64 * seg as f64 / self.episode_len as f64,
        };
        self.teachers[r].set_margin(margin, first);
        let (w0, w1) = (self.window_rewards(s0), self.window_rewards(s1));
        let gap = qpa_core::replay_segments::mean_return_gap(&w0, &w1, seg);
        let answers = match given {
            Some(a) => a,
            None => self.teachers[r].answer(&w0, &w1, seg, &mut self.rngs[r]),
        };
        let rational = self.oracle.with_ties_of(&self.teachers[r]).answer(&w0, &w1, seg, &mut self.rngs[r]);
        let (mut answered, mut noisy) = (0, 0);
        for (q, (a, o)) in answers.iter().zip(&rational).enumerate() {
            if let Answer::Label(y) = a {
                self.prefs[r].push(&s0.sa[q * l * d..(q + 1) * l * d], &s1.sa[q * l * d..(q + 1) * l * d], *y);
                answered += 1;
                noisy += (Answer::Label(*y) != *o) as u64;
            }
        }
        // a person's can't-tell is not counted against the budget (seed, human experiments)
        let asked = if self.labellers.scripted(r) { s0.n as u64 } else { answered };
        self.budgets[r].record(asked, answered, noisy);
        gap
    }

    /// The `sessions.csv` row of every run that asked something in this session.
    fn log_session(
        &mut self,
        step: u64,
        selected: &[Option<(Segments, Segments)>],
        trained: &[bool],
        stats: &TrainStats,
        loglik: &[Option<f64>],
    ) -> Result<()> {
        for r in 0..selected.len() {
            if selected[r].is_none() {
                continue;
            }
            let b = &self.budgets[r];
            self.logs[r].row(&[
                Some(b.sessions as f64),
                Some(step as f64),
                Some(b.total as f64),
                Some(b.labeled as f64),
                Some(b.noisy as f64),
                trained[r].then_some(stats.accuracy[r]),
                trained[r].then_some(stats.loss[r]),
                Some(stats.iterations[r] as f64),
                loglik[r],
            ])?;
            self.logs[r].flush()?;
        }
        Ok(())
    }

    fn train_spec(&self) -> TrainSpec {
        let c = &self.cfg;
        let windows = segment_windows(c).1;
        let semi = (c.run.method == Method::Surf).then_some(SemiSupervised {
            threshold: c.surf.threshold_u,
            mu: c.surf.mu,
            lambda: c.surf.lambda_u,
            label_window: self.label_window,
        });
        TrainSpec {
            schedule: c.reward.schedule,
            update: c.reward.update,
            batch_size: c.reward.batch_size,
            early_stop: c.reward.early_stop_accuracy,
            windows,
            semi,
            stop: (self.stop_inside_sessions && (0..self.budgets.len()).all(|r| self.labellers.scripted(r)))
                .then_some(stop_requested as fn() -> bool),
        }
    }

    /// The teacher's view of segments: rewards of the label window, `[n, seg]`.
    fn window_rewards(&self, s: &Segments) -> Vec<f32> {
        let w = self.label_window;
        (0..s.n).flat_map(|q| s.reward[q * s.len + w.start..q * s.len + w.start + w.len].iter().copied()).collect()
    }

    /// Per run, the mean log π(a|s) over every step of its queried segments (`None` where it asked
    /// nothing), under each run's own current policy: one batched call for all runs, rows zero-padded
    /// to the longest session.
    fn log_likelihood(&self, policy: &dyn PolicyLogProb, selected: &[Option<(Segments, Segments)>]) -> Vec<Option<f64>> {
        let (o, a) = (self.obs_dim, self.act_dim);
        let d = o + a;
        let steps: Vec<usize> = selected.iter().map(|s| s.as_ref().map_or(0, |(s0, _)| 2 * s0.n * s0.len)).collect();
        let rows = steps.iter().copied().max().unwrap_or(0);
        if rows == 0 {
            return vec![None; selected.len()];
        }
        let (mut obs, mut act) = (Vec::with_capacity(selected.len() * rows * o), Vec::with_capacity(selected.len() * rows * a));
        for (sel, &n) in selected.iter().zip(&steps) {
            if let Some((s0, s1)) = sel {
                for row in s0.sa.chunks(d).chain(s1.sa.chunks(d)) {
                    obs.extend_from_slice(&row[..o]);
                    act.extend_from_slice(&row[o..]);
                }
            }
            obs.resize(obs.len() + (rows - n) * o, 0.0);
            act.resize(act.len() + (rows - n) * a, 0.0);
        }
        let lp = policy.log_prob(obs, act, rows);
        steps
            .iter()
            .enumerate()
            .map(|(r, &n)| (n > 0).then(|| lp[r * rows..r * rows + n].iter().map(|&x| x as f64).sum::<f64>() / n as f64))
            .collect()
    }

    fn add_unlabeled(&mut self, r: usize, n: usize) {
        let l = self.stored_len;
        let Some(a) = self.fifos[r].sample(n, l, None, &mut self.rngs[r]) else { return };
        let Some(b) = self.fifos[r].sample(n, l, None, &mut self.rngs[r]) else { return };
        let (s0, s1) = (self.fifos[r].gather(&a, l), self.fifos[r].gather(&b, l));
        let w = l * s0.dim;
        let pool = &mut self.unlabeled[r];
        for q in 0..n {
            pool.extend_from_slice(&s0.sa[q * w..(q + 1) * w]);
            pool.extend_from_slice(&s1.sa[q * w..(q + 1) * w]);
        }
        let cap = self.cfg.surf.unlabeled_capacity * 2 * w;
        if pool.len() > cap {
            pool.drain(..pool.len() - cap);
        }
    }

    /// Each run's queries for this session: (σ0 segments, σ1 segments), or `None` where the run asks nothing.
    fn select(&mut self, sizes: &[usize], methods: &[QueryMethod]) -> Vec<Option<(Segments, Segments)>> {
        let runs = sizes.len();
        let l = self.stored_len;
        let n_pa = self.cfg.qpa.policy_aligned_episodes;
        let large = self.cfg.query.large_batch;
        // Candidates: for scoring methods `large_batch` per query, else exactly the queries.
        let mut cands: Vec<Option<(Vec<SegRef>, Vec<SegRef>)>> = Vec::with_capacity(runs);
        for r in 0..runs {
            let n = sizes[r];
            if n == 0 {
                cands.push(None);
                continue;
            }
            let fifo = &self.fifos[r];
            let rng = &mut self.rngs[r];
            let pair = |n: usize, window: Option<usize>, rng: &mut Rng| -> Option<(Vec<SegRef>, Vec<SegRef>)> {
                Some((fifo.sample(n, l, window, rng)?, fifo.sample(n, l, window, rng)?))
            };
            let c = match methods[r] {
                QueryMethod::Uniform => pair(n, None, rng),
                QueryMethod::PolicyAligned => qpa::policy_aligned_queries(fifo, n, l, n_pa, self.explore[r], rng),
                _ => pair(n * large, None, rng),
            };
            cands.push(c);
        }
        // One batched ensemble call scores every run that needs scores.
        let needs_scores = (0..runs).any(|r| cands[r].is_some() && methods[r].uses_ensemble_scores());
        let probs = needs_scores.then(|| {
            let n_c = sizes.iter().map(|&n| n * large).max().unwrap_or(0);
            let pairs: Vec<Vec<f32>> = (0..runs)
                .map(|r| match &cands[r] {
                    Some((a, b)) if methods[r].uses_ensemble_scores() => {
                        interleave(&self.fifos[r].gather(a, l), &self.fifos[r].gather(b, l), n_c)
                    }
                    _ => vec![0.0; n_c * 2 * l * (self.obs_dim + self.act_dim)],
                })
                .collect();
            (self.reward.preference_probs(&pairs, n_c, l), n_c)
        });
        let m = self.reward.members();
        (0..runs)
            .map(|r| {
                let (c0, c1) = cands[r].take()?;
                let n = sizes[r];
                let scores = |f: fn(&[f32], usize) -> Vec<f32>| {
                    let (p, n_c) = probs.as_ref().expect("scored above");
                    let k = c0.len();
                    // this run's candidates are the first k of its n_c rows, per member
                    let mine: Vec<f32> = (0..m).flat_map(|j| p[r][j * n_c..j * n_c + k].iter().copied()).collect();
                    f(&mine, m)
                };
                let keep: Vec<usize> = match methods[r] {
                    QueryMethod::Uniform | QueryMethod::PolicyAligned => (0..c0.len()).collect(),
                    QueryMethod::Disagreement => top_k(&scores(disagreement), n),
                    QueryMethod::Entropy => top_k(&scores(entropy), n),
                    QueryMethod::Kcenter => self.kcenter(r, &c0, &c1, (0..c0.len()).collect(), n),
                    QueryMethod::KcenterDisagreement => {
                        let half = top_k(&scores(disagreement), c0.len() / 2);
                        self.kcenter(r, &c0, &c1, half, n)
                    }
                    QueryMethod::KcenterEntropy => {
                        let half = top_k(&scores(entropy), c0.len() / 2);
                        self.kcenter(r, &c0, &c1, half, n)
                    }
                };
                let pick = |c: &[SegRef]| keep.iter().map(|&i| c[i]).collect::<Vec<_>>();
                Some((self.fifos[r].gather(&pick(&c0), l), self.fifos[r].gather(&pick(&c1), l)))
            })
            .collect()
    }

    /// k-center among `pool` (indices into the candidates), away from the run's labelled pairs.
    fn kcenter(&mut self, r: usize, c0: &[SegRef], c1: &[SegRef], pool: Vec<usize>, n: usize) -> Vec<usize> {
        let l = self.stored_len;
        let p0: Vec<SegRef> = pool.iter().map(|&i| c0[i]).collect();
        let p1: Vec<SegRef> = pool.iter().map(|&i| c1[i]).collect();
        let (o, a) = (self.obs_dim, self.act_dim);
        let feats = interleave(&self.fifos[r].gather(&p0, l), &self.fifos[r].gather(&p1, l), pool.len());
        // the segments' observations only, of the candidates and of the labelled pairs, as B-Pref
        let picked =
            kcenter_greedy(&state_features(&feats, o, a), &state_features(self.prefs[r].pairs(), o, a), 2 * l * o, n, &mut self.rngs[r]);
        picked.into_iter().map(|i| pool[i]).collect()
    }
}

/// Pairs `[n, 2, len, dim]` from σ0 and σ1 segments, zero-padded to `rows` pairs.
fn interleave(s0: &Segments, s1: &Segments, rows: usize) -> Vec<f32> {
    let w = s0.len * s0.dim;
    let mut out = Vec::with_capacity(rows * 2 * w);
    for q in 0..s0.n {
        out.extend_from_slice(&s0.sa[q * w..(q + 1) * w]);
        out.extend_from_slice(&s1.sa[q * w..(q + 1) * w]);
    }
    out.resize(rows * 2 * w, 0.0);
    out
}

/// Whether a config's method learns from preferences.
pub fn uses_preferences(c: &Config) -> bool {
    c.run.method != Method::Sac
}

/// The stored length of a queried segment and the windows the reward model trains on: SURF's temporal
/// crops of its longer stored segments, QPA's snippets where `reward.snippets` asks for them
/// ([`qpa::snippets`]), else the whole segment (PEBBLE).
pub fn segment_windows(c: &Config) -> (usize, WindowSpec) {
    let seg = c.query.segment_len;
    match c.run.method {
        Method::Surf => (c.surf.stored_len, WindowSpec { rounds: 1, min_len: c.surf.crop_min, max_len: c.surf.crop_max }),
        _ => (seg, qpa::snippets(&c.reward).unwrap_or(WindowSpec { rounds: 1, min_len: seg, max_len: seg })),
    }
}

/// The runs trained in a session whose reward loss is not finite, with why. Such a run's reward model
/// has NaN weights: every r̂ it gives is NaN, so the run stops now, naming the session, rather than once
/// its SAC losses or actions go NaN too.
pub fn diverged_reward_models(loss: &[f64], trained: &[bool], sessions: &[u64], step: u64) -> Vec<(usize, String)> {
    (0..loss.len())
        .filter(|&r| trained[r] && !loss[r].is_finite())
        .map(|r| (r, format!("non-finite reward loss ({}) in feedback session {} at step {step}", loss[r], sessions[r])))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_whose_reward_loss_is_not_finite_is_named_with_its_session() {
        let loss = [0.05, f64::NAN, f64::INFINITY, f64::NAN];
        // run 3 did not train this session: its loss is no news
        let out = diverged_reward_models(&loss, &[true, true, true, false], &[2, 2, 1, 2], 10_001);
        assert_eq!(
            out,
            vec![
                (1, "non-finite reward loss (NaN) in feedback session 2 at step 10001".to_string()),
                (2, "non-finite reward loss (inf) in feedback session 1 at step 10001".to_string()),
            ]
        );
    }
}
