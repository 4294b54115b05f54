//! qpa-env: the batched environment interface the trainer drives, and the native tasks.
//!
//! One call steps every environment of every run (`R × E` of them, run-major). Environments reset
//! themselves when an episode ends; the step result keeps the true successor observation apart from the
//! observation to act on next, and termination apart from truncation, so time limits bootstrap.

pub mod host;
pub mod nav2d;
#[cfg(feature = "python")]
pub mod python;

use thiserror::Error;

#[derive(Debug, Error)]
pub enum EnvError {
    #[error("action batch has {got} values, expected {expected} ({envs} envs x {act_dim} action dims)")]
    ActionShape { got: usize, expected: usize, envs: usize, act_dim: usize },
    #[error("unknown task `{0}`")]
    UnknownTask(String),
    /// An exception raised in `jax_env` (Python).
    #[error("jax_env: {0}")]
    Python(String),
    /// The backend cannot save or restore its environments (checkpoints).
    #[error("the `{0}` environments cannot be checkpointed")]
    NoCheckpoint(String),
    /// A saved environment state does not fit these environments.
    #[error("environment state: {0}")]
    BadState(String),
    /// A host worker failed (raised, died or hung), or the pool could not start: the message names the
    /// worker, its environments and the task, with the worker's traceback.
    #[error("{0}")]
    Host(String),
    /// The task needs a backend this build does not have.
    #[error("task `{task}` needs env.backend = mjx, warp or cpu, which needs a build with the `python` feature")]
    NoPython { task: String },
}

pub type Result<T> = std::result::Result<T, EnvError>;

/// Shapes and names of a task.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvSpec {
    pub name: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Time limit in control steps.
    pub episode_len: usize,
    /// Per-step diagnostics the task reports beside the reward (nav2d: `distance`; MetaWorld: `success`,
    /// 1 once any step of the episode so far succeeded); evaluation logs the mean over episodes of the
    /// value at each episode's last step (see [`EnvSpec::eval_columns`]).
    pub info_names: Vec<String>,
}

impl EnvSpec {
    /// `eval.csv` columns of the info values: `final_<name>`, except MetaWorld's `success`, whose mean is
    /// B-Pref's `success_rate` in percent.
    pub fn eval_columns(&self) -> Vec<String> {
        self.info_names.iter().map(|n| if n == "success" { "success_rate".into() } else { format!("final_{n}") }).collect()
    }

    /// The column values of [`EnvSpec::eval_columns`] from the per-info means over episodes.
    pub fn eval_values(&self, means: &[f64]) -> Vec<f64> {
        self.info_names.iter().zip(means).map(|(n, m)| if n == "success" { 100.0 * m } else { *m }).collect()
    }
}

/// What one batched step returns; every vector is `[envs, ...]` row-major.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StepResult {
    /// The successor of each step's state (before any auto-reset): this goes into the replay buffer.
    pub next_obs: Vec<f32>,
    /// The observation to act on next: `next_obs`, or the first observation of a new episode.
    pub obs: Vec<f32>,
    /// Ground-truth reward.
    pub reward: Vec<f32>,
    /// The task ended the episode (no bootstrap).
    pub terminated: Vec<bool>,
    /// The time limit ended the episode (bootstrap).
    pub truncated: Vec<bool>,
    /// `[envs, info_names.len()]` diagnostics of the successor state.
    pub info: Vec<f32>,
    /// Environments reset because their state went non-finite: their transition is not to be stored.
    /// Empty means none.
    pub nan_reset: Vec<bool>,
}

impl StepResult {
    /// Whether env `i`'s transition is unusable (non-finite state, reset by the environment).
    pub fn diverged(&self, i: usize) -> bool {
        self.nan_reset.get(i).copied().unwrap_or(false)
    }
}

/// A step [`BatchEnv::step_begin`] began, for [`BatchEnv::step_end`].
#[must_use = "a begun step is ended with step_end"]
#[derive(Debug)]
pub enum Stepping {
    /// The environments stepped at once: the step's result.
    Done(Box<StepResult>),
    /// The environments are stepping.
    Running,
}

/// Many environments stepped together. Actions are in `[-1, 1]^act_dim`.
pub trait BatchEnv {
    fn spec(&self) -> &EnvSpec;
    fn num_envs(&self) -> usize;
    /// Reset every environment; returns `[envs, obs_dim]`.
    fn reset(&mut self) -> Vec<f32>;
    /// Step every environment once with `actions` `[envs, act_dim]`, resetting those whose episode ends.
    fn step(&mut self, actions: &[f32]) -> Result<StepResult>;
    /// [`BatchEnv::step`] in two halves: the environments start stepping and the call returns, so the caller
    /// can work while worker processes or a device step them; [`BatchEnv::step_end`] waits for the step.
    /// Nothing else may be asked of the environments in between. The default steps at once.
    fn step_begin(&mut self, actions: &[f32]) -> Result<Stepping> {
        Ok(Stepping::Done(Box::new(self.step(actions)?)))
    }
    /// The step [`BatchEnv::step_begin`] began.
    fn step_end(&mut self, stepping: Stepping) -> Result<StepResult> {
        match stepping {
            Stepping::Done(r) => Ok(*r),
            Stepping::Running => unreachable!("an environment whose step_begin leaves the step running ends it in its own step_end"),
        }
    }
    /// Every environment's state, mid-episode included, with what its future resets draw from: after
    /// [`BatchEnv::load_state`] the same actions give the same steps (checkpoints).
    fn save_state(&mut self) -> Result<Vec<u8>> {
        Err(EnvError::NoCheckpoint(self.spec().name.clone()))
    }
    fn load_state(&mut self, _state: &[u8]) -> Result<()> {
        Err(EnvError::NoCheckpoint(self.spec().name.clone()))
    }
    /// [`BatchEnv::save_state`] of the environments `envs` alone: what [`BatchEnv::load_state`] of a batch of
    /// `envs.len()` environments of the same task and backend takes (one run's evaluation environments, kept
    /// with its saved networks).
    fn save_state_of(&mut self, _envs: std::ops::Range<usize>) -> Result<Vec<u8>> {
        Err(EnvError::NoCheckpoint(self.spec().name.clone()))
    }
    /// The physics state each environment's last step led to (before any auto-reset), `[envs, state_dim]`,
    /// and `state_dim`: what rendering a queried segment needs. `None` where the observation is the state
    /// (nav2d).
    fn states(&self) -> Option<(&[f32], usize)> {
        None
    }
}

/// The DMC tasks that run through `jax_env` (Python).
pub const PYTHON_TASKS: &[&str] = &["walker_walk", "walker_run", "cheetah_run", "quadruped_walk", "quadruped_run", "humanoid_stand"];

/// How to build environments: `backend` is `native` (nav2d), `mjx`, `warp` (MuJoCo Warp through MJX) or
/// `cpu` (dm_control's suite) or
/// `host` (MetaWorld and Gymnasium in worker processes).
#[derive(Debug, Clone, PartialEq)]
pub struct EnvOptions<'a> {
    pub task: &'a str,
    pub backend: &'a str,
    pub solver: &'a str,
    pub episode_len: usize,
    /// Cores the `cpu` backend steps the batch on (`env.threads`; 0 = one per core on 8 or more, 1 = this process alone).
    pub threads: usize,
    /// Where `jax_env/` is importable from (prepended to Python's `sys.path`), and where `host_env/` is.
    pub python_path: &'a str,
    /// The host backend's `[env]` keys (interpreter, Gymnasium id, workers, timeout).
    pub host: host::HostOptions,
}

/// Build `seeds.len()` environments (one seed per environment: its reset stream).
pub fn make(opts: &EnvOptions, seeds: &[u64]) -> Result<Box<dyn BatchEnv>> {
    match opts.task {
        "nav2d" => Ok(Box::new(nav2d::Nav2d::new(seeds.len(), opts.episode_len))),
        t if PYTHON_TASKS.contains(&t) => make_python(opts, seeds),
        t if host::HostTask::resolve(t, &opts.host).is_some() => {
            Ok(Box::new(host::HostPool::new(t, &opts.host, seeds, opts.episode_len, opts.python_path)?))
        }
        other => Err(EnvError::UnknownTask(other.to_string())),
    }
}

#[cfg(feature = "python")]
fn make_python(opts: &EnvOptions, seeds: &[u64]) -> Result<Box<dyn BatchEnv>> {
    Ok(Box::new(python::PyBatchEnv::new(opts, seeds)?))
}

/// Whether JAX (in the embedded interpreter) runs on a GPU: what `env.backend = "auto"`
/// asks before it picks `mjx`. `Ok(false)` when JAX is not importable.
#[cfg(feature = "python")]
pub fn jax_has_gpu() -> Result<bool> {
    python::jax_has_gpu()
}

#[cfg(not(feature = "python"))]
pub fn jax_has_gpu() -> Result<bool> {
    Ok(false)
}

#[cfg(not(feature = "python"))]
fn make_python(opts: &EnvOptions, _seeds: &[u64]) -> Result<Box<dyn BatchEnv>> {
    Err(EnvError::NoPython { task: opts.task.to_string() })
}
