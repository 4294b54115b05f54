//! The checkpoint file of a run group: a layout version, then what the group's loop saves (the SAC loop's
//! and PrefPPO's own structs, each beside its loop: everything it would need to go on as if never
//! stopped). One file per group, written to a temporary name, synced, then renamed over the previous one,
//! so a process killed at any moment leaves either the old or the new checkpoint, never a torn one. This
//! module knows the file, not what is in it.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use crate::bail;
use crate::error::{Context, Result};
use serde::Serialize;

/// Bumped whenever the layout changes: an old checkpoint is refused by name, not misread.
/// 2: the twin critics are one network of 2R slots (`nets::Critic`), its optimizer 2R slots.
/// 3: `eval.csv` has a `diverged_episodes` column (a resumed run appends to its file); the replay buffer
///    keeps RUNE's bonus column.
/// 4: a PrefPPO checkpoint keeps the rollout under way when a stop came inside one (`train_ppo::PpoCheckpoint::rollout`).
/// 5: the replay buffer keeps each run's stored transitions only, not its whole capacity.
pub(crate) const VERSION: u32 = 6;

/// Where and how often a group saves itself.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckpointSpec {
    pub path: PathBuf,
    /// Environment steps per run between checkpoints.
    pub every: u64,
}

/// `value` to `path` atomically: `path.tmp`, fsync, rename over `path`, fsync the directory.
pub(crate) fn write_atomic<T: Serialize>(value: &T, path: &Path) -> Result<()> {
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

pub(crate) fn read<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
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
pub(crate) fn check(path: &Path, found: &[String], runs: &[String]) -> Result<()> {
    if found != runs {
        bail!("checkpoint {} belongs to runs [{}], not [{}]", path.display(), found.join(", "), runs.join(", "));
    }
    Ok(())
}
