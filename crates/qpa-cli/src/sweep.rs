//! What `qpa sweep --resume` needs to find a sweep again: its inputs (config texts and `--set`
//! overrides, so that the same runs are expanded in the same order), its checkpoint interval, and where
//! each group's checkpoint and each run's `finished` marker live.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use qpa_core::config::{self, RunPlan};

/// The sweep's inputs, in the sweep directory.
pub const MANIFEST: &str = "sweep.toml";
/// Written into a run directory once its group completed.
pub const FINISHED: &str = "finished";

/// One config file of a sweep: its name (file stem, for the summary) and its text.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Source {
    pub name: String,
    /// The file it was read from (named in errors).
    pub path: String,
    pub text: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub configs: Vec<Source>,
    pub sets: Vec<String>,
    /// Environment steps per run between checkpoints.
    pub checkpoint_every: u64,
}

impl Manifest {
    pub fn save(&self, dir: &Path) -> Result<()> {
        let text = toml::to_string(self).context("serialising the sweep manifest")?;
        let path = dir.join(MANIFEST);
        let tmp = dir.join(format!("{MANIFEST}.tmp"));
        std::fs::write(&tmp, text).with_context(|| format!("cannot write {}", tmp.display()))?;
        std::fs::rename(&tmp, &path).with_context(|| format!("cannot write {}", path.display()))
    }

    pub fn load(dir: &Path) -> Result<Self> {
        let path = dir.join(MANIFEST);
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("{} is not a sweep directory (no {MANIFEST}; was it made by `qpa sweep`?)", dir.display()))?;
        toml::from_str(&text).with_context(|| format!("{} is damaged", path.display()))
    }
}

/// Read config files as sources.
pub fn read_sources(paths: &[PathBuf]) -> Result<Vec<Source>> {
    paths
        .iter()
        .map(|c| {
            let text = std::fs::read_to_string(c).with_context(|| format!("cannot read config {}", c.display()))?;
            let name = c.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
            Ok(Source { name, path: c.display().to_string(), text })
        })
        .collect()
}

/// Every run of every source, labelled with its source's name. Everything is parsed and checked before
/// anything is written.
pub fn plans(sources: &[Source], sets: &[String]) -> Result<Vec<(String, RunPlan)>> {
    let mut labelled = Vec::new();
    for s in sources {
        let cfg = config::parse(&s.text, sets).with_context(|| format!("invalid config {}", s.path))?;
        let plans = cfg.expand().with_context(|| format!("invalid config {}", s.path))?;
        labelled.extend(plans.into_iter().map(|p| (s.name.clone(), p)));
    }
    Ok(labelled)
}

/// The checkpoint file of a group: named by its first run and its size.
pub fn checkpoint_path(dir: &Path, group: &[RunPlan]) -> PathBuf {
    dir.join(".checkpoints").join(format!("{}+{}.ckpt", group[0].dir_name(), group.len()))
}
