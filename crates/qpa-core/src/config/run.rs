//! `[run]`: what a run trains and for how long (the training loops in `qpa-train` read it).

use serde::{Deserialize, Serialize};

use crate::config::Method;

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
