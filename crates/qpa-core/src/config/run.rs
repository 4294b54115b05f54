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
    /// Also keep every run's networks every this many environment steps, as `agent-<step>.safetensors` in
    /// its directory; the final ones (`agent.safetensors`) are always kept. 0: the final ones only. Default: 0.
    pub save_every: u64,
    /// A run directory whose final networks (its `agent.safetensors`) every run starts from instead of a
    /// fresh initialisation: the parts `run.init_parts` names; the run evaluates them at step 0. Their shapes
    /// must be this run's. Empty: none. Default: "".
    pub init_from: String,
    /// What `run.init_from` gives: `policy` (SAC's actor, twin critics, their targets and log α) and/or
    /// `reward` (the reward ensemble, for the methods that learn one). Default: `["policy"]`.
    pub init_parts: Vec<InitPart>,
}

/// A part of a saved agent that `run.init_from` starts a run from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InitPart {
    /// SAC's actor, twin critics, their targets and log α.
    Policy,
    /// The reward ensemble.
    Reward,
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
            save_every: 0,
            init_from: String::new(),
            init_parts: vec![InitPart::Policy],
        }
    }
}
