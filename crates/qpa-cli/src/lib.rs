//! The `qpa` command's library half: configs in, run directories and CSV logs out. `main.rs` only parses
//! flags and prints errors.

pub mod bench;
pub mod cli;
pub mod csvlog;
pub mod mrn;
pub mod pref;
pub mod train;
pub mod train_ppo;

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use burn::tensor::Device;
use qpa_core::config::{self, Method, RunPlan};
use qpa_learn::device::DeviceChoice;

/// Read, override, type, expand and check a config file. Nothing is written.
pub fn load_plans(path: &Path, sets: &[String]) -> Result<Vec<RunPlan>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read config {}", path.display()))?;
    let cfg = config::parse(&text, sets).with_context(|| format!("invalid config {}", path.display()))?;
    Ok(cfg.expand().with_context(|| format!("invalid config {}", path.display()))?)
}

/// `qpa train`: every run of every config, grouped into batches, under `out`. Prints one line per run and,
/// per configuration (config file and swept values), the mean over seeds of the last evaluation.
pub fn run_train(configs: &[PathBuf], sets: &[String], out: &Path, device: DeviceChoice, progress: bool) -> Result<Vec<train::RunSummary>> {
    // Everything is parsed and checked before anything is written.
    let mut labelled: Vec<(String, RunPlan)> = Vec::new();
    for c in configs {
        let name = c.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        labelled.extend(load_plans(c, sets)?.into_iter().map(|p| (name.clone(), p)));
    }
    let device = qpa_learn::device::select(device, false)?;
    let all: Vec<RunPlan> = labelled.iter().map(|(_, p)| p.clone()).collect();
    let dirs = train::create_run_dirs(out, &all)?;
    let mut by_name: std::collections::HashMap<String, PathBuf> = all.iter().zip(dirs).map(|(p, d)| (p.dir_name(), d)).collect();
    let groups = train::group_plans(all);
    let mut summaries = Vec::new();
    for (g, group) in groups.iter().enumerate() {
        let dirs: Vec<PathBuf> = group.iter().map(|p| by_name.remove(&p.dir_name()).expect("dir made above")).collect();
        eprintln!(
            "group {}/{}: {} runs batched ({} {})",
            g + 1,
            groups.len(),
            group.len(),
            group[0].config.run.task,
            group[0].config.run.method.name()
        );
        let opts = train::TrainOptions { progress, trace_losses: false, poison: None };
        let s = train_group(group, &dirs, &device, &opts)?;
        for r in &s {
            if let Some(e) = r.evals.last() {
                let nan = if r.nan_resets > 0 { format!("  env/nan_resets {}", r.nan_resets) } else { String::new() };
                println!("{}  step {}  eval return {:.2}  {}{nan}", r.dir.display(), e.step, e.true_return, final_info(group, e));
            }
        }
        summaries.extend(s.into_iter().zip(group.iter().cloned()));
    }
    print_means(&labelled, &summaries);
    let failed: Vec<&str> = summaries.iter().filter_map(|(s, _)| s.error.as_deref()).collect();
    if !failed.is_empty() {
        anyhow::bail!("{} of {} runs stopped early: {}", failed.len(), summaries.len(), failed.join("; "));
    }
    Ok(summaries.into_iter().map(|(s, _)| s).collect())
}

/// Train one group with its method's loop: PrefPPO's on-policy loop, or the SAC loop for the others.
pub fn train_group(plans: &[RunPlan], dirs: &[PathBuf], device: &Device, opts: &train::TrainOptions) -> Result<Vec<train::RunSummary>> {
    match plans[0].config.run.method {
        Method::Prefppo => train_ppo::train_group(plans, dirs, device, opts),
        _ => train::train_group(plans, dirs, device, opts),
    }
}

fn final_info(group: &[RunPlan], e: &train::EvalResult) -> String {
    let spec_names = match group[0].config.run.task.as_str() {
        "nav2d" => vec!["final_distance"],
        _ => vec![],
    };
    spec_names.iter().zip(&e.final_info).map(|(n, v)| format!("{n} {v:.3}")).collect::<Vec<_>>().join(" ")
}

/// Mean ± std over seeds of the last evaluation's return, per (config, method, swept values).
fn print_means(labelled: &[(String, RunPlan)], done: &[(train::RunSummary, RunPlan)]) {
    let mut rows: Vec<(String, Vec<f64>)> = Vec::new();
    for (name, plan) in labelled {
        let label = std::iter::once(format!("{name} ({})", plan.config.run.method.name()))
            .chain(plan.swept.iter().map(|(k, v)| format!("{k}={v}")))
            .collect::<Vec<_>>()
            .join(" ");
        let Some((s, _)) = done.iter().find(|(_, p)| p.dir_name() == plan.dir_name()) else { continue };
        if s.error.is_some() {
            continue; // stopped early: reported on its own
        }
        let Some(e) = s.evals.last() else { continue };
        match rows.iter_mut().find(|(l, _)| *l == label) {
            Some((_, v)) => v.push(e.true_return),
            None => rows.push((label, vec![e.true_return])),
        }
    }
    println!("\nmean final eval return over seeds:");
    for (label, v) in rows {
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
        println!("  {label:<60} {mean:>9.2} ± {sd:.2}  ({} seeds)", v.len());
    }
}
