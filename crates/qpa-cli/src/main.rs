//! `qpa`: train preference-based RL agents, many runs batched at once.

use std::path::PathBuf;
use std::process::ExitCode;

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
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Train { config, sets, out, device, quiet } => device
            .parse::<DeviceChoice>()
            .map_err(anyhow::Error::from)
            .and_then(|d| qpa_cli::run_train(&config, &sets, &out, d, !quiet).map(|_| ())),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
