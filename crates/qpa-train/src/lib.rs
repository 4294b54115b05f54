//! The training loops of qpa: a group of runs that share network shapes trains as one batch, each run
//! writing into its own directory (`train.csv`, `eval.csv`, `sessions.csv`). The SAC methods' loop is
//! [`group`] (its [`group::Group::step`] is Algorithm 1's), PrefPPO's is [`prefppo`]; both take their
//! feedback sessions from [`feedback`] and save themselves through [`checkpoint`]; what QPA adds to PEBBLE
//! is [`qpa`]. Every run keeps its final networks ([`saved`]), which [`saved_eval`] evaluates again and
//! `run.init_from` starts new runs from. No argument parsing and
//! no reports: the `qpa` binary (`qpa-cli`) does those.

pub mod checkpoint;
pub mod configs;
pub mod csvlog;
pub mod device_setup;
pub mod envs;
pub mod error;
pub mod eval;
pub mod feedback;
pub mod group;
pub mod human;
pub mod mrn;
pub mod noise;
pub mod options;
pub mod prefppo;
pub mod progress;
pub mod qpa;
pub mod reward_diag;
pub mod runs;
pub mod saved;
pub mod saved_eval;
pub mod stop;

use std::path::{Path, PathBuf};

use crate::error::{Context, Result};
use burn::tensor::Device;
use qpa_core::config::{Method, RunPlan};

pub use options::{TrainOptions, overlap_env_requested};
pub use progress::stderr_is_a_log;
pub use runs::{EvalResult, RunSummary};

/// Train one group with its method's loop: PrefPPO's on-policy loop, or the SAC loop for the others.
pub fn train_group(plans: &[RunPlan], dirs: &[PathBuf], device: &Device, opts: &TrainOptions) -> Result<Vec<RunSummary>> {
    match plans[0].config.run.method {
        Method::Prefppo => prefppo::train_group(plans, dirs, device, opts),
        _ => group::train_group(plans, dirs, device, opts),
    }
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
