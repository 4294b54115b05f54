//! A group's environments: the training and the evaluation batches, each environment's resets from its
//! run's own stream, and which physics backend they get. `env.backend` is taken as written, except that
//! `auto` on a DMC task is decided here, where the run batch is known and JAX can be asked for a GPU
//! ([`qpa_core::config::EnvConfig::dmc_backend`]); each distinct decision is printed once per process.

use std::sync::Mutex;

use crate::error::Result;
use rand::Rng as _;

use qpa_core::config::Config;
use qpa_core::rng::{Stream, stream};
use qpa_env::BatchEnv;

/// The training and the evaluation environments of a group: `run.envs_per_run` and `run.eval_episodes`
/// per run, each environment's resets drawn from its run's own stream.
pub(crate) fn make_envs(cfg: &Config, seeds: &[u64]) -> Result<(Box<dyn BatchEnv>, Box<dyn BatchEnv>)> {
    let e = cfg.run.envs_per_run as u64;
    let env_seeds: Vec<u64> = seeds.iter().flat_map(|&s| (0..e).map(move |i| env_seed(s, Stream::Env, i))).collect();
    // `auto` decides on the training batch; the evaluation environments follow it
    let backend = choose(cfg, env_seeds.len());
    Ok((make(cfg, backend, &env_seeds)?, make_eval_env(cfg, Some(backend), seeds, cfg.run.eval_episodes)?))
}

/// `n` evaluation environments per seed of `seeds`, seeded as a run of that seed seeds its own, on `backend`
/// (`None`: as `env.backend` decides for the training batch of one run).
pub(crate) fn make_eval_env(cfg: &Config, backend: Option<&'static str>, seeds: &[u64], n: usize) -> Result<Box<dyn BatchEnv>> {
    let backend = backend.unwrap_or_else(|| choose(cfg, cfg.run.envs_per_run));
    let eval_seeds: Vec<u64> = seeds.iter().flat_map(|&s| (0..n as u64).map(move |i| env_seed(s, Stream::EvalEnv, i))).collect();
    make(cfg, backend, &eval_seeds).map_err(Into::into)
}

fn make(cfg: &Config, backend: &str, env_seeds: &[u64]) -> qpa_env::Result<Box<dyn BatchEnv>> {
    let python_path = python_path();
    let env_opts = qpa_env::EnvOptions {
        task: &cfg.run.task,
        backend,
        solver: cfg.env.solver.name(),
        episode_len: cfg.env.episode_len,
        threads: cfg.env.threads,
        python_path: &python_path,
        host: (&cfg.env).into(),
    };
    qpa_env::make(&env_opts, env_seeds)
}

/// Where `jax_env/` and `host_env/` are imported from: `QPA_PYTHON_PATH`; else the nearest folder at or above
/// the working directory that holds both (the source tree one works in); else the tree this binary was
/// built from. The working directory comes first because a cargo target dir shared between clones may
/// hand one clone a build that recorded another clone's path.
pub fn python_path() -> String {
    source_tree(std::env::var("QPA_PYTHON_PATH").ok(), std::env::current_dir().ok().as_deref())
}

fn source_tree(chosen: Option<String>, cwd: Option<&std::path::Path>) -> String {
    if let Some(path) = chosen {
        return path;
    }
    let holds_both = |d: &std::path::Path| d.join("jax_env").is_dir() && d.join("host_env").is_dir();
    match cwd.and_then(|cwd| cwd.ancestors().find(|d| holds_both(d))) {
        Some(tree) => tree.display().to_string(),
        None => concat!(env!("CARGO_MANIFEST_DIR"), "/../..").to_string(),
    }
}

pub(crate) fn env_seed(seed: u64, s: Stream, i: u64) -> u64 {
    stream(seed, s, i).random()
}

static LOGGED: Mutex<Vec<String>> = Mutex::new(Vec::new());

/// The backend name for `batch` training environments of `cfg`'s task.
fn choose(cfg: &Config, batch: usize) -> &'static str {
    let choice = cfg.env.dmc_backend(&cfg.run.task, batch, || match qpa_env::jax_has_gpu() {
        Ok(gpu) => gpu,
        Err(e) => {
            eprintln!("env.backend = auto: could not ask JAX for a GPU ({e}); taking none");
            false
        }
    });
    if !choice.reason.is_empty() {
        let line = format!("env.backend = auto: {} for {} ({})", choice.backend.name(), cfg.run.task, choice.reason);
        let mut logged = LOGGED.lock().unwrap_or_else(|p| p.into_inner());
        if !logged.contains(&line) {
            eprintln!("{line}");
            logged.push(line);
        }
    }
    choice.backend.name()
}

#[cfg(test)]
mod tests {
    use super::source_tree;

    #[test]
    fn the_python_sources_come_from_the_tree_the_working_directory_is_in() {
        let root = std::env::temp_dir().join(format!("qpa-source-tree-{}", std::process::id()));
        let inner = root.join("crates/qpa-cli");
        for d in ["jax_env", "host_env", "crates/qpa-cli"] {
            std::fs::create_dir_all(root.join(d)).unwrap();
        }
        assert_eq!(source_tree(None, Some(&inner)), root.display().to_string());
        assert_eq!(source_tree(Some("/chosen".into()), Some(&inner)), "/chosen");
        // a working directory outside any tree: the tree this binary was built from
        let built = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");
        assert_eq!(source_tree(None, Some(std::path::Path::new("/"))), built);
        std::fs::remove_dir_all(&root).unwrap();
    }
}
