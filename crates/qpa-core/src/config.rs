//! Typed TOML configs: one serde struct per table, unknown keys rejected, `--set table.key=value`
//! overrides applied on the TOML tree before typing, and a `[sweep]` table whose lists expand into runs.
//!
//! Two stages, as ripgrep separates low and high args: [`Config`] is what was parsed; [`RunPlan`] is one
//! resolved run with its derived counts, checked by [`Config::validate`] with errors that name the key.
//! This module does no I/O beyond what the caller hands it as strings.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::error::{CoreError, Result};

/// Which algorithm a run trains. Every method is SAC underneath except PrefPPO.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// SAC on the ground-truth reward: the upper bound.
    Sac,
    /// PEBBLE: unsupervised pretraining, ensemble reward model, relabelling.
    Pebble,
    /// SURF: PEBBLE plus pseudo-labels and temporal crops.
    Surf,
    /// QPA: PEBBLE with policy-aligned queries, hybrid replay and snippet augmentation, each its own switch
    /// (`query.method`, `qpa.hybrid_ratio`, `reward.snippets`; the method alone turns none on), which the
    /// QPA presets set, with one reward model.
    Qpa,
    /// PrefPPO (B-Pref): on-policy PPO on the learned reward, many environments per run (`[ppo]`).
    Prefppo,
    /// MRN (Liu et al. 2022): PEBBLE plus a bilevel reward update through one critic step (`[mrn]`).
    Mrn,
    /// RUNE (Liang et al. 2022): PEBBLE plus an exploration bonus from the ensemble's spread (`[rune]`).
    Rune,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Sac => "sac",
            Method::Pebble => "pebble",
            Method::Surf => "surf",
            Method::Qpa => "qpa",
            Method::Prefppo => "prefppo",
            Method::Mrn => "mrn",
            Method::Rune => "rune",
        }
    }
}

/// The whole config file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub run: RunConfig,
    #[serde(default)]
    pub env: EnvConfig,
    #[serde(default)]
    pub sac: SacConfig,
    #[serde(default)]
    pub query: QueryConfig,
    #[serde(default)]
    pub reward: RewardConfig,
    #[serde(default)]
    pub teacher: TeacherConfig,
    #[serde(default)]
    pub pebble: PebbleConfig,
    #[serde(default)]
    pub surf: SurfConfig,
    #[serde(default)]
    pub qpa: QpaConfig,
    #[serde(default)]
    pub ppo: PpoConfig,
    #[serde(default)]
    pub mrn: MrnConfig,
    #[serde(default)]
    pub rune: RuneConfig,
    /// Sweep grid: a TOML path (`"sac.actor_lr"`) mapped to a list of values. The cartesian product of all
    /// lists, times `run.seeds`, gives the runs. Runs whose networks have the same shapes train batched.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub sweep: BTreeMap<String, toml::Value>,
}

/// `[run]`: what to train and for how long.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    /// Task name: `nav2d` (native), a DMC task (`walker_walk`, ...), a MetaWorld v3 task
    /// (`metaworld_door-unlock`, `metaworld_drawer-open`, `metaworld_door-open`) or `gym` (any Gymnasium id,
    /// named by `env.gym_id`). Default: `nav2d`.
    pub task: String,
    /// Algorithm. Default: `sac`.
    pub method: Method,
    /// Seeds, one run each; all of them train in one batch. Default: `[0]`.
    pub seeds: Vec<u64>,
    /// Environment steps per run (each of a run's envs counts). Default: 1_000_000.
    pub total_steps: u64,
    /// Steps with uniformly random actions before the first update (SAC methods; PrefPPO acts with its
    /// policy from the start). Default: 1000 (B-Pref).
    pub seed_steps: u64,
    /// Evaluate every this many environment steps. Default: 10_000.
    pub eval_every: u64,
    /// Deterministic-policy episodes per evaluation, all run in parallel. Default: 10.
    pub eval_episodes: usize,
    /// Parallel environments per run. Default: 1.
    pub envs_per_run: usize,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            task: "nav2d".into(),
            method: Method::Sac,
            seeds: vec![0],
            total_steps: 1_000_000,
            seed_steps: 1000,
            eval_every: 10_000,
            eval_episodes: 10,
            envs_per_run: 1,
        }
    }
}

/// Where a task's physics runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Backend {
    /// `native` for nav2d, `host` for MetaWorld and gym; for the DMC tasks `cpu` below
    /// `env.mjx_min_batch` environments or when JAX has no GPU, else `mjx` ([`EnvConfig::dmc_backend`]).
    Auto,
    /// In-process Rust (nav2d).
    Native,
    /// `jax_env` on MuJoCo MJX (GPU, or CPU JAX).
    Mjx,
    /// `jax_env`'s MJX tasks with the physics stepped by MuJoCo Warp through MJX (needs `warp-lang`;
    /// a CUDA GPU, else Warp's slow CPU kernels).
    Warp,
    /// dm_control's own suite (the reference, CPU only), on `env.threads` cores.
    Cpu,
    /// Worker processes, each under `env.python`, stepping Python environments (MetaWorld, Gymnasium)
    /// through shared memory.
    Host,
}

/// MJX constraint-solver settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SolverChoice {
    /// MuJoCo Playground-like iteration counts (2/5 walker, 4/8 cheetah and humanoid): fast.
    Fast,
    /// dm_control's Newton 100/50: the reference, ~12x slower in MJX.
    DmControl,
}

impl SolverChoice {
    pub fn name(self) -> &'static str {
        match self {
            SolverChoice::Fast => "fast",
            SolverChoice::DmControl => "dm_control",
        }
    }
}

/// `[env]`: task parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvConfig {
    /// Episode length in control steps; episodes end by time limit only. Default: 1000 (DMC);
    /// the nav2d presets use 30.
    pub episode_len: usize,
    /// Physics backend. Default: `auto`.
    pub backend: Backend,
    /// MJX solver settings. Default: `fast`.
    pub solver: SolverChoice,
    /// Interpreter the host workers run under (a path, or a name on PATH). Default: empty, which is
    /// `$QPA_METAWORLD_PYTHON` or else `~/.cache/qpa-metaworld-venv/bin/python` (the venv
    /// `host_env/setup_metaworld.sh` makes) for the MetaWorld tasks, and `python3` for `gym`.
    pub python: String,
    /// Gymnasium id of `run.task = "gym"`, made as `gymnasium.make(gym_id, max_episode_steps =
    /// env.episode_len, **gym_kwargs)`; `module:Id` imports `module` first. Default: empty.
    pub gym_id: String,
    /// Host worker processes per environment batch; 0 is one per CPU core, never more than one per
    /// environment. Default: 0.
    pub workers: usize,
    /// Seconds a host worker may take to answer one reset or step before the run ends with an error (its
    /// start, imports included, gets at least 30 s plus 2 s per environment it makes). Default: 60.
    pub worker_timeout: f64,
    /// Keyword arguments of `gymnasium.make` for `run.task = "gym"`. Default: none.
    pub gym_kwargs: toml::Table,
    /// Cores the `cpu` backend steps one environment batch on (this process and `threads - 1` worker
    /// processes, each owning a slice of the batch), never more than one per environment; 1 steps the
    /// batch one environment after another in this process. 0 is one per CPU core on a machine with 8 or
    /// more, else 1: 15 workers stepped 15 walker_run environments 2.9× faster than one on a 16-core box
    /// (bench/results/2026-12-12-h100-session6.md), while on a loaded 2-core machine 2 were slower than 1
    /// and added 3–4 s of start-up (bench/results/2026-12-12-devbox-cpu-backend-threads.md). Every value
    /// gives the same steps bit for bit. Default: 0.
    pub threads: usize,
    /// Environments in one run batch (`runs × run.envs_per_run`) from which `env.backend = "auto"` runs
    /// the DMC tasks on `mjx` (if JAX has a GPU); below it, and without a GPU, on `cpu`. 0 is `mjx`
    /// whenever JAX has a GPU. Default: 1024, from bench/results/2026-12-12-h100-env-and-torch.md: on an
    /// H100, MJX walker_walk gave 3.1k control steps/s at B = 64 (dm_control: 5.7k on one of the box's 16
    /// cores) and 70k at B = 1024, where 16 cores of dm_control would give at most 16 × 5.7k = 91k. The
    /// crossover against `cpu` on all cores is between those (`python -m jax_env.bench` measures it).
    pub mjx_min_batch: usize,
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            episode_len: 1000,
            backend: Backend::Auto,
            solver: SolverChoice::Fast,
            python: String::new(),
            gym_id: String::new(),
            workers: 0,
            worker_timeout: 60.0,
            gym_kwargs: toml::Table::new(),
            threads: 0,
            mjx_min_batch: 1024,
        }
    }
}

/// What `env.backend = "auto"` picked for a DMC task, and why (for the log).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BackendChoice {
    pub backend: Backend,
    pub reason: String,
}

impl EnvConfig {
    /// The backend `auto` stands for on `task`.
    pub fn resolved_backend(&self, task: &str) -> Backend {
        match (self.backend, task) {
            (Backend::Auto, "nav2d") => Backend::Native,
            (Backend::Auto, t) if is_host_task(t) => Backend::Host,
            (Backend::Auto, _) => Backend::Mjx,
            (b, _) => b,
        }
    }

    /// The backend a batch of `batch` environments of `task` runs on. Explicit choices and the non-DMC
    /// tasks are [`EnvConfig::resolved_backend`]'s; `auto` on a DMC task is `cpu` below
    /// `env.mjx_min_batch` environments, else `mjx` if `jax_has_gpu()` (asked only then), else `cpu`.
    /// `reason` is set when `auto` decided.
    pub fn dmc_backend(&self, task: &str, batch: usize, jax_has_gpu: impl FnOnce() -> bool) -> BackendChoice {
        let fixed = self.resolved_backend(task);
        if self.backend != Backend::Auto || fixed != Backend::Mjx {
            return BackendChoice { backend: fixed, reason: String::new() };
        }
        let min = self.mjx_min_batch;
        if batch < min {
            return BackendChoice { backend: Backend::Cpu, reason: format!("{batch} environments < env.mjx_min_batch = {min}") };
        }
        if jax_has_gpu() {
            BackendChoice { backend: Backend::Mjx, reason: format!("{batch} environments >= env.mjx_min_batch = {min} and JAX has a GPU") }
        } else {
            BackendChoice { backend: Backend::Cpu, reason: format!("JAX has no GPU ({batch} environments)") }
        }
    }
}

impl Backend {
    pub fn name(self) -> &'static str {
        match self {
            Backend::Auto => "auto",
            Backend::Native => "native",
            Backend::Mjx => "mjx",
            Backend::Warp => "warp",
            Backend::Cpu => "cpu",
            Backend::Host => "host",
        }
    }
}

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

/// How the queries of a session are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QueryMethod {
    /// Uniform pairs from the whole query buffer.
    Uniform,
    /// Largest ensemble std of P[σ1 ≻ σ0] among `large_batch` × per_session uniform candidates.
    Disagreement,
    /// Largest mean entropy of P[σ1 ≻ σ0] among the candidates.
    Entropy,
    /// Greedy k-center over the candidates' (obs, act), away from what is already labelled.
    Kcenter,
    /// k-center among the more disagreed half of the candidates.
    KcenterDisagreement,
    /// k-center among the higher-entropy half of the candidates.
    KcenterEntropy,
    /// QPA: uniform pairs from the last `qpa.policy_aligned_episodes` episodes (plus `qpa.explore_fraction`
    /// of the session from the whole query buffer).
    PolicyAligned,
}

impl QueryMethod {
    pub fn uses_ensemble_scores(self) -> bool {
        matches!(self, QueryMethod::Disagreement | QueryMethod::Entropy | QueryMethod::KcenterDisagreement | QueryMethod::KcenterEntropy)
    }
}

/// `[query]`: when, how many and which segment pairs the teacher labels. Defaults: PEBBLE on walker
/// (seed Table "Hyperparameters of PEBBLE").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct QueryConfig {
    /// Selection scheme after the first session (the first is always uniform, as the reference). Default:
    /// `disagreement`.
    pub method: QueryMethod,
    /// Total feedback budget per run (B-Pref's `max_feedback`): queries asked, answered or skipped.
    /// Default: 100.
    pub max_feedback: u64,
    /// Queries per session (B-Pref's `reward_batch`). Default: 10.
    pub per_session: u64,
    /// Environment steps between sessions (B-Pref's `num_interact`). Default: 20_000.
    pub every: u64,
    /// Segment length in steps. Default: 50.
    pub segment_len: usize,
    /// Query buffer: the last this many finished episodes per run (B-Pref's `max_size`). Default: 100.
    pub buffer_episodes: usize,
    /// Candidates per query for the scoring methods (B-Pref's `large_batch`). Default: 10.
    pub large_batch: usize,
}

impl Default for QueryConfig {
    fn default() -> Self {
        QueryConfig {
            method: QueryMethod::Disagreement,
            max_feedback: 100,
            per_session: 10,
            every: 20_000,
            segment_len: 50,
            buffer_episodes: 100,
            large_batch: 10,
        }
    }
}

/// When reward training stops.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RewardSchedule {
    /// PEBBLE: up to `reward.update` passes over the preference buffer, stopping after a pass whose
    /// accuracy exceeds `reward.early_stop_accuracy`.
    Epochs,
    /// QPA/SURF: ceil(`reward.update` × labelled / `reward.batch_size`) minibatches, stopping early once
    /// the accuracy exceeds `reward.early_stop_accuracy`.
    Iterations,
}

/// `[reward]`: the learned reward r̂(s, a) (seed Eq. 2–3): an MLP with tanh output, Bradley–Terry loss.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewardConfig {
    /// Ensemble members (PEBBLE/SURF 3, QPA 1). Default: 3.
    pub ensemble: usize,
    /// Hidden width. Default: 256.
    pub hidden_dim: usize,
    /// Hidden layers (LeakyReLU). Default: 3.
    pub hidden_layers: usize,
    /// Adam learning rate. Default: 3e-4.
    pub lr: f64,
    /// Pairs per minibatch. Default: 128.
    pub batch_size: usize,
    /// Passes (epochs schedule) or passes-worth of minibatches (iterations schedule). Default: 200.
    pub update: u64,
    /// Default: `epochs`.
    pub schedule: RewardSchedule,
    /// Stop training once the training accuracy exceeds this. Default: 0.97.
    pub early_stop_accuracy: f64,
    /// QPA's augmentation: snippet pairs cut from each labelled pair (τ); 0 disables. Default: 0.
    pub snippets: usize,
    /// Shortest snippet. Default: 35.
    pub snippet_min: usize,
    /// Longest snippet. Default: 45.
    pub snippet_max: usize,
    /// Diagnostic, off at 0: after every feedback session, draw this many fresh segment pairs
    /// (`query.segment_len` steps) from the run's last `qpa.policy_aligned_episodes` episodes and as many
    /// from its whole replay buffer, and write to `reward_diag.csv` how often r̂ orders them as their true
    /// returns do. Its own random stream: training is the same with it on. Default: 0.
    pub diagnostic_pairs: usize,
}

impl Default for RewardConfig {
    fn default() -> Self {
        RewardConfig {
            ensemble: 3,
            hidden_dim: 256,
            hidden_layers: 3,
            lr: 3e-4,
            batch_size: 128,
            update: 200,
            schedule: RewardSchedule::Epochs,
            early_stop_accuracy: 0.97,
            snippets: 0,
            snippet_min: 35,
            snippet_max: 45,
            diagnostic_pairs: 0,
        }
    }
}

/// Who answers a run's queries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TeacherKind {
    /// B-Pref's simulated teacher on the ground-truth rewards (the knobs of `[teacher]`).
    Scripted,
    /// A person, on the local labelling page (`qpa-human`); training waits for each session.
    Human,
    /// Answers read from the JSON-lines label file `teacher.labels` (a labelled session played back).
    Replay,
}

/// `[teacher]`: who labels, and B-Pref's scripted teacher's knobs. Defaults: the scripted oracle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TeacherConfig {
    /// `scripted`, `human` (a browser page) or `replay` (the labels in `teacher.labels`). Default: `scripted`.
    pub kind: TeacherKind,
    /// JSON-lines label file. human: every answer is appended and flushed to disk before the page is told;
    /// a pair already in the file is not asked again (restarts pick up there); "" means `labels.jsonl` in
    /// the run's directory. replay: the file to read answers from (required). Default: "".
    pub labels: String,
    /// IP address the labelling page listens on (human). Any address but a loopback one also requires the
    /// random token printed on the terminal. Default: "127.0.0.1".
    pub bind: String,
    /// TCP port of the labelling page (human); 0 takes a free one (printed). Default: 8421.
    pub port: u16,
    /// Rationality β: > 0 samples from Bradley–Terry on β·returns; ≤ 0 answers deterministically.
    /// Default: -1.
    pub beta: f64,
    /// Myopia γ: step k of H weighs γ^(H−1−k). Default: 1.
    pub gamma: f64,
    /// Probability of flipping an answer. Default: 0.
    pub eps_mistake: f64,
    /// Skip a query whose better segment returns at most eps_skip × margin. Default: 0.
    pub eps_skip: f64,
    /// Answer ½ when returns differ by less than eps_equal × margin. Default: 0.
    pub eps_equal: f64,
    /// Reproduce B-Pref's bug of applying eps_skip/eps_equal twice after the first session. Default: false.
    pub reference_eps_twice: bool,
}

impl Default for TeacherConfig {
    fn default() -> Self {
        TeacherConfig {
            kind: TeacherKind::Scripted,
            labels: String::new(),
            bind: "127.0.0.1".into(),
            port: 8421,
            beta: -1.0,
            gamma: 1.0,
            eps_mistake: 0.0,
            eps_skip: 0.0,
            eps_equal: 0.0,
            reference_eps_twice: false,
        }
    }
}

/// `[pebble]`: unsupervised pretraining and the critic reset after it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PebbleConfig {
    /// Steps after the seed steps trained on the kNN state-entropy reward; the first query follows.
    /// Default: 9000.
    pub unsup_steps: u64,
    /// k of the kNN entropy estimate. Default: 5.
    pub knn_k: usize,
    /// Extra SAC updates right after the critic reset (B-Pref's `reset_update`). Default: 100.
    pub reset_update: u64,
}

impl Default for PebbleConfig {
    fn default() -> Self {
        PebbleConfig { unsup_steps: 9000, knn_k: 5, reset_update: 100 }
    }
}

/// `[surf]`: semi-supervised reward learning (seed Table "Additional hyperparameters of SURF").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SurfConfig {
    /// Stored segment length; the teacher labels its central `query.segment_len` steps. Default: 60.
    pub stored_len: usize,
    /// Shortest temporal crop. Default: 45.
    pub crop_min: usize,
    /// Longest temporal crop. Default: 55.
    pub crop_max: usize,
    /// Confidence above which a prediction becomes a pseudo-label. Default: 0.99.
    pub threshold_u: f64,
    /// Unlabelled pairs added to the run's pool per query asked (SURF's `inv_label_ratio`: 100 in its DMC
    /// commands, 10 in its MetaWorld ones and its config's default). A pair of `stored_len` steps takes
    /// `2 · stored_len · (obs + act) · 4` bytes of host memory (walker: 14 KB). Default: 100.
    pub inv_label_ratio: usize,
    /// Unlabelled batch ratio μ (seed Table "Additional hyperparameters of SURF"): each reward iteration
    /// takes `μ · reward.batch_size` unlabelled pairs (fewer at the end of a pass over the pool). Default: 4.
    pub mu: usize,
    /// Weight of the pseudo-label loss (λ_u). Default: 1.
    pub lambda_u: f64,
    /// Most unlabelled pairs a run keeps (the oldest go first; SURF's ring buffer holds 5e5). Default: 500000.
    pub unlabeled_capacity: usize,
}

impl Default for SurfConfig {
    fn default() -> Self {
        SurfConfig {
            stored_len: 60,
            crop_min: 45,
            crop_max: 55,
            threshold_u: 0.99,
            inv_label_ratio: 100,
            mu: 4,
            lambda_u: 1.0,
            unlabeled_capacity: 500_000,
        }
    }
}

/// `[qpa]`: the parts QPA adds (seed Table "Additional hyperparameters of QPA"; the code is
/// `crates/qpa-train/src/qpa.rs`). Each part has one switch and is off by default, whatever `run.method`
/// says: policy-aligned queries are `query.method = "policy_aligned"`, hybrid experience replay is
/// `qpa.hybrid_ratio > 0`, snippet augmentation is `reward.snippets > 0`. The QPA presets
/// (`configs/*_qpa.toml`) turn all three on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct QpaConfig {
    /// N: the policy-aligned buffer holds the last N episodes (policy-aligned queries, hybrid replay, and
    /// the recent pairs of `reward.diagnostic_pairs`). Default: 10.
    pub policy_aligned_episodes: usize,
    /// ω: hybrid experience replay, the fraction of each SAC minibatch drawn from the last N episodes'
    /// transitions while the run has feedback left to ask for (the SAC-family methods that learn from
    /// preferences); 0 is off, every minibatch uniform over the replay buffer. Default: 0 (the QPA presets:
    /// 0.5).
    pub hybrid_ratio: f64,
    /// Fraction of each policy-aligned session's queries drawn from the whole query buffer instead.
    /// Default: 0.
    pub explore_fraction: f64,
}

impl Default for QpaConfig {
    fn default() -> Self {
        QpaConfig { policy_aligned_episodes: 10, hybrid_ratio: 0.0, explore_fraction: 0.0 }
    }
}

/// Tasks this build knows, so a config is checked before any run starts. nav2d is native, the DMC tasks
/// run in `jax_env`, the MetaWorld tasks and `gym` in host worker processes.
pub const KNOWN_TASKS: &[&str] = &[
    "nav2d",
    "walker_walk",
    "walker_run",
    "cheetah_run",
    "quadruped_walk",
    "quadruped_run",
    "humanoid_stand",
    "metaworld_door-unlock",
    "metaworld_drawer-open",
    "metaworld_door-open",
    "gym",
];

/// Tasks that only the host backend runs: MetaWorld and Gymnasium environments.
pub fn is_host_task(task: &str) -> bool {
    task == "gym" || task.starts_with("metaworld_")
}
/// `[ppo]`: PrefPPO's on-policy learner, stable-baselines3's PPO as B-Pref runs it (`train_PrefPPO.py`).
/// Defaults are that script's defaults; its walker script sets `lr = 5e-5`, 3 × 256 hidden layers and
/// 32 environments (`run.envs_per_run`). PrefPPO acts with its policy from the first step (no
/// `run.seed_steps`) and uses `[query]`, `[reward]`, `[teacher]` and `pebble.knn_k` like PEBBLE; `[sac]`
/// does not apply.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoConfig {
    /// Adam learning rate of policy and value networks (one optimizer, constant). Default: 3e-4.
    pub lr: f64,
    /// Adam ε (stable-baselines3 sets 1e-5 for PPO). Default: 1e-5.
    pub adam_eps: f64,
    /// Rollout length per environment; a rollout is `n_steps × run.envs_per_run` transitions per run.
    /// Default: 500.
    pub n_steps: usize,
    /// Minibatch size per run. Default: 64.
    pub batch_size: usize,
    /// Passes over each rollout. Default: 20.
    pub n_epochs: usize,
    /// Discount γ. Default: 0.99.
    pub gamma: f64,
    /// GAE λ. Default: 0.92.
    pub gae_lambda: f64,
    /// Initial clip range ε of the ratio; it decays linearly to 0 over `ppo.clip_decay_steps`. Default: 0.4.
    pub clip_init: f64,
    /// Environment steps (a run's envs counted) over which the clip range decays to 0, as stable-baselines3's
    /// linear schedule over its `total_timesteps`; 0 is `run.total_steps`. A run shorter than the
    /// reference's keeps the reference's schedule by naming its length (B-Pref's PrefPPO walker: 4M).
    /// Default: 0.
    pub clip_decay_steps: u64,
    /// Entropy bonus coefficient. Default: 0.
    pub ent_coef: f64,
    /// Value loss coefficient. Default: 0.5.
    pub vf_coef: f64,
    /// Per-run global gradient-norm clip over all parameters. Default: 0.5.
    pub max_grad_norm: f64,
    /// Hidden width of the (separate) policy and value MLPs, tanh activations. Default: 1024.
    pub hidden_dim: usize,
    /// Hidden layers of each MLP. Default: 2.
    pub hidden_layers: usize,
    /// Generalized state-dependent exploration (gSDE) instead of a state-independent Gaussian. Default: true.
    pub use_sde: bool,
    /// Resample the gSDE exploration matrices every this many rollout steps. Default: 4.
    pub sde_freq: usize,
    /// Initial log std (of the gSDE weights, or of the actions without gSDE). Default: 0.
    pub log_std_init: f64,
    /// Normalise observations by running mean and variance (clipped to ±10), as `VecNormalize`. Default: true.
    pub normalize_obs: bool,
    /// Environment steps (all of a run's envs counted) of state-entropy pretraining. Default: 32_000.
    pub unsup_steps: u64,
    /// Passes over each pretraining rollout. Default: 50.
    pub unsup_epochs: usize,
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            lr: 3e-4,
            adam_eps: 1e-5,
            n_steps: 500,
            batch_size: 64,
            n_epochs: 20,
            gamma: 0.99,
            gae_lambda: 0.92,
            clip_init: 0.4,
            clip_decay_steps: 0,
            ent_coef: 0.0,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            hidden_dim: 1024,
            hidden_layers: 2,
            use_sde: true,
            sde_freq: 4,
            log_std_init: 0.0,
            normalize_obs: true,
            unsup_steps: 32_000,
            unsup_epochs: 50,
        }
    }
}

/// `[mrn]`: Meta-Reward-Net's bilevel update (Liu et al. 2022, `train_MRN.py`). Every `num_meta_steps`
/// environment steps while feedback remains, the SAC update of that step is preceded by a reward step:
/// one SGD step of a copy of the critic on r̂, then the gradient of the copy's preference loss over the
/// last `query.per_session` labelled pairs flows back to r̂.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MrnConfig {
    /// Environment steps between bilevel updates (the reference's walker command uses 1000). Default: 5000.
    pub num_meta_steps: u64,
    /// Weight of the outer (critic preference) loss. Default: 0.1.
    pub outer_weight: f64,
}

impl Default for MrnConfig {
    fn default() -> Self {
        MrnConfig { num_meta_steps: 5000, outer_weight: 0.1 }
    }
}

/// `[rune]`: RUNE's exploration bonus (Liang et al. 2022, `sac_explore.yaml`): the agent's reward is
/// mean + β_t · std of the ensemble's per-step predictions, β_t = `beta_init` (1 − `beta_decay`)^t with t
/// the environment step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RuneConfig {
    /// β0. Default: 0.05.
    pub beta_init: f64,
    /// ρ, the decay per environment step. Default: 1e-5.
    pub beta_decay: f64,
}

impl Default for RuneConfig {
    fn default() -> Self {
        RuneConfig { beta_init: 0.05, beta_decay: 1e-5 }
    }
}

impl RuneConfig {
    /// β_t at environment step `t`.
    pub fn beta(&self, t: u64) -> f64 {
        self.beta_init * (1.0 - self.beta_decay).powf(t as f64)
    }
}

/// One resolved run: a config with a single seed and no sweep left, plus what was swept to get it.
#[derive(Debug, Clone, PartialEq)]
pub struct RunPlan {
    pub config: Config,
    pub seed: u64,
    /// The swept keys and the values this run took, in key order (empty without a sweep).
    pub swept: Vec<(String, String)>,
}

impl RunPlan {
    /// `runs/<task>__<method>__<budget>__<seed>` plus `__key-value` for each swept key (no `=`: some tools
    /// and file transfers refuse it in names); a `gym` task is
    /// named `gym_<env.gym_id>`.
    pub fn dir_name(&self) -> String {
        let task = match self.config.run.task.as_str() {
            "gym" => format!("gym_{}", self.config.env.gym_id.replace(':', "_")),
            t => t.to_string(),
        };
        let mut name = format!("{}__{}__{}__{}", task, self.config.run.method.name(), self.budget(), self.seed);
        for (k, v) in &self.swept {
            name.push_str(&format!("__{k}-{v}"));
        }
        name.replace(['/', ' ', '"'], "_")
    }

    /// Feedback budget (0 for ground-truth SAC).
    pub fn budget(&self) -> u64 {
        if self.config.run.method == Method::Sac { 0 } else { self.config.query.max_feedback }
    }

    /// Runs with equal keys here can share one batch. What may differ inside a batch is what each run
    /// keeps to itself on the host: its seed, feedback budget, teacher, query scheme and QPA's
    /// explore fraction. Everything that shapes tensors or the shared schedule must agree.
    pub fn batch_key(&self) -> String {
        let mut c = self.config.clone();
        c.run.seeds.clear();
        c.query.max_feedback = 0;
        c.query.method = QueryMethod::Uniform;
        c.teacher = TeacherConfig::default();
        c.qpa.explore_fraction = 0.0;
        toml::to_string(&c).expect("a config always serialises")
    }
}

/// Parse a config from TOML text, apply `--set` overrides, and type it.
pub fn parse(text: &str, overrides: &[String]) -> Result<Config> {
    let mut value: toml::Value = toml::from_str(text).map_err(|e| CoreError::Toml(one_line(&e.to_string())))?;
    for o in overrides {
        apply_override(&mut value, o)?;
    }
    typed(value)
}

fn typed(value: toml::Value) -> Result<Config> {
    serde_path_to_error::deserialize::<_, Config>(value).map_err(|e| {
        let path = e.path().to_string();
        let msg = one_line(&e.inner().to_string());
        if path == "." || path.is_empty() {
            CoreError::Config { key: "config".into(), reason: msg }
        } else {
            CoreError::Config { key: path, reason: msg }
        }
    })
}

fn one_line(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// Apply one `table.key=value` override. The value is read as TOML (`0.01`, `true`, `[1, 2]`, `"x"`);
/// anything that is not valid TOML is taken as a bare string (`run.task=nav2d`).
pub fn apply_override(root: &mut toml::Value, spec: &str) -> Result<()> {
    let (path, raw) =
        spec.split_once('=').ok_or_else(|| CoreError::Override { spec: spec.into(), reason: "expected table.key=value".into() })?;
    let path = path.trim();
    let raw = raw.trim();
    let parts: Vec<&str> = match path.split_once('.') {
        // Sweep keys are themselves dotted paths: `sweep.sac.actor_lr=[1e-4, 5e-4]` (or TOML's quoted
        // `sweep."sac.actor_lr"=...`).
        Some(("sweep", rest)) => vec!["sweep", rest.strip_prefix('"').and_then(|r| r.strip_suffix('"')).unwrap_or(rest)],
        _ => path.split('.').collect(),
    };
    if parts.iter().any(|p| p.is_empty()) {
        return Err(CoreError::Override { spec: spec.into(), reason: "empty key in path".into() });
    }
    let value = parse_scalar(raw).map_err(|reason| CoreError::Override { spec: spec.into(), reason })?;
    set_path(root, &parts, value).map_err(|reason| CoreError::Override { spec: spec.into(), reason })
}

/// The value of a `--set`: TOML, or a bare string where it is not TOML (`run.task=nav2d`). A value that
/// opens a TOML array, table or quoted string and does not parse is an error, not a string: `[0,` is a
/// typo in a list, not the text `[0,`.
fn parse_scalar(raw: &str) -> std::result::Result<toml::Value, String> {
    let doc = format!("v = {raw}");
    match toml::from_str::<toml::Table>(&doc) {
        Ok(mut t) => Ok(t.remove("v").expect("key v was just written")),
        Err(e) if raw.starts_with(['[', '{', '"', '\'']) => Err(format!("`{raw}` is not valid TOML: {}", one_line(e.message()))),
        Err(_) => Ok(toml::Value::String(raw.to_string())),
    }
}

fn set_path(root: &mut toml::Value, parts: &[&str], value: toml::Value) -> std::result::Result<(), String> {
    let mut cur = root;
    for (i, p) in parts.iter().enumerate() {
        let table = cur.as_table_mut().ok_or_else(|| format!("`{}` is not a table", parts[..i].join(".")))?;
        if i + 1 == parts.len() {
            table.insert((*p).to_string(), value);
            return Ok(());
        }
        cur = table.entry((*p).to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
    }
    unreachable!("parts is non-empty")
}

impl Config {
    /// Expand seeds × sweep grid into runs, each checked. Errors name the key and the reason; nothing is
    /// returned unless every run is valid, so a bad grid point never leaves half a sweep behind.
    pub fn expand(&self) -> Result<Vec<RunPlan>> {
        if self.run.seeds.is_empty() {
            return Err(CoreError::invalid("run.seeds", "must list at least one seed"));
        }
        let mut seen = std::collections::BTreeSet::new();
        for s in &self.run.seeds {
            if !seen.insert(*s) {
                return Err(CoreError::invalid("run.seeds", format!("seed {s} is listed twice")));
            }
        }
        // Grid points: each a list of (key, value) assignments.
        let mut points: Vec<Vec<(String, toml::Value)>> = vec![vec![]];
        for (key, values) in &self.sweep {
            let key_name = format!("sweep.\"{key}\"");
            let list = values.as_array().ok_or_else(|| CoreError::invalid(&key_name, "must be a list of values"))?;
            if list.is_empty() {
                return Err(CoreError::invalid(&key_name, "must list at least one value"));
            }
            if key.split('.').any(|p| p.trim().is_empty()) {
                return Err(CoreError::invalid(&key_name, "is not a config key path (table.key)"));
            }
            if key == "run.seeds" || key.starts_with("sweep") {
                return Err(CoreError::invalid(&key_name, "seeds are listed in run.seeds, not swept"));
            }
            let mut next = Vec::with_capacity(points.len() * list.len());
            for p in &points {
                for v in list {
                    let mut q = p.clone();
                    q.push((key.clone(), v.clone()));
                    next.push(q);
                }
            }
            points = next;
        }
        let mut base = self.clone();
        base.sweep.clear();
        let base_value = toml::Value::try_from(&base).expect("a config always serialises");
        let mut plans = Vec::new();
        for point in points {
            let mut value = base_value.clone();
            let mut swept = Vec::new();
            for (key, v) in &point {
                let parts: Vec<&str> = key.split('.').collect();
                set_path(&mut value, &parts, v.clone()).map_err(|r| CoreError::invalid(&format!("sweep.\"{key}\""), r))?;
                swept.push((key.clone(), display_value(v)));
            }
            let config = typed(value)?;
            config.validate()?;
            for &seed in &self.run.seeds {
                let mut c = config.clone();
                c.run.seeds = vec![seed];
                plans.push(RunPlan { config: c, seed, swept: swept.clone() });
            }
        }
        Ok(plans)
    }

    /// Check values that typing alone cannot: ranges and relations between keys.
    pub fn validate(&self) -> Result<()> {
        let r = &self.run;
        let s = &self.sac;
        if !KNOWN_TASKS.contains(&r.task.as_str()) {
            return Err(CoreError::invalid("run.task", format!("unknown task `{}` (known: {})", r.task, KNOWN_TASKS.join(", "))));
        }
        positive("run.total_steps", r.total_steps as f64)?;
        positive("run.eval_every", r.eval_every as f64)?;
        positive("run.eval_episodes", r.eval_episodes as f64)?;
        positive("run.envs_per_run", r.envs_per_run as f64)?;
        if r.seed_steps > r.total_steps && r.method != Method::Prefppo {
            return Err(CoreError::invalid("run.seed_steps", format!("must be <= run.total_steps ({})", r.total_steps)));
        }
        positive("env.episode_len", self.env.episode_len as f64)?;
        let backend = self.env.resolved_backend(&r.task);
        let fits = match r.task.as_str() {
            "nav2d" => backend == Backend::Native,
            t if is_host_task(t) => backend == Backend::Host,
            _ => matches!(backend, Backend::Mjx | Backend::Warp | Backend::Cpu),
        };
        if !fits {
            return Err(CoreError::invalid(
                "env.backend",
                format!(
                    "`{}` cannot run {} (nav2d is native; the DMC tasks run on mjx, warp or cpu; MetaWorld and gym on host)",
                    backend.name(),
                    r.task
                ),
            ));
        }
        self.validate_host()?;
        let may_be_cpu = self.env.backend == Backend::Cpu || (self.env.backend == Backend::Auto && backend == Backend::Mjx);
        if self.env.threads != EnvConfig::default().threads && !may_be_cpu {
            return Err(CoreError::invalid("env.threads", format!("only used by the cpu backend ({} runs on {})", r.task, backend.name())));
        }
        in_open_unit("sac.discount", s.discount, true)?;
        positive("sac.init_temperature", s.init_temperature)?;
        positive("sac.alpha_lr", s.alpha_lr)?;
        positive("sac.actor_lr", s.actor_lr)?;
        positive("sac.critic_lr", s.critic_lr)?;
        in_open_unit("sac.adam_beta1", s.adam_beta1, false)?;
        in_open_unit("sac.adam_beta2", s.adam_beta2, false)?;
        positive("sac.adam_eps", s.adam_eps)?;
        if !(s.grad_clip_norm >= 0.0 && s.grad_clip_norm.is_finite()) {
            return Err(CoreError::invalid("sac.grad_clip_norm", "must be >= 0 (0 disables clipping)"));
        }
        if !(s.critic_tau > 0.0 && s.critic_tau <= 1.0) {
            return Err(CoreError::invalid("sac.critic_tau", "must be in (0, 1]"));
        }
        positive("sac.critic_target_update_freq", s.critic_target_update_freq as f64)?;
        positive("sac.actor_update_freq", s.actor_update_freq as f64)?;
        positive("sac.batch_size", s.batch_size as f64)?;
        positive("sac.hidden_dim", s.hidden_dim as f64)?;
        positive("sac.hidden_layers", s.hidden_layers as f64)?;
        positive("sac.updates_per_step", s.updates_per_step as f64)?;
        if !(s.log_std_min.is_finite() && s.log_std_max.is_finite() && s.log_std_min < s.log_std_max) {
            return Err(CoreError::invalid("sac.log_std_min", "must be finite and < sac.log_std_max"));
        }
        if s.batch_size > s.replay_capacity {
            return Err(CoreError::invalid("sac.batch_size", format!("must be <= sac.replay_capacity ({})", s.replay_capacity)));
        }
        // Minibatches are drawn with replacement, as the reference does (1000 seed steps, batch 1024).
        if r.method != Method::Prefppo {
            positive("run.seed_steps", r.seed_steps as f64)?;
        }
        if r.method != Method::Sac {
            self.validate_preferences()?;
        }
        Ok(())
    }
}

impl Config {
    fn validate_host(&self) -> Result<()> {
        let (task, env) = (self.run.task.as_str(), &self.env);
        if task == "gym" && env.gym_id.trim().is_empty() {
            return Err(CoreError::invalid("env.gym_id", "run.task = \"gym\" needs a Gymnasium id (e.g. \"Pendulum-v1\")"));
        }
        if task != "gym" && !env.gym_id.is_empty() {
            return Err(CoreError::invalid("env.gym_id", format!("only used with run.task = \"gym\" (run.task is {task})")));
        }
        if task != "gym" && !env.gym_kwargs.is_empty() {
            return Err(CoreError::invalid("env.gym_kwargs", format!("only used with run.task = \"gym\" (run.task is {task})")));
        }
        positive("env.worker_timeout", env.worker_timeout)?;
        Ok(())
    }

    fn validate_preferences(&self) -> Result<()> {
        let (q, w, t, p, s, a) = (&self.query, &self.reward, &self.teacher, &self.pebble, &self.surf, &self.qpa);
        let ep = self.env.episode_len;
        positive("query.max_feedback", q.max_feedback as f64)?;
        positive("query.per_session", q.per_session as f64)?;
        positive("query.every", q.every as f64)?;
        positive("query.segment_len", q.segment_len as f64)?;
        positive("query.buffer_episodes", q.buffer_episodes as f64)?;
        positive("query.large_batch", q.large_batch as f64)?;
        if q.segment_len > ep {
            return Err(CoreError::invalid("query.segment_len", format!("must be <= episode length ({ep})")));
        }
        positive("reward.ensemble", w.ensemble as f64)?;
        positive("reward.hidden_dim", w.hidden_dim as f64)?;
        positive("reward.hidden_layers", w.hidden_layers as f64)?;
        positive("reward.lr", w.lr)?;
        positive("reward.batch_size", w.batch_size as f64)?;
        positive("reward.update", w.update as f64)?;
        positive("reward.early_stop_accuracy", w.early_stop_accuracy)?;
        if q.method.uses_ensemble_scores() && w.ensemble < 2 {
            return Err(CoreError::invalid(
                "query.method",
                format!("`{:?}` scores by the ensemble and needs reward.ensemble >= 2 (got {})", q.method, w.ensemble),
            ));
        }
        if w.snippets > 0 && !(w.snippet_min >= 1 && w.snippet_min <= w.snippet_max && w.snippet_max <= q.segment_len) {
            return Err(CoreError::invalid(
                "reward.snippet_max",
                format!(
                    "snippets need 1 <= reward.snippet_min ({}) <= reward.snippet_max ({}) <= query.segment_len ({})",
                    w.snippet_min, w.snippet_max, q.segment_len
                ),
            ));
        }
        if !(t.gamma > 0.0 && t.gamma <= 1.0) {
            return Err(CoreError::invalid("teacher.gamma", format!("must be in (0, 1] (got {})", t.gamma)));
        }
        for (key, v) in [("teacher.eps_mistake", t.eps_mistake), ("teacher.eps_skip", t.eps_skip), ("teacher.eps_equal", t.eps_equal)] {
            if !(0.0..=1.0).contains(&v) {
                return Err(CoreError::invalid(key, format!("must be in [0, 1] (got {v})")));
            }
        }
        if t.kind == TeacherKind::Replay && t.labels.trim().is_empty() {
            return Err(CoreError::invalid("teacher.labels", "teacher.kind = \"replay\" needs the JSON-lines label file to play back"));
        }
        if t.kind == TeacherKind::Human && t.bind.parse::<std::net::IpAddr>().is_err() {
            return Err(CoreError::invalid("teacher.bind", format!("`{}` is not an IP address (e.g. 127.0.0.1 or 0.0.0.0)", t.bind)));
        }
        positive("pebble.knn_k", p.knn_k as f64)?;
        if self.run.method == Method::Surf {
            if s.stored_len < q.segment_len || s.stored_len > ep {
                return Err(CoreError::invalid(
                    "surf.stored_len",
                    format!("must be in [query.segment_len ({}), episode length ({ep})]", q.segment_len),
                ));
            }
            if !(s.crop_min >= 1 && s.crop_min <= s.crop_max && s.crop_max <= s.stored_len) {
                return Err(CoreError::invalid(
                    "surf.crop_max",
                    format!("crops need 1 <= surf.crop_min <= surf.crop_max <= surf.stored_len ({})", s.stored_len),
                ));
            }
            if !(s.threshold_u > 0.5 && s.threshold_u <= 1.0) {
                return Err(CoreError::invalid("surf.threshold_u", format!("must be in (0.5, 1] (got {})", s.threshold_u)));
            }
            positive("surf.inv_label_ratio", s.inv_label_ratio as f64)?;
            positive("surf.mu", s.mu as f64)?;
            positive("surf.unlabeled_capacity", s.unlabeled_capacity as f64)?;
        }
        match self.run.method {
            Method::Prefppo => self.validate_ppo()?,
            Method::Mrn => {
                positive("mrn.num_meta_steps", self.mrn.num_meta_steps as f64)?;
                positive("mrn.outer_weight", self.mrn.outer_weight)?;
            }
            Method::Rune => {
                let b = &self.rune;
                if !(b.beta_init >= 0.0 && b.beta_init.is_finite()) {
                    return Err(CoreError::invalid("rune.beta_init", format!("must be >= 0 (got {})", b.beta_init)));
                }
                if !(0.0..1.0).contains(&b.beta_decay) {
                    return Err(CoreError::invalid("rune.beta_decay", format!("must be in [0, 1) (got {})", b.beta_decay)));
                }
                if w.ensemble < 2 {
                    return Err(CoreError::invalid(
                        "reward.ensemble",
                        format!("RUNE's bonus is the ensemble's std and needs reward.ensemble >= 2 (got {})", w.ensemble),
                    ));
                }
            }
            _ => {}
        }
        if !(0.0..=1.0).contains(&a.hybrid_ratio) {
            return Err(CoreError::invalid("qpa.hybrid_ratio", format!("must be in [0, 1] (got {})", a.hybrid_ratio)));
        }
        if !(0.0..=1.0).contains(&a.explore_fraction) {
            return Err(CoreError::invalid("qpa.explore_fraction", format!("must be in [0, 1] (got {})", a.explore_fraction)));
        }
        if q.method == QueryMethod::PolicyAligned {
            positive("qpa.policy_aligned_episodes", a.policy_aligned_episodes as f64)?;
            if q.buffer_episodes < a.policy_aligned_episodes {
                return Err(CoreError::invalid(
                    "query.buffer_episodes",
                    format!("must be >= qpa.policy_aligned_episodes ({})", a.policy_aligned_episodes),
                ));
            }
        }
        Ok(())
    }
}

impl Config {
    fn validate_ppo(&self) -> Result<()> {
        let p = &self.ppo;
        positive("ppo.lr", p.lr)?;
        positive("ppo.adam_eps", p.adam_eps)?;
        positive("ppo.n_steps", p.n_steps as f64)?;
        positive("ppo.batch_size", p.batch_size as f64)?;
        positive("ppo.n_epochs", p.n_epochs as f64)?;
        in_open_unit("ppo.gamma", p.gamma, true)?;
        if !(0.0..=1.0).contains(&p.gae_lambda) {
            return Err(CoreError::invalid("ppo.gae_lambda", format!("must be in [0, 1] (got {})", p.gae_lambda)));
        }
        positive("ppo.clip_init", p.clip_init)?;
        for (key, v) in [("ppo.ent_coef", p.ent_coef), ("ppo.vf_coef", p.vf_coef)] {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(CoreError::invalid(key, format!("must be >= 0 (got {v})")));
            }
        }
        positive("ppo.max_grad_norm", p.max_grad_norm)?;
        positive("ppo.hidden_dim", p.hidden_dim as f64)?;
        positive("ppo.hidden_layers", p.hidden_layers as f64)?;
        if p.use_sde {
            positive("ppo.sde_freq", p.sde_freq as f64)?;
        }
        if !p.log_std_init.is_finite() {
            return Err(CoreError::invalid("ppo.log_std_init", "must be finite"));
        }
        if p.unsup_steps > 0 {
            positive("ppo.unsup_epochs", p.unsup_epochs as f64)?;
        }
        let rollout = p.n_steps * self.run.envs_per_run;
        if p.batch_size > rollout {
            return Err(CoreError::invalid("ppo.batch_size", format!("must be <= ppo.n_steps x run.envs_per_run ({rollout})")));
        }
        Ok(())
    }
}

fn display_value(v: &toml::Value) -> String {
    match v {
        toml::Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

fn positive(key: &str, v: f64) -> Result<()> {
    if v > 0.0 && v.is_finite() { Ok(()) } else { Err(CoreError::invalid(key, format!("must be > 0 (got {v})"))) }
}

fn in_open_unit(key: &str, v: f64, allow_one: bool) -> Result<()> {
    let ok = v > 0.0 && (v < 1.0 || (allow_one && v == 1.0));
    if ok { Ok(()) } else { Err(CoreError::invalid(key, format!("must be in (0, 1{} (got {v})", if allow_one { "]" } else { ")" }))) }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(text: &str, sets: &[&str]) -> String {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        match parse(text, &sets).and_then(|c| c.expand()) {
            Ok(_) => panic!("expected an error"),
            Err(e) => e.to_string(),
        }
    }

    const MIN: &str = "[run]\ntask = \"nav2d\"\ntotal_steps = 5000\n";

    #[test]
    fn unknown_key_is_named() {
        let e = err(&format!("{MIN}[sac]\nbatchsize = 3\n"), &[]);
        assert!(e.contains("sac") && e.contains("batchsize"), "{e}");
    }

    #[test]
    fn wrong_type_is_named_with_its_path() {
        let e = err(&format!("{MIN}[sac]\ndiscount = \"high\"\n"), &[]);
        assert!(e.starts_with("sac.discount:"), "{e}");
    }

    #[test]
    fn negative_steps_are_rejected_by_type() {
        let e = err(MIN, &["run.total_steps=-5"]);
        assert!(e.starts_with("run.total_steps:"), "{e}");
    }

    #[test]
    fn batch_larger_than_buffer_is_rejected() {
        let e = err(MIN, &["sac.batch_size=2048", "sac.replay_capacity=1000", "run.seed_steps=2048"]);
        assert_eq!(e, "sac.batch_size: must be <= sac.replay_capacity (1000)");
    }

    #[test]
    fn unknown_task_lists_the_known_ones() {
        let e = err(MIN, &["run.task=walker"]);
        assert!(e.starts_with("run.task: unknown task `walker` (known: nav2d, walker_walk,"), "{e}");
    }

    #[test]
    fn a_backend_that_cannot_run_the_task_is_rejected() {
        let e = err(MIN, &["env.backend=\"mjx\""]);
        assert_eq!(
            e,
            "env.backend: `mjx` cannot run nav2d (nav2d is native; the DMC tasks run on mjx, warp or cpu; MetaWorld and gym on host)"
        );
        let e = err(MIN, &["run.task=\"walker_walk\"", "env.backend=\"native\""]);
        assert!(e.starts_with("env.backend: `native` cannot run walker_walk"), "{e}");
        let e = err(MIN, &["env.backend=\"warp\""]);
        assert!(e.starts_with("env.backend: `warp` cannot run nav2d"), "{e}");
    }

    #[test]
    fn the_warp_backend_runs_the_dmc_tasks_and_a_misspelt_backend_lists_the_allowed_ones() {
        let plans = parse(MIN, &["run.task=\"cheetah_run\"".into(), "env.backend=\"warp\"".into()]).unwrap().expand().unwrap();
        assert_eq!(plans[0].config.env.resolved_backend("cheetah_run"), Backend::Warp);
        assert_eq!(Backend::Warp.name(), "warp");
        let e = err(MIN, &["run.task=\"cheetah_run\"", "env.backend=\"wrap\""]);
        assert!(e.starts_with("env.backend:") && e.contains("`wrap`"), "{e}");
        assert!(e.contains("`auto`, `native`, `mjx`, `warp`, `cpu`, `host`"), "{e}");
    }

    #[test]
    fn auto_runs_small_dmc_batches_and_gpu_less_machines_on_cpu_and_large_gpu_batches_on_mjx() {
        let env = EnvConfig { mjx_min_batch: 64, ..EnvConfig::default() };
        let gpu_asked = std::cell::Cell::new(false);
        let ask = |gpu: bool| {
            gpu_asked.set(false);
            let g = &gpu_asked;
            move || {
                g.set(true);
                gpu
            }
        };
        let small = env.dmc_backend("walker_walk", 63, ask(true));
        assert_eq!((small.backend, small.reason.as_str()), (Backend::Cpu, "63 environments < env.mjx_min_batch = 64"));
        assert!(!gpu_asked.get(), "below the threshold JAX is not asked");
        let large = env.dmc_backend("walker_walk", 64, ask(true));
        assert_eq!(large.backend, Backend::Mjx, "{}", large.reason);
        assert!(gpu_asked.get());
        let no_gpu = env.dmc_backend("cheetah_run", 4096, ask(false));
        assert_eq!((no_gpu.backend, no_gpu.reason.as_str()), (Backend::Cpu, "JAX has no GPU (4096 environments)"));
        // 0: mjx whenever there is a GPU
        let zero = EnvConfig { mjx_min_batch: 0, ..EnvConfig::default() };
        assert_eq!(zero.dmc_backend("walker_walk", 1, ask(true)).backend, Backend::Mjx);
        // the default threshold: the paper's 15 runs x 1 env go to cpu
        assert_eq!(EnvConfig::default().dmc_backend("walker_walk", 15, ask(true)).backend, Backend::Cpu);
    }

    #[test]
    fn explicit_backends_and_non_dmc_tasks_ignore_the_batch_and_the_gpu() {
        let never = || -> bool { panic!("an explicit backend asks JAX nothing") };
        for (backend, task, want) in [
            (Backend::Mjx, "walker_walk", Backend::Mjx),
            (Backend::Cpu, "walker_walk", Backend::Cpu),
            (Backend::Auto, "nav2d", Backend::Native),
            (Backend::Auto, "metaworld_door-unlock", Backend::Host),
        ] {
            let env = EnvConfig { backend, ..EnvConfig::default() };
            let c = env.dmc_backend(task, 1_000_000, never);
            assert_eq!((c.backend, c.reason.as_str()), (want, ""), "{backend:?} on {task}");
            assert_eq!(env.dmc_backend(task, 1, never).backend, want);
        }
    }

    #[test]
    fn env_threads_is_refused_where_no_cpu_backend_can_run() {
        let dmc = ["run.task=\"walker_walk\"", "env.threads=4"];
        for backend in ["\"cpu\"", "\"auto\""] {
            let sets = [dmc[0], dmc[1], &format!("env.backend={backend}")].map(String::from);
            let plans = parse(MIN, &sets).unwrap().expand().unwrap();
            assert_eq!(plans[0].config.env.threads, 4);
        }
        let e = err(MIN, &[dmc[0], dmc[1], "env.backend=\"mjx\""]);
        assert_eq!(e, "env.threads: only used by the cpu backend (walker_walk runs on mjx)");
        let e = err(MIN, &["env.threads=2"]);
        assert_eq!(e, "env.threads: only used by the cpu backend (nav2d runs on native)");
        let e = err(MIN, &[dmc[0], "env.threads=-1"]);
        assert!(e.contains("threads"), "a negative count names the key: {e}");
        let e = err(MIN, &[dmc[0], "env.mjx_min_batch=-5"]);
        assert!(e.contains("mjx_min_batch"), "a negative threshold names the key: {e}");
    }

    #[test]
    fn metaworld_and_gym_tasks_run_on_the_host_backend_only() {
        let mw = ["run.task=\"metaworld_door-unlock\"", "env.episode_len=500"];
        let plans = parse(MIN, &mw.map(String::from)).unwrap().expand().unwrap();
        assert_eq!(plans[0].config.env.resolved_backend("metaworld_door-unlock"), Backend::Host);
        let e = err(MIN, &[mw[0], "env.backend=\"mjx\""]);
        assert!(e.starts_with("env.backend: `mjx` cannot run metaworld_door-unlock"), "{e}");
        let e = err(MIN, &["run.task=\"walker_walk\"", "env.backend=\"host\""]);
        assert!(e.starts_with("env.backend: `host` cannot run walker_walk"), "{e}");
    }

    #[test]
    fn a_gym_task_needs_an_id_and_is_named_by_it() {
        let e = err(MIN, &["run.task=\"gym\""]);
        assert!(e.starts_with("env.gym_id: run.task = \"gym\" needs a Gymnasium id"), "{e}");
        let e = err(MIN, &["env.gym_id=\"Pendulum-v1\""]);
        assert_eq!(e, "env.gym_id: only used with run.task = \"gym\" (run.task is nav2d)");
        let sets = ["run.task=\"gym\"", "env.gym_id=\"pkg.mod:Thing-v0\"", "env.gym_kwargs={ g = 9.81 }"].map(String::from);
        let plans = parse(MIN, &sets).unwrap().expand().unwrap();
        assert_eq!(plans[0].dir_name(), "gym_pkg.mod_Thing-v0__sac__0__0");
        assert_eq!(plans[0].config.env.gym_kwargs["g"].as_float(), Some(9.81));
        let e = err(MIN, &[&sets[0], &sets[1], "env.worker_timeout=0"]);
        assert_eq!(e, "env.worker_timeout: must be > 0 (got 0)");
    }

    #[test]
    fn zero_eval_interval_is_rejected() {
        let e = err(MIN, &["run.eval_every=0"]);
        assert_eq!(e, "run.eval_every: must be > 0 (got 0)");
    }

    #[test]
    fn malformed_override_names_the_spec() {
        let e = err(MIN, &["sac.tau"]);
        assert_eq!(e, "--set sac.tau: expected table.key=value");
    }

    #[test]
    fn a_list_or_table_that_does_not_parse_is_a_toml_error_not_a_string() {
        let e = err(MIN, &["run.seeds=[0,"]);
        assert!(e.starts_with("--set run.seeds=[0,: `[0,` is not valid TOML"), "{e}");
        let e = err(MIN, &["sac.hidden_dim={a = "]);
        assert!(e.contains("is not valid TOML"), "{e}");
        // a bare word is still a string
        assert_eq!(parse(MIN, &["run.task=nav2d".into()]).unwrap().run.task, "nav2d");
    }

    #[test]
    fn a_very_long_key_is_cut_in_the_error_with_its_length() {
        let long = "a".repeat(10_000);
        for spec in [format!("run.{long}=1"), format!("{long}=1"), format!("sweep.\"{long}\"=[1]")] {
            let e = err(MIN, &[spec.as_str()]);
            assert!(e.len() < 600, "{} characters: {}", e.len(), &e[..200]);
            assert!(e.contains("(10000 characters)"), "{e}");
        }
    }

    #[test]
    fn override_sets_typed_values() {
        let c = parse(MIN, &["sac.critic_tau=0.01".into(), "run.seeds=[3, 4]".into()]).unwrap();
        assert_eq!(c.sac.critic_tau, 0.01);
        assert_eq!(c.run.seeds, vec![3, 4]);
    }

    #[test]
    fn sweep_expands_to_the_cartesian_product_times_seeds() {
        let text = format!("{MIN}seeds = [1, 2]\n[sweep]\n\"sac.actor_lr\" = [1e-4, 5e-4]\n\"sac.critic_tau\" = [0.005, 0.01, 0.02]\n");
        let plans = parse(&text, &[]).unwrap().expand().unwrap();
        assert_eq!(plans.len(), 2 * 3 * 2);
        let dirs: std::collections::BTreeSet<_> = plans.iter().map(|p| p.dir_name()).collect();
        assert_eq!(dirs.len(), plans.len(), "run directories must be distinct");
        assert!(plans.iter().any(|p| p.config.sac.actor_lr == 5e-4 && p.config.sac.critic_tau == 0.02 && p.seed == 2));
    }

    #[test]
    fn sweep_over_an_unknown_key_is_named() {
        let e = err(&format!("{MIN}[sweep]\n\"sac.nope\" = [1, 2]\n"), &[]);
        assert!(e.starts_with("sac.nope:") || e.contains("nope"), "{e}");
    }

    #[test]
    fn runs_differing_only_in_seed_share_a_batch_key() {
        let text = format!("{MIN}seeds = [1, 2]\n[sweep]\n\"sac.actor_lr\" = [1e-4, 5e-4]\n");
        let plans = parse(&text, &[]).unwrap().expand().unwrap();
        let keys: std::collections::BTreeSet<_> = plans.iter().map(|p| p.batch_key()).collect();
        assert_eq!(keys.len(), 2);
    }

    #[test]
    fn budgets_and_teachers_batch_together_but_ensembles_do_not() {
        let text = format!("{MIN}method = \"pebble\"\n[sweep]\n\"query.max_feedback\" = [50, 100]\n\"teacher.eps_mistake\" = [0.0, 0.1]\n");
        let plans = parse(&text, &[]).unwrap().expand().unwrap();
        let keys: std::collections::BTreeSet<_> = plans.iter().map(|p| p.batch_key()).collect();
        assert_eq!((plans.len(), keys.len()), (4, 1));
        assert!(plans.iter().any(|p| p.dir_name().starts_with("nav2d__pebble__50__0")));
        let other = parse(&text, &["reward.ensemble=1".into(), "query.method=\"uniform\"".into()]).unwrap().expand().unwrap();
        assert_ne!(other[0].batch_key(), plans[0].batch_key());
    }

    #[test]
    fn disagreement_with_one_member_is_rejected() {
        let e = err(MIN, &["run.method=\"qpa\"", "reward.ensemble=1", "query.method=\"disagreement\""]);
        assert_eq!(e, "query.method: `Disagreement` scores by the ensemble and needs reward.ensemble >= 2 (got 1)");
    }

    #[test]
    fn segment_longer_than_an_episode_is_rejected() {
        let e = err(MIN, &["run.method=\"pebble\"", "env.episode_len=30", "query.segment_len=50"]);
        assert_eq!(e, "query.segment_len: must be <= episode length (30)");
    }

    #[test]
    fn snippets_longer_than_the_segment_are_rejected() {
        let e = err(
            MIN,
            &["run.method=\"qpa\"", "reward.ensemble=1", "query.method=\"policy_aligned\"", "reward.snippets=20", "query.segment_len=30"],
        );
        assert!(e.starts_with("reward.snippet_max: snippets need"), "{e}");
    }

    #[test]
    fn a_sweep_key_with_an_empty_part_is_rejected_by_name() {
        let e = err(MIN, &["sweep..=[1, 2]"]);
        assert_eq!(e, "sweep.\".\": is not a config key path (table.key)");
    }

    #[test]
    fn teacher_kinds_are_checked_by_key() {
        let e = err(MIN, &["run.method=\"pebble\"", "teacher.kind=\"replay\""]);
        assert!(e.starts_with("teacher.labels: teacher.kind = \"replay\" needs"), "{e}");
        let e = err(MIN, &["run.method=\"pebble\"", "teacher.kind=\"human\"", "teacher.bind=\"localhost:80\""]);
        assert_eq!(e, "teacher.bind: `localhost:80` is not an IP address (e.g. 127.0.0.1 or 0.0.0.0)");
        let e = err(MIN, &["teacher.kind=\"person\""]);
        assert!(e.starts_with("teacher.kind:"), "{e}");
        let e = err(MIN, &["teacher.port=70000"]);
        assert!(e.starts_with("teacher.port:"), "{e}");
        let ok = parse(MIN, &["run.method=\"pebble\"".into(), "teacher.kind=\"human\"".into(), "teacher.port=0".into()]).unwrap();
        assert_eq!((ok.teacher.kind, ok.teacher.port), (TeacherKind::Human, 0));
    }

    #[test]
    fn a_ppo_minibatch_larger_than_a_rollout_is_rejected() {
        let e = err(MIN, &["run.method=\"prefppo\"", "run.envs_per_run=4", "ppo.n_steps=10", "ppo.batch_size=64"]);
        assert_eq!(e, "ppo.batch_size: must be <= ppo.n_steps x run.envs_per_run (40)");
        let e = err(MIN, &["run.method=\"prefppo\"", "ppo.gae_lambda=1.5"]);
        assert_eq!(e, "ppo.gae_lambda: must be in [0, 1] (got 1.5)");
    }

    #[test]
    fn rune_needs_an_ensemble_and_a_decay_below_one() {
        let e = err(MIN, &["run.method=\"rune\"", "reward.ensemble=1", "query.method=\"uniform\""]);
        assert_eq!(e, "reward.ensemble: RUNE's bonus is the ensemble's std and needs reward.ensemble >= 2 (got 1)");
        let e = err(MIN, &["run.method=\"rune\"", "rune.beta_decay=1.0"]);
        assert_eq!(e, "rune.beta_decay: must be in [0, 1) (got 1)");
        let e = err(MIN, &["run.method=\"mrn\"", "mrn.num_meta_steps=0"]);
        assert_eq!(e, "mrn.num_meta_steps: must be > 0 (got 0)");
    }

    #[test]
    fn rune_beta_decays_geometrically_per_environment_step() {
        // 0.05 (1 − 1e-5)^100000 = 0.05 e^(100000 ln(1 − 1e-5)) = 0.05 e^(−1.000005) = 0.0183938
        let r = RuneConfig::default();
        assert_eq!(r.beta(0), 0.05);
        assert!((r.beta(100_000) - 0.018_393_8).abs() < 1e-7, "{}", r.beta(100_000));
    }

    #[test]
    fn duplicate_seed_is_rejected() {
        let e = err(MIN, &["run.seeds=[1, 1]"]);
        assert_eq!(e, "run.seeds: seed 1 is listed twice");
    }

    #[test]
    fn resolved_config_round_trips_through_toml() {
        let plans = parse(MIN, &[]).unwrap().expand().unwrap();
        let text = toml::to_string(&plans[0].config).unwrap();
        let back = parse(&text, &[]).unwrap();
        assert_eq!(back, plans[0].config);
    }

    /// Leaf paths of a config's TOML tree.
    fn leaf_paths(v: &toml::Value, prefix: &str, out: &mut Vec<String>) {
        match v.as_table() {
            Some(t) => {
                for (k, v) in t {
                    let p = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                    leaf_paths(v, &p, out);
                }
            }
            None => out.push(prefix.to_string()),
        }
    }

    /// Property test over the parser and resolver: random `--set` overrides (known and unknown keys,
    /// values of every TOML type, broken syntax, extreme numbers) and random sweeps never panic, and every
    /// rejection is one line that names a key, a `--set` spec or the TOML syntax.
    #[test]
    fn random_overrides_never_panic_and_every_rejection_names_a_key() {
        use rand::{Rng as _, SeedableRng};
        let base = format!("{MIN}method = \"qpa\"\n[reward]\nensemble = 1\n[query]\nmethod = \"policy_aligned\"\n");
        let mut paths = vec![];
        leaf_paths(&toml::Value::try_from(parse(&base, &[]).unwrap()).unwrap(), "", &mut paths);
        paths.extend(["sac.nope".into(), "nope.x".into(), "run".into(), "run.seeds.x".into(), "sweep".into(), ".".into()]);
        let values = [
            "0",
            "-1",
            "1",
            "3",
            "0.5",
            "1.5",
            "-0.0",
            "1e308",
            "-1e308",
            "nan",
            "inf",
            "-inf",
            "18446744073709551615",
            "99999999999999999999",
            "true",
            "\"x\"",
            "\"\"",
            "[]",
            "[1, 2]",
            "[\"uniform\", \"disagreement\"]",
            "{ a = 1 }",
            "[[1]]",
            "\"qpa\"",
            "\"surf\"",
            "\"pebble\"",
            "\"cpu\"",
            "\"mjx\"",
            "\"walker_walk\"",
            "1979-05-27",
            "[",
            "\"",
            "= =",
            "0x10",
            "1_000",
            "50",
            "60",
            "45",
            "55",
        ];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let (mut accepted, mut rejected) = (0, 0);
        for _ in 0..3000 {
            let n = rng.random_range(1..4);
            let sets: Vec<String> = (0..n)
                .map(|_| {
                    let p = &paths[rng.random_range(0..paths.len())];
                    let v = values[rng.random_range(0..values.len())];
                    match rng.random_range(0..10) {
                        0 => format!("sweep.{p}=[{v}, {v}]"),
                        1 => p.clone(), // no '='
                        _ => format!("{p}={v}"),
                    }
                })
                .collect();
            let result = std::panic::catch_unwind(|| parse(&base, &sets).and_then(|c| c.expand().map(|p| p.len())));
            let result = result.unwrap_or_else(|_| panic!("panicked on --set {sets:?}"));
            match result {
                Ok(_) => accepted += 1,
                Err(e) => {
                    rejected += 1;
                    let msg = e.to_string();
                    assert!(!msg.contains('\n'), "one line: {msg:?} for {sets:?}");
                    assert!(!msg.contains("unknown field ``"), "an empty key is no name: {msg:?} for {sets:?}");
                    let head = msg.split(": ").next().unwrap_or("");
                    assert!(
                        msg.starts_with("--set ") || msg.starts_with("TOML syntax") || (!head.is_empty() && msg.len() > head.len() + 2),
                        "names no key: {msg:?} for {sets:?}"
                    );
                }
            }
        }
        assert!(accepted > 50 && rejected > 50, "the generator exercises both paths ({accepted} accepted, {rejected} rejected)");
    }
}
