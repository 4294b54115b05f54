//! What a SAC-family group saves: the loop's own state, which [`super::Group`] works on in place, and the
//! checkpoint that holds it beside the networks, the replay buffer, the environments and the feedback
//! side's state.

use std::path::Path;

use crate::error::Result;
use serde::{Deserialize, Serialize};

use qpa_core::config::Config;
use qpa_core::replay::ReplayBuffer;
use qpa_core::rng::{Rng, Stream, stream};
use qpa_learn::entropy::RunningStd;
use qpa_learn::sac::{HostMetrics, SacState, UpdateMetrics};

use crate::checkpoint::{self, VERSION};
use crate::feedback::FeedbackState;
use crate::runs::RunRecords;

/// Everything the loop changes that a checkpoint keeps, besides the networks, the buffers and the
/// environments: the loop works on this struct in place, and a checkpoint writes it as it is.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LoopState {
    /// Environment steps per run so far (each of a run's environments counts).
    pub steps: u64,
    pub next_eval: u64,
    /// Whether PEBBLE's first feedback session is behind.
    pub first_done: bool,
    pub last_session: u64,
    /// `[R]` finished training episodes.
    pub episodes: Vec<u64>,
    /// `[R·E, obs_dim]` the environments' current observations.
    pub obs: Vec<f32>,
    pub open: OpenEpisodes,
    /// The running std of the kNN state-entropy reward (PEBBLE's pretraining).
    pub ent_std: RunningStd,
    pub act_rngs: Vec<Rng>,
    pub replay_rngs: Vec<Rng>,
    /// The last update's metrics read back (what `train.csv` logs).
    pub last: Option<HostMetrics>,
    /// The latest update's metrics, read back at the next episode's end.
    pub pending: Option<Pending>,
    pub records: RunRecords,
}

impl LoopState {
    /// The state before the first step, the environments at `obs`.
    pub(super) fn new(cfg: &Config, seeds: &[u64], obs: Vec<f32>) -> Self {
        let runs = seeds.len();
        LoopState {
            steps: 0,
            // a run started from a saved agent evaluates it first, at step 0
            next_eval: if cfg.run.init_from.is_empty() { cfg.run.eval_every } else { 0 },
            first_done: false,
            last_session: 0,
            episodes: vec![0; runs],
            obs,
            open: OpenEpisodes::new(runs, cfg.run.envs_per_run),
            ent_std: RunningStd::new(runs),
            act_rngs: seeds.iter().map(|&s| stream(s, Stream::Act, 0)).collect(),
            replay_rngs: seeds.iter().map(|&s| stream(s, Stream::Replay, 0)).collect(),
            last: None,
            pending: None,
            records: RunRecords::new(runs),
        }
    }
}

/// An update's metrics before they are read: on the device while training (the read waits for the GPU,
/// so it comes once an episode ends, not after every update), on the host in a checkpoint, which stores
/// them as [`HostMetrics`].
#[derive(Debug, Clone)]
pub enum Pending {
    Device(UpdateMetrics),
    Host(HostMetrics),
}

impl Pending {
    pub fn to_host(&self) -> HostMetrics {
        match self {
            Pending::Device(m) => m.to_host(),
            Pending::Host(h) => h.clone(),
        }
    }
}

impl Serialize for Pending {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        self.to_host().serialize(s)
    }
}

impl<'de> Deserialize<'de> for Pending {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        HostMetrics::deserialize(d).map(Pending::Host)
    }
}

/// The episode each environment is in: running returns and run-local episode ids.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct OpenEpisodes {
    /// `[R·E]` return under the agent's reward so far.
    pub(super) reward: Vec<f64>,
    /// `[R·E]` ground-truth return so far.
    pub(super) truth: Vec<f64>,
    /// `[R·E]` run-local id of the episode.
    pub(super) id: Vec<u64>,
    /// `[R]` the id the run's next episode gets.
    pub(super) next_id: Vec<u64>,
}

impl OpenEpisodes {
    pub(super) fn new(runs: usize, envs_per_run: usize) -> Self {
        let n = runs * envs_per_run;
        OpenEpisodes {
            reward: vec![0.0; n],
            truth: vec![0.0; n],
            id: (0..n).map(|i| (i % envs_per_run) as u64).collect(),
            next_id: vec![envs_per_run as u64; runs],
        }
    }

    /// Env `i` (of run `r`) starts a new episode.
    pub(super) fn restart(&mut self, i: usize, r: usize) {
        self.reward[i] = 0.0;
        self.truth[i] = 0.0;
        self.id[i] = self.next_id[r];
        self.next_id[r] += 1;
    }
}

/// A SAC-family group's checkpoint, as read back.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct GroupCheckpoint {
    pub version: u32,
    /// The run directories' names, in batch order: a checkpoint only resumes the group it was made by.
    pub runs: Vec<String>,
    pub state: LoopState,
    pub sac: SacState,
    pub replay: ReplayBuffer,
    pub env: Vec<u8>,
    pub eval_env: Vec<u8>,
    pub prefs: Option<FeedbackState>,
}

/// What [`GroupCheckpoint`] holds, borrowed from the running group: saving copies nothing (the replay
/// buffers are the bulk of a checkpoint). Preceded by the version, it has [`GroupCheckpoint`]'s fields in
/// the same order, and postcard encodes a struct as its fields in order, so it reads back as one.
#[derive(Serialize)]
pub struct CheckpointParts<'a> {
    pub runs: &'a [String],
    pub state: &'a LoopState,
    pub sac: &'a SacState,
    pub replay: &'a ReplayBuffer,
    pub env: &'a [u8],
    pub eval_env: &'a [u8],
    pub prefs: Option<&'a FeedbackState>,
}

impl GroupCheckpoint {
    /// Write `parts` atomically, streamed: `path.tmp`, fsync, rename over `path`, fsync the directory.
    pub fn save(parts: &CheckpointParts, path: &Path) -> Result<()> {
        checkpoint::write_atomic(&(VERSION, parts), path)
    }

    /// Read a checkpoint made by the group whose run directories are `runs`.
    pub fn load(path: &Path, runs: &[String]) -> Result<Self> {
        let ck: GroupCheckpoint = checkpoint::read(path)?;
        checkpoint::check(path, &ck.runs, runs)?;
        Ok(ck)
    }
}
