//! What a PrefPPO group saves: its loop state (worked on in place), the rollout under way and its update's
//! progress, the observation statistics, and the checkpoint that holds them beside the learner, the
//! environments and the feedback side's state.

use std::path::Path;

use crate::error::Result;
use serde::{Deserialize, Serialize};

use qpa_core::config::{Config, PpoConfig};
use qpa_core::rng::{Rng, Stream, stream};
use qpa_learn::entropy::RunningStd;
use qpa_learn::ppo::{PpoMetrics, PpoState};

use crate::checkpoint::{self, VERSION};
use crate::feedback::FeedbackState;
use crate::runs::RunRecords;

/// PrefPPO's loop state, worked on in place (a rollout in flight, when there is one, is the checkpoint's
/// `rollout`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PpoLoopState {
    pub steps: u64,
    pub next_eval: u64,
    pub first_done: bool,
    pub last_session: u64,
    pub episodes: Vec<u64>,
    /// The id the next episode of each run gets (its preference recorder's episode ids).
    pub next_id: Vec<u64>,
    /// The environments' current observations (raw, before normalisation).
    pub raw: Vec<f32>,
    pub ep_reward: Vec<f64>,
    pub ep_truth: Vec<f64>,
    pub batch_reward: Vec<f32>,
    pub last: Option<PpoMetrics>,
    pub norm: ObsNorm,
    pub act_rngs: Vec<Rng>,
    pub mb_rngs: Vec<Rng>,
    /// Observations of the unsupervised phase (its kNN state entropy's memory).
    pub unsup_obs: Vec<Vec<f32>>,
    pub ent_std: RunningStd,
    pub records: RunRecords,
}

impl PpoLoopState {
    /// The state before the first step, the environments at `raw`.
    pub(super) fn new(cfg: &Config, seeds: &[u64], obs_dim: usize, raw: Vec<f32>) -> Self {
        let (runs, e) = (seeds.len(), cfg.run.envs_per_run);
        let mut norm = ObsNorm::new(runs, obs_dim, cfg.ppo.normalize_obs);
        norm.update(&raw, e);
        PpoLoopState {
            steps: 0,
            next_eval: cfg.run.eval_every,
            first_done: false,
            last_session: 0,
            episodes: vec![0; runs],
            next_id: vec![e as u64; runs],
            raw,
            ep_reward: vec![0.0; runs * e],
            ep_truth: vec![0.0; runs * e],
            batch_reward: vec![f32::NAN; runs],
            last: None,
            norm,
            act_rngs: seeds.iter().map(|&s| stream(s, Stream::Act, 0)).collect(),
            mb_rngs: seeds.iter().map(|&s| stream(s, Stream::Replay, 0)).collect(),
            unsup_obs: vec![Vec::new(); runs],
            ent_std: RunningStd::new(runs),
            records: RunRecords::new(runs),
        }
    }
}

/// A PrefPPO group's checkpoint: the same file, version and guarantees as the SAC loop's
/// ([`crate::group::GroupCheckpoint`]), with PPO's learner and loop instead of SAC's and no replay buffer.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PpoCheckpoint {
    pub version: u32,
    pub runs: Vec<String>,
    pub state: PpoLoopState,
    pub ppo: PpoState,
    pub env: Vec<u8>,
    pub eval_env: Vec<u8>,
    pub prefs: FeedbackState,
    /// The rollout under way when a stop request came inside it (`None` for a checkpoint between rollouts).
    pub rollout: Option<PpoRollout>,
}

/// What [`PpoCheckpoint`] holds, borrowed from the running group; preceded by the version it reads back
/// as one (postcard writes a struct as its fields in order).
#[derive(Serialize)]
pub struct PpoCheckpointParts<'a> {
    pub runs: &'a [String],
    pub state: &'a PpoLoopState,
    pub ppo: &'a PpoState,
    pub env: &'a [u8],
    pub eval_env: &'a [u8],
    pub prefs: &'a FeedbackState,
    pub rollout: Option<&'a PpoRollout>,
}

impl PpoCheckpoint {
    pub fn save(parts: &PpoCheckpointParts, path: &Path) -> Result<()> {
        checkpoint::write_atomic(&(VERSION, parts), path)
    }

    pub fn load(path: &Path, runs: &[String]) -> Result<Self> {
        let ck: PpoCheckpoint = checkpoint::read(path)?;
        checkpoint::check(path, &ck.runs, runs)?;
        Ok(ck)
    }
}

/// A rollout under way, as a checkpoint made inside it keeps it: its steps so far (`t` of `ppo.n_steps`;
/// rows `[t, R·E]` of each buffer, the observations normalised as the networks saw them), gSDE's current
/// exploration noise and, once every step is taken, its update's progress.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct PpoRollout {
    /// A pretraining rollout (decided when it began: its reward is the state entropy, its passes `unsup_epochs`).
    pub(super) unsup: bool,
    pub(super) t: usize,
    pub(super) obs: Vec<f32>,
    pub(super) act: Vec<f32>,
    pub(super) rew: Vec<f32>,
    pub(super) val: Vec<f32>,
    pub(super) logp: Vec<f32>,
    pub(super) done: Vec<bool>,
    pub(super) noise: Vec<f32>,
    pub(super) update: Option<UpdateProgress>,
}

/// A rollout's update under way: its advantages, returns and clip range, the pass and the first row of its
/// next minibatch, and that pass's per-run shuffles of the rows (empty between passes: the next pass draws
/// them from the minibatch streams).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct UpdateProgress {
    pub(super) adv: Vec<f32>,
    pub(super) ret: Vec<f32>,
    pub(super) clip: f64,
    pub(super) epoch: usize,
    pub(super) start: usize,
    pub(super) perms: Vec<Vec<usize>>,
}

impl PpoRollout {
    /// An empty rollout with room for `rows` = `n_steps` · R·E transitions of `o`-dim observations, `a`-dim actions.
    pub(super) fn new(unsup: bool, rows: usize, o: usize, a: usize) -> Self {
        PpoRollout {
            unsup,
            t: 0,
            obs: Vec::with_capacity(rows * o),
            act: Vec::with_capacity(rows * a),
            rew: Vec::with_capacity(rows),
            val: Vec::with_capacity(rows),
            logp: Vec::with_capacity(rows),
            done: Vec::with_capacity(rows),
            noise: Vec::new(),
            update: None,
        }
    }

    /// Where in the rollout this is, for the stop and resume lines.
    pub(super) fn position(&self, p: &PpoConfig) -> String {
        let passes = if self.unsup { p.unsup_epochs } else { p.n_epochs };
        match &self.update {
            None => format!("inside a rollout (after {} of its {} steps)", self.t, p.n_steps),
            Some(u) => format!("inside a rollout's update (pass {} of {passes}, at row {})", u.epoch + 1, u.start),
        }
    }
}

/// Running mean and variance of each run's observations (stable-baselines3's `VecNormalize`: pseudo-count
/// 1e-4, ε = 1e-8, clipped to ±10), or the identity when off.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct ObsNorm {
    on: bool,
    dim: usize,
    mean: Vec<f64>,
    var: Vec<f64>,
    count: Vec<f64>,
}

impl ObsNorm {
    pub(super) fn new(runs: usize, dim: usize, on: bool) -> Self {
        ObsNorm { on, dim, mean: vec![0.0; runs * dim], var: vec![1.0; runs * dim], count: vec![1e-4; runs] }
    }

    /// Add `obs` `[R·per_run, dim]`, each run's rows as one batch.
    pub(super) fn update(&mut self, obs: &[f32], per_run: usize) {
        if !self.on {
            return;
        }
        let d = self.dim;
        for r in 0..self.count.len() {
            let rows = &obs[r * per_run * d..(r + 1) * per_run * d];
            let nb = per_run as f64;
            let tot = self.count[r] + nb;
            for j in 0..d {
                let bm = rows.chunks(d).map(|x| x[j] as f64).sum::<f64>() / nb;
                let bv = rows.chunks(d).map(|x| (x[j] as f64 - bm).powi(2)).sum::<f64>() / nb;
                let (m, v) = (self.mean[r * d + j], self.var[r * d + j]);
                let delta = bm - m;
                self.mean[r * d + j] = m + delta * nb / tot;
                self.var[r * d + j] = (v * self.count[r] + bv * nb + delta * delta * self.count[r] * nb / tot) / tot;
            }
            self.count[r] = tot;
        }
    }

    /// `obs` `[R·per_run, dim]` normalised by each run's statistics.
    pub(super) fn normalize(&self, obs: &[f32], per_run: usize) -> Vec<f32> {
        if !self.on {
            return obs.to_vec();
        }
        let d = self.dim;
        obs.chunks(d)
            .enumerate()
            .flat_map(|(i, x)| {
                let r = i / per_run;
                (0..d).map(move |j| ((x[j] as f64 - self.mean[r * d + j]) / (self.var[r * d + j] + 1e-8).sqrt()).clamp(-10.0, 10.0) as f32)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn observation_statistics_are_kept_per_run() {
        let mut norm = ObsNorm::new(2, 1, true);
        // run 0 sees 1, 3 and run 1 sees 10, 30 (two envs each)
        norm.update(&[1.0, 3.0, 10.0, 30.0], 2);
        let z = norm.normalize(&[2.0, 3.0, 20.0, 30.0], 2);
        // means 2 and 20 (up to the 1e-4 pseudo-count), stds 1 and 10
        assert!(z[0].abs() < 1e-3 && (z[1] - 1.0).abs() < 1e-3, "{z:?}");
        assert!(z[2].abs() < 1e-3 && (z[3] - 1.0).abs() < 1e-3, "{z:?}");
    }
}
