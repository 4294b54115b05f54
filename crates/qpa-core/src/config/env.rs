//! `[env]`: the task's environments and where their physics runs (`qpa-env` makes them, `qpa-train`
//! decides `auto` for a batch), and the tasks this build knows.

use serde::{Deserialize, Serialize};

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
    /// (bench/results/2026-12-12-h100-env-rows-and-cpu-crossover.md), while on a loaded 2-core machine 2 were slower than 1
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

#[cfg(test)]
mod tests {
    use crate::config::testing::{MIN, err};
    use crate::config::*;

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
}
