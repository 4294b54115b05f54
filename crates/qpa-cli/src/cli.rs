//! The `qpa` command line, shared by the binary and the Python extension (`qpa-py`).

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use qpa_learn::device::DeviceChoice;
use qpa_learn::nets::{MatmulPrecision, set_matmul_precision};

fn parse_precision(s: &str) -> Result<MatmulPrecision, String> {
    MatmulPrecision::parse(s).ok_or_else(|| format!("unknown matmul precision `{s}` (expected f32, tf32, bf16 or f16)"))
}

#[derive(Parser)]
#[command(
    name = "qpa",
    version,
    about = "Preference-based RL batched over runs: QPA, PEBBLE, SURF, PrefPPO, MRN, RUNE and SAC on the true reward"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train every run of a config (seeds x sweep grid), batching runs with equal network shapes.
    Train {
        /// The TOML config (repeatable: every config's runs train, batched where shapes agree).
        #[arg(long, required = true)]
        config: Vec<PathBuf>,
        /// Override a key by its TOML path: `--set sac.critic_tau=0.01` (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// Parent directory of the run directories.
        #[arg(long, default_value = "runs")]
        out: PathBuf,
        /// Compute device: cpu (flex), or in GPU builds cuda (NVIDIA), vulkan or wgpu.
        #[arg(long, default_value = "cpu")]
        device: String,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
        /// Operand precision of the networks' matmuls: f32, tf32, bf16 or f16 (tensor cores on a GPU). tf32: f32
        /// operands cuBLAS may round to TF32 (QPA_MATMUL=cublas); the other matmul ways compute it as f32.
        #[arg(long, default_value = "f32", value_parser = parse_precision)]
        matmul_precision: MatmulPrecision,
        /// Start every run from the saved agent of this run directory (or agent file): `run.init_from`. The
        /// runs evaluate it at step 0.
        #[arg(long, value_name = "RUN_DIR")]
        init_from: Option<PathBuf>,
        /// What --init-from gives, comma-separated: policy (SAC's actor, critics, their targets, log α) and/or
        /// reward (the reward ensemble): `run.init_parts`. Default: policy.
        #[arg(long, value_delimiter = ',', requires = "init_from", value_parser = ["policy", "reward"])]
        init_parts: Vec<String>,
    },
    /// Evaluate the saved agents of runs again (`agent.safetensors` in each run directory). Without --seeds
    /// or --episodes the final evaluation is replayed: on the CPU its returns are the last row of `eval.csv`.
    /// Writes `eval_saved.csv` beside `eval.csv` and prints one line per run.
    Eval {
        /// Run directories, or agent files (`agent-<step>.safetensors` of `run.save_every`).
        #[arg(required = true)]
        runs: Vec<PathBuf>,
        /// Episodes per evaluation seed (default: the run's `run.eval_episodes`).
        #[arg(long)]
        episodes: Option<usize>,
        /// Evaluation seeds, comma-separated: fresh episodes whose environments are seeded as a run of that
        /// seed seeds its own (default: the final evaluation replayed, from the state saved with the agent).
        #[arg(long, value_delimiter = ',')]
        seeds: Vec<u64>,
        /// Actions sampled from the policy instead of its mean.
        #[arg(long)]
        stochastic: bool,
        /// Segment pairs of the episodes on which a saved reward model is ranked against the true reward (0: none).
        #[arg(long, default_value_t = 200)]
        pairs: usize,
        /// Compute device: cpu (flex), or in GPU builds cuda (NVIDIA), vulkan or wgpu.
        #[arg(long, default_value = "cpu")]
        device: String,
        /// Also write the first episode of each run's evaluation as an animated PNG into DIR (DMC tasks are
        /// rendered by MuJoCo: MUJOCO_GL=osmesa on a CPU machine, egl on a GPU one).
        #[arg(long, value_name = "DIR")]
        video: Option<PathBuf>,
    },
    /// `train` that survives being killed: checkpoints every group, and `--resume DIR` finishes a sweep
    /// (finished runs are skipped, unfinished groups continue from their last checkpoint). Groups may train
    /// concurrently: `--gpus`/`--workers` (processes of this host) or `--ray ADDRESS` (a Ray cluster).
    Sweep {
        /// The TOML configs (as `train`); not with --resume, which reads them from the sweep directory.
        #[arg(long, required_unless_present_any = ["resume", "list_groups"], conflicts_with_all = ["resume", "list_groups"])]
        config: Vec<PathBuf>,
        /// Override a key by its TOML path, as `train --set` (repeatable); not with --resume, which reads
        /// them from the sweep directory.
        #[arg(long = "set", value_name = "KEY=VALUE", conflicts_with = "resume")]
        sets: Vec<String>,
        /// The sweep directory (parent of the run directories).
        #[arg(long, default_value = "runs")]
        out: PathBuf,
        /// Continue the sweep in this directory.
        #[arg(long, value_name = "DIR")]
        resume: Option<PathBuf>,
        /// Environment steps per run between checkpoints.
        #[arg(long, default_value_t = 10_000, conflicts_with = "resume")]
        checkpoint_every: u64,
        /// Only write the sweep directory (sweep.toml, run directories); train it later with --resume.
        #[arg(long, conflicts_with = "resume")]
        prepare: bool,
        /// Print the groups of the sweep in DIR as JSON lines (`group`, `runs`, `task`, `method`, `finished`).
        #[arg(long, value_name = "DIR")]
        list_groups: Option<PathBuf>,
        /// With --resume: train only this group (its index in --list-groups).
        #[arg(long, value_name = "K", requires = "resume", conflicts_with_all = ["gpus", "workers", "ray"])]
        group: Option<usize>,
        /// Train groups concurrently, one process per listed GPU, each pinned to its device.
        #[arg(long, value_name = "I,J,...", conflicts_with_all = ["workers", "ray"])]
        gpus: Option<String>,
        /// Train groups concurrently in this many processes sharing --device (e.g. CPU cores).
        #[arg(long, value_name = "N", conflicts_with = "ray")]
        workers: Option<usize>,
        /// Submit each group as a task to the Ray cluster at ADDRESS (`HOST:PORT` or `auto`). The sweep
        /// directory and the qpa binary must be at the same paths on every node.
        #[arg(long, value_name = "ADDRESS")]
        ray: Option<String>,
        /// GPUs a group's Ray task asks for (0 for CPU-only clusters).
        #[arg(long, default_value_t = 1.0, requires = "ray")]
        ray_gpus_per_group: f64,
        /// Times Ray retries a group whose worker was lost (it resumes from its checkpoint).
        #[arg(long, default_value_t = 3, requires = "ray")]
        ray_max_retries: u32,
        /// The Python that has `ray` installed (runs the driver); default $QPA_PYTHON, else python3.
        #[arg(long, requires = "ray")]
        python: Option<PathBuf>,
        /// Compute device: cpu (flex), or in GPU builds cuda (NVIDIA), vulkan or wgpu (every group's process).
        #[arg(long, default_value = "cpu")]
        device: String,
        /// No progress bar (each group's log gets timing lines instead).
        #[arg(long)]
        quiet: bool,
        /// Operand precision of the networks' matmuls: f32, tf32, bf16 or f16 (tensor cores on a GPU). tf32: f32
        /// operands cuBLAS may round to TF32 (QPA_MATMUL=cublas); the other matmul ways compute it as f32.
        #[arg(long, default_value = "f32", value_parser = parse_precision)]
        matmul_precision: MatmulPrecision,
    },
    /// Time fixed workloads on a device: matmul peak, batched SAC updates at paper sizes, reward-model
    /// training and whole-buffer relabelling. Writes a markdown table (the `qpa-bench` binary is the same).
    Bench(qpa_bench::BenchArgs),
    /// Figures and table of finished (or running) runs: learning curves with a 95% band over seeds,
    /// query log-likelihood curves, and mean ± std over the final evaluations, grouped by config less seed.
    Report {
        /// Run directories, or directories above them (searched for `config.toml`).
        #[arg(required = true)]
        runs: Vec<PathBuf>,
        /// Where `curves_<task>.png`, `loglik_<task>.png` and `table.md` go.
        #[arg(long, default_value = "report")]
        out: PathBuf,
        /// Evaluations at the end of each run that the table averages.
        #[arg(long, default_value_t = 10)]
        last: usize,
        /// A CSV of the seed paper's table (`task,feedback,method,mean,std`, e.g. `results/seed_table.csv`):
        /// also write `comparison.md`, our cells beside the paper's.
        #[arg(long)]
        paper: Option<PathBuf>,
        /// Compare every run as it was at this step (evaluations and sessions after it are left out):
        /// for runs that got to different steps, e.g. methods trained side by side for the same time.
        /// `common`: per task, the last evaluation step every run of the task reached.
        #[arg(long, value_name = "STEP|common")]
        up_to: Option<crate::report::UpTo>,
    },
}

/// `--set` overrides of `--init-from DIR --init-parts ...`: the directory as an absolute path where it exists
/// (the resolved `config.toml` then names it from anywhere).
fn init_sets(dir: &std::path::Path, parts: &[String]) -> Vec<String> {
    let dir = std::fs::canonicalize(dir).unwrap_or_else(|_| dir.to_path_buf());
    let mut sets = vec![format!("run.init_from={}", toml::Value::String(dir.display().to_string()))];
    if !parts.is_empty() {
        let list: Vec<toml::Value> = parts.iter().map(|p| toml::Value::String(p.clone())).collect();
        sets.push(format!("run.init_parts={}", toml::Value::Array(list)));
    }
    sets
}

/// Run the `qpa` command line `args` (the first item is the program name); returns the exit code.
/// Errors print as one line, `error: <chain>`.
pub fn run<I: IntoIterator<Item = String>>(args: I) -> i32 {
    crate::memory::keep_freed_memory();
    let cli = match Cli::try_parse_from(args) {
        Ok(c) => c,
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() { 2 } else { 0 };
        }
    };
    if let Err(e) = qpa_learn::nets::matmul_way_from_env() {
        eprintln!("error: {e}");
        return 2;
    }
    if matches!(cli.command, Command::Train { .. } | Command::Sweep { .. })
        && let Err(e) = qpa_train::stop::install()
    {
        eprintln!("warning: SIGINT/SIGTERM will end training without a checkpoint ({e})");
    }
    let result = match cli.command {
        Command::Train { config, mut sets, out, device, quiet, matmul_precision, init_from, init_parts } => {
            set_matmul_precision(matmul_precision);
            if let Some(dir) = init_from {
                sets.extend(init_sets(&dir, &init_parts));
            }
            device
                .parse::<DeviceChoice>()
                .map_err(anyhow::Error::from)
                .and_then(|d| crate::run_train(&config, &sets, &out, d, !quiet).map(|_| ()))
        }
        Command::Eval { runs, episodes, seeds, stochastic, pairs, device, video } => {
            let spec = qpa_train::saved_eval::EvalSpec { episodes, seeds, stochastic, pairs, record_episode: false };
            (|| -> anyhow::Result<()> {
                let d = qpa_train::device_setup::select(device.parse::<DeviceChoice>()?)?;
                crate::eval::run_eval(&runs, &spec, &d, video.as_deref())
            })()
        }
        Command::Sweep {
            config,
            sets,
            out,
            resume,
            checkpoint_every,
            prepare,
            list_groups,
            group,
            gpus,
            workers,
            ray,
            ray_gpus_per_group,
            ray_max_retries,
            python,
            device,
            quiet,
            matmul_precision,
        } => {
            set_matmul_precision(matmul_precision);
            let spread = gpus.is_some() || workers.is_some() || ray.is_some();
            (|| -> anyhow::Result<()> {
                if let Some(dir) = &list_groups {
                    return crate::distribute::list_groups(dir);
                }
                if let Some(ids) = &gpus {
                    crate::distribute::parse_gpus(ids).map_err(anyhow::Error::msg)?; // before anything is written
                }
                let d: DeviceChoice = device.parse()?;
                let dir = match &resume {
                    Some(dir) => dir.clone(),
                    None if checkpoint_every == 0 => anyhow::bail!("--checkpoint-every must be at least 1"),
                    None if prepare || spread => {
                        crate::prepare_sweep(&config, &sets, &out, checkpoint_every)?;
                        out.clone()
                    }
                    None => return crate::run_sweep(&config, &sets, &out, d, !quiet, checkpoint_every).map(|_| ()),
                };
                let precision = matmul_precision.name();
                if prepare {
                    eprintln!("prepared {}: train it with `qpa sweep --resume {}`", dir.display(), dir.display());
                    Ok(())
                } else if let Some(ids) = gpus {
                    let ids = crate::distribute::parse_gpus(&ids).map_err(anyhow::Error::msg)?;
                    crate::distribute::run_pool(&dir, &crate::distribute::Slots::Gpus(ids), &device, precision)
                } else if let Some(n) = workers {
                    crate::distribute::run_pool(&dir, &crate::distribute::Slots::Workers(n), &device, precision)
                } else if let Some(address) = ray {
                    let spec = crate::distribute::RaySpec {
                        address,
                        gpus_per_group: ray_gpus_per_group,
                        max_retries: ray_max_retries,
                        python: python.unwrap_or_else(|| std::env::var_os("QPA_PYTHON").unwrap_or("python3".into()).into()),
                    };
                    crate::distribute::run_ray(&dir, &spec, &device, precision)
                } else {
                    crate::resume_sweep(&dir, d, !quiet, group).map(|_| ())
                }
            })()
        }
        Command::Bench(args) => args.run(),
        Command::Report { runs, out, last, paper, up_to } => {
            crate::report::report_against(&runs, &out, last, paper.as_deref(), up_to).map(|table| {
                println!("{table}");
                eprintln!("wrote {}", out.display());
            })
        }
    };
    match result {
        Ok(()) => 0,
        Err(e) => match stopped_in(&e) {
            Some(s) => {
                eprintln!("{s}");
                s.signal.exit_code()
            }
            None => {
                eprintln!("error: {e:#}");
                1
            }
        },
    }
}

/// The stop request an error ends with: a [`qpa_train::stop::Stopped`] it was made from (a pool of group
/// processes), or one inside the [`qpa_train::error::TrainError`] of a training, under any contexts.
fn stopped_in(e: &anyhow::Error) -> Option<&qpa_train::stop::Stopped> {
    e.downcast_ref::<qpa_train::stop::Stopped>().or_else(|| e.downcast_ref::<qpa_train::error::TrainError>().and_then(|t| t.stopped()))
}
