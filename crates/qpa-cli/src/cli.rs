//! The `qpa` command line, shared by the binary and the Python extension (`qpa-py`).

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use qpa_learn::device::DeviceChoice;

#[derive(Parser)]
#[command(name = "qpa", version, about = "Preference-based RL (QPA, PEBBLE, SURF, SAC) batched over runs")]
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
        /// Compute device: cpu (flex), wgpu or vulkan (GPU builds).
        #[arg(long, default_value = "cpu")]
        device: String,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// Time fixed workloads on a device: matmul peak, batched SAC updates at paper sizes, reward-model
    /// training and whole-buffer relabelling. Writes a markdown table.
    Bench {
        /// Compute device: cpu (flex), wgpu or vulkan (GPU builds).
        #[arg(long, default_value = "cpu")]
        device: String,
        /// Run counts R to time the SAC update at.
        #[arg(long, value_delimiter = ',', default_value = "1,5,15,45")]
        runs: Vec<usize>,
        /// Network and batch sizes (the paper's walker sizes by default).
        #[arg(long, default_value_t = 24)]
        obs: usize,
        #[arg(long, default_value_t = 6)]
        act: usize,
        #[arg(long, default_value_t = 1024)]
        hidden: usize,
        #[arg(long, default_value_t = 1024)]
        batch: usize,
        /// Timed iterations per row (after warm-up).
        #[arg(long, default_value_t = 20)]
        iters: usize,
        /// Transitions per run to relabel.
        #[arg(long, default_value_t = 500_000)]
        relabel: usize,
        /// Matmul size for the peak row.
        #[arg(long, default_value_t = 8192)]
        matmul: usize,
        /// Markdown file to write (also printed).
        #[arg(long)]
        out: Option<PathBuf>,
    },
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
    },
}

/// Run the `qpa` command line `args` (the first item is the program name); returns the exit code.
/// Errors print as one line, `error: <chain>`.
pub fn run<I: IntoIterator<Item = String>>(args: I) -> i32 {
    let cli = match Cli::try_parse_from(args) {
        Ok(c) => c,
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() { 2 } else { 0 };
        }
    };
    let result = match cli.command {
        Command::Train { config, sets, out, device, quiet } => device
            .parse::<DeviceChoice>()
            .map_err(anyhow::Error::from)
            .and_then(|d| crate::run_train(&config, &sets, &out, d, !quiet).map(|_| ())),
        Command::Bench { device, runs, obs, act, hidden, batch, iters, relabel, matmul, out } => {
            let spec = crate::bench::BenchSpec { runs, obs, act, hidden, batch, iters, relabel, matmul };
            device
                .parse::<DeviceChoice>()
                .map_err(anyhow::Error::from)
                .and_then(|d| crate::bench::run(d, &spec, out.as_deref()))
        }
        Command::Report { runs, out, last } => crate::report::report(&runs, &out, last).map(|table| {
            println!("{table}");
            eprintln!("wrote {}", out.display());
        }),
    };
    match result {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("error: {e:#}");
            1
        }
    }
}
