//! Checkpoints of a run group: everything the training loop would need to go on as if never stopped —
//! networks and optimizer states, replay and preference buffers, random generators, environment states,
//! teacher and feedback counters, the loop's counters and the byte length of every CSV log. One file per
//! group, written to a temporary name, synced, then renamed over the previous one, so a process killed at
//! any moment leaves either the old or the new checkpoint, never a torn one.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};

use qpa_core::replay::ReplayBuffer;
use qpa_core::rng::Rng;
use qpa_learn::entropy::RunningStd;
use qpa_learn::ppo::{PpoMetrics, PpoState};
use qpa_learn::sac::{HostMetrics, SacState};

use crate::csvlog::{CsvLog, EVAL_COLUMNS, TRAIN_COLUMNS, columns};
use crate::pref::PrefsState;
use crate::train::{EvalResult, OpenEpisodes, RunSummary};
use crate::train_ppo::{ObsNorm, PpoRollout};

/// Bumped whenever the layout changes: an old checkpoint is refused by name, not misread.
/// 2: the twin critics are one network of 2R slots (`nets::Critic`), its optimizer 2R slots.
/// 3: `eval.csv` has a `diverged_episodes` column (a resumed run appends to its file); the replay buffer
///    keeps RUNE's bonus column.
/// 4: a PrefPPO checkpoint keeps the rollout under way when a stop came inside one (`PpoCheckpoint::rollout`).
/// 5: the replay buffer keeps each run's stored transitions only, not its whole capacity.
pub(crate) const VERSION: u32 = 5;

/// Where and how often a group saves itself.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckpointSpec {
    pub path: PathBuf,
    /// Environment steps per run between checkpoints.
    pub every: u64,
}

/// The training loop's own state.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LoopState {
    pub steps: u64,
    pub next_eval: u64,
    pub first_done: bool,
    pub last_session: u64,
    pub episodes: Vec<u64>,
    pub obs: Vec<f32>,
    pub open: OpenEpisodes,
    pub ent_std: RunningStd,
    pub act_rngs: Vec<Rng>,
    pub replay_rngs: Vec<Rng>,
    pub last: Option<HostMetrics>,
    pub pending: Option<HostMetrics>,
    pub records: RunRecords,
}

/// What every run of a group has logged and counted, for either training loop: non-finite resets, why it
/// stopped (if it did), its evaluations, and the byte length of its `train.csv` and `eval.csv`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunRecords {
    pub nan_resets: Vec<u64>,
    pub errors: Vec<Option<String>>,
    pub evals: Vec<Vec<EvalResult>>,
    pub train_csv: Vec<u64>,
    pub eval_csv: Vec<u64>,
}

impl RunRecords {
    /// The group's records now (flushing its logs to measure them).
    pub fn capture(summaries: &[RunSummary], train: &mut [CsvLog], eval: &mut [CsvLog]) -> Result<Self> {
        Ok(RunRecords {
            nan_resets: summaries.iter().map(|s| s.nan_resets).collect(),
            errors: summaries.iter().map(|s| s.error.clone()).collect(),
            evals: summaries.iter().map(|s| s.evals.clone()).collect(),
            train_csv: train.iter_mut().map(|l| l.offset()).collect::<Result<_>>()?,
            eval_csv: eval.iter_mut().map(|l| l.offset()).collect::<Result<_>>()?,
        })
    }

    /// Put the counts back into the runs' summaries (the logs are reopened by [`open_logs`]).
    pub fn restore(&self, summaries: &mut [RunSummary]) {
        for (r, s) in summaries.iter_mut().enumerate() {
            s.nan_resets = self.nan_resets[r];
            s.error = self.errors[r].clone();
            s.evals = self.evals[r].clone();
        }
    }
}

/// Each run's `train.csv` and `eval.csv` (the task's `final_<info>` columns `info_cols` after the common
/// ones): created, or for a resumed group reopened and cut back to the lengths its checkpoint recorded.
pub fn open_logs(dirs: &[PathBuf], info_cols: &[String], resumed: Option<&RunRecords>) -> Result<(Vec<CsvLog>, Vec<CsvLog>)> {
    let mut eval_cols = columns(EVAL_COLUMNS);
    eval_cols.extend(info_cols.iter().cloned());
    let (mut train, mut eval) = (Vec::with_capacity(dirs.len()), Vec::with_capacity(dirs.len()));
    for (r, dir) in dirs.iter().enumerate() {
        match resumed {
            Some(rec) => {
                train.push(CsvLog::resume(&dir.join("train.csv"), columns(TRAIN_COLUMNS), rec.train_csv[r])?);
                eval.push(CsvLog::resume(&dir.join("eval.csv"), eval_cols.clone(), rec.eval_csv[r])?);
            }
            None => {
                train.push(CsvLog::create(&dir.join("train.csv"), columns(TRAIN_COLUMNS))?);
                eval.push(CsvLog::create(&dir.join("eval.csv"), eval_cols.clone())?);
            }
        }
    }
    Ok((train, eval))
}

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
    pub prefs: Option<PrefsState>,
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
    pub prefs: Option<&'a PrefsState>,
}

impl GroupCheckpoint {
    /// Write `parts` atomically, streamed: `path.tmp`, fsync, rename over `path`, fsync the directory.
    pub fn save(parts: &CheckpointParts, path: &Path) -> Result<()> {
        write_atomic(&(VERSION, parts), path)
    }

    /// Read a checkpoint made by the group whose run directories are `runs`.
    pub fn load(path: &Path, runs: &[String]) -> Result<Self> {
        let ck: GroupCheckpoint = read(path)?;
        check(path, &ck.runs, runs)?;
        Ok(ck)
    }
}

/// PrefPPO's loop state (a rollout in flight, when there is one, is the checkpoint's `rollout`).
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

/// A PrefPPO group's checkpoint: the same file, version and guarantees as [`GroupCheckpoint`], with PPO's
/// learner and loop instead of SAC's and no replay buffer.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PpoCheckpoint {
    pub version: u32,
    pub runs: Vec<String>,
    pub state: PpoLoopState,
    pub ppo: PpoState,
    pub env: Vec<u8>,
    pub eval_env: Vec<u8>,
    pub prefs: PrefsState,
    /// The rollout under way when a stop request came inside it (`None` for a checkpoint between rollouts).
    pub rollout: Option<PpoRollout>,
}

impl PpoCheckpoint {
    pub fn save(&self, path: &Path) -> Result<()> {
        write_atomic(self, path)
    }

    pub fn load(path: &Path, runs: &[String]) -> Result<Self> {
        let ck: PpoCheckpoint = read(path)?;
        check(path, &ck.runs, runs)?;
        Ok(ck)
    }
}

/// `value` to `path` atomically: `path.tmp`, fsync, rename over `path`, fsync the directory.
fn write_atomic<T: Serialize>(value: &T, path: &Path) -> Result<()> {
    let tmp = path.with_extension("tmp");
    {
        let f = std::fs::File::create(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
        let mut out = std::io::BufWriter::new(f);
        postcard::to_io(value, &mut out).with_context(|| format!("cannot write {}", tmp.display()))?;
        out.flush().with_context(|| format!("cannot write {}", tmp.display()))?;
        out.get_ref().sync_all()?;
    }
    std::fs::rename(&tmp, path).with_context(|| format!("cannot move {} to {}", tmp.display(), path.display()))?;
    if let Some(dir) = path.parent()
        && let Ok(d) = std::fs::File::open(dir)
    {
        let _ = d.sync_all();
    }
    Ok(())
}

fn read<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read checkpoint {}", path.display()))?;
    // every layout starts with its version: another layout is refused by its number before the rest is read
    if let Ok((version, _)) = postcard::take_from_bytes::<u32>(&bytes)
        && version != VERSION
    {
        bail!("checkpoint {} has layout version {version}, this qpa reads {VERSION}", path.display());
    }
    postcard::from_bytes(&bytes).with_context(|| format!("checkpoint {} is damaged or from another qpa version", path.display()))
}

/// A checkpoint (of this layout: [`read`] refused any other) made by the group whose run directories are `runs`.
fn check(path: &Path, found: &[String], runs: &[String]) -> Result<()> {
    if found != runs {
        bail!("checkpoint {} belongs to runs [{}], not [{}]", path.display(), found.join(", "), runs.join(", "));
    }
    Ok(())
}
