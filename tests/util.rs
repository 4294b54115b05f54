//! Shared helpers of the integration tests.

use std::path::{Path, PathBuf};

use qpa_core::config::{self, RunPlan};

/// Plans from inline TOML plus `--set` strings.
pub fn plans(text: &str, sets: &[&str]) -> Vec<RunPlan> {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    config::parse(text, &sets).unwrap().expand().unwrap()
}

/// A small nav2d SAC config the CPU trains in seconds.
pub const TINY_NAV2D: &str = r#"
[run]
task = "nav2d"
seeds = [0]
total_steps = 300
seed_steps = 100
eval_every = 150
eval_episodes = 2
[env]
episode_len = 30
[sac]
hidden_dim = 32
hidden_layers = 2
batch_size = 32
replay_capacity = 10000
"#;

/// The `qpa` binary under test.
pub fn qpa() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_qpa"))
}

pub fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}
