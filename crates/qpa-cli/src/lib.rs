//! The `qpa` command's library half: configs in, run directories and CSV logs out. `main.rs` only parses
//! flags and prints errors.

pub mod csvlog;
pub mod train;

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use qpa_core::config::{self, RunPlan};
use qpa_learn::device::DeviceChoice;

/// Read, override, type, expand and check a config file. Nothing is written.
pub fn load_plans(path: &Path, sets: &[String]) -> Result<Vec<RunPlan>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read config {}", path.display()))?;
    let cfg = config::parse(&text, sets).with_context(|| format!("invalid config {}", path.display()))?;
    Ok(cfg.expand().with_context(|| format!("invalid config {}", path.display()))?)
}

/// `qpa train`: every run of the config, grouped into batches, under `out`. Prints one summary line per run.
pub fn run_train(config: &Path, sets: &[String], out: &Path, device: DeviceChoice, progress: bool) -> Result<Vec<train::RunSummary>> {
    let plans = load_plans(config, sets)?;
    let device = qpa_learn::device::select(device, false)?;
    let groups = train::group_plans(plans);
    // Every directory is checked before any is created, across all groups.
    let all: Vec<RunPlan> = groups.iter().flatten().cloned().collect();
    let dirs = train::create_run_dirs(out, &all)?;
    let mut by_name: std::collections::HashMap<String, PathBuf> =
        all.iter().zip(dirs).map(|(p, d)| (p.dir_name(), d)).collect();
    let mut summaries = Vec::new();
    for (g, group) in groups.iter().enumerate() {
        let dirs: Vec<PathBuf> = group.iter().map(|p| by_name.remove(&p.dir_name()).expect("dir made above")).collect();
        eprintln!("group {}/{}: {} runs batched ({})", g + 1, groups.len(), group.len(), group[0].config.run.task);
        let opts = train::TrainOptions { progress, trace_losses: false };
        let s = train::train_group(group, &dirs, &device, &opts)?;
        for r in &s {
            if let Some(e) = r.evals.last() {
                let info: Vec<String> = group[0]
                    .config
                    .run
                    .task
                    .eq("nav2d")
                    .then(|| format!("final_distance {:.3}", e.final_info[0]))
                    .into_iter()
                    .collect();
                println!("{}  step {}  eval return {:.2}  {}", r.dir.display(), e.step, e.true_return, info.join(" "));
            }
        }
        summaries.extend(s);
    }
    Ok(summaries)
}
