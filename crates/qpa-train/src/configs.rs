//! Training configs read from their files into run plans: what `qpa train`, `qpa sweep` and the benchmark's
//! iteration row start from (a sweep keeps the texts in its manifest, so that a resume expands the same runs).

use std::path::PathBuf;

use crate::error::{Context, Result};
use serde::{Deserialize, Serialize};

use qpa_core::config::{self, RunPlan};

/// One config file of a sweep: its name (file stem, for the summary) and its text.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Source {
    pub name: String,
    /// The file it was read from (named in errors).
    pub path: String,
    pub text: String,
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
