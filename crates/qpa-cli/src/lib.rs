//! The `qpa` command's library half: configs in, run directories out, through the loops of `qpa-train`;
//! sweeps and their processes, reports, the evaluation of saved agents and the benchmark. `main.rs` only parses flags and prints errors.

pub mod cli;
pub mod distribute;
pub mod eval;
pub mod memory;
#[cfg(feature = "python-bridge")]
pub mod py_policy;
pub mod report;
pub mod sweep;
pub mod video;

use std::path::{Path, PathBuf};

use anyhow::Result;
use qpa_core::config::RunPlan;
use qpa_learn::device::DeviceChoice;
use qpa_train::checkpoint::CheckpointSpec;
use qpa_train::{RunSummary, TrainOptions, create_run_dirs, group_plans, human, stderr_is_a_log, train_group};

/// Read, override, type, expand and check a config file. Nothing is written.
pub fn load_plans(path: &Path, sets: &[String]) -> Result<Vec<RunPlan>> {
    let sources = sweep::read_sources(&[path.to_path_buf()])?;
    Ok(sweep::plans(&sources, sets)?.into_iter().map(|(_, p)| p).collect())
}

/// `qpa train`: every run of every config, grouped into batches, under `out`. Prints one line per run and,
/// per configuration (config file and swept values), the mean over seeds of the last evaluation.
pub fn run_train(configs: &[PathBuf], sets: &[String], out: &Path, device: DeviceChoice, progress: bool) -> Result<Vec<RunSummary>> {
    let sources = sweep::read_sources(configs)?;
    let labelled = sweep::plans(&sources, sets)?;
    let device = qpa_train::device_setup::select(device)?;
    let all: Vec<RunPlan> = labelled.iter().map(|(_, p)| p.clone()).collect();
    human::check(&all)?;
    qpa_train::saved::check_init_from(&all)?;
    create_run_dirs(out, &all)?;
    train_groups(&labelled, out, &device, progress, None, None)
}

/// `qpa sweep`: `qpa train` that can be resumed. The sweep's inputs go to `out/sweep.toml`, every group
/// checkpoints itself every `checkpoint_every` steps under `out/.checkpoints/`, and a run that completes
/// gets a `finished` marker.
pub fn run_sweep(
    configs: &[PathBuf],
    sets: &[String],
    out: &Path,
    device: DeviceChoice,
    progress: bool,
    checkpoint_every: u64,
) -> Result<Vec<RunSummary>> {
    let device = qpa_train::device_setup::select(device)?;
    let labelled = prepare_sweep(configs, sets, out, checkpoint_every)?;
    train_groups(&labelled, out, &device, progress, Some(checkpoint_every), None)
}

/// The first half of `qpa sweep`: check every run, then write `out/sweep.toml` and the run directories.
/// Nothing trains; `qpa sweep --resume out [--group K]` (or a pool of them) does that afterwards.
pub fn prepare_sweep(configs: &[PathBuf], sets: &[String], out: &Path, checkpoint_every: u64) -> Result<Vec<(String, RunPlan)>> {
    let manifest = sweep::Manifest { configs: sweep::read_sources(configs)?, sets: sets.to_vec(), checkpoint_every };
    let labelled = sweep::plans(&manifest.configs, &manifest.sets)?;
    let all: Vec<RunPlan> = labelled.iter().map(|(_, p)| p.clone()).collect();
    if out.join(sweep::MANIFEST).exists() {
        anyhow::bail!("{} already holds a sweep: continue it with `qpa sweep --resume {}`", out.display(), out.display());
    }
    human::check(&all)?;
    qpa_train::saved::check_init_from(&all)?;
    create_run_dirs(out, &all)?;
    manifest.save(out)?;
    Ok(labelled)
}

/// `qpa sweep --resume DIR`: finish the sweep in `dir`. Finished runs are skipped; an unfinished group
/// goes on from its last checkpoint (or starts over when it made none), its logs cut back to that point.
/// With `group`, only that group (its index in `qpa sweep --list-groups DIR`) trains: groups of one sweep
/// may run at the same time in separate processes (a pool, a Ray cluster).
pub fn resume_sweep(dir: &Path, device: DeviceChoice, progress: bool, group: Option<usize>) -> Result<Vec<RunSummary>> {
    let manifest = sweep::Manifest::load(dir)?;
    let labelled = sweep::plans(&manifest.configs, &manifest.sets)?;
    if let Some(k) = group {
        let n = group_plans(labelled.iter().map(|(_, p)| p.clone()).collect()).len();
        if k >= n {
            anyhow::bail!("--group {k}: the sweep in {} has {n} groups (0 to {})", dir.display(), n - 1);
        }
    }
    let device = qpa_train::device_setup::select(device)?;
    train_groups(&labelled, dir, &device, progress, Some(manifest.checkpoint_every), group)
}

/// Train the groups of `labelled` (run dirs exist under `out`). With `checkpoints` (a sweep), groups
/// checkpoint, resume and mark finished runs.
fn train_groups(
    labelled: &[(String, RunPlan)],
    out: &Path,
    device: &burn::tensor::Device,
    progress: bool,
    checkpoints: Option<u64>,
    only: Option<usize>,
) -> Result<Vec<RunSummary>> {
    let all: Vec<RunPlan> = labelled.iter().map(|(_, p)| p.clone()).collect();
    let groups = group_plans(all);
    let mut summaries = Vec::new();
    for (g, group) in groups.iter().enumerate() {
        if only.is_some_and(|k| k != g) {
            continue;
        }
        let dirs: Vec<PathBuf> = group.iter().map(|p| out.join(p.dir_name())).collect();
        // A sweep's group is trained by one process at a time (held until this iteration ends).
        let _lock = match checkpoints {
            Some(_) => Some(distribute::lock_group(out, group)?),
            None => None,
        };
        if checkpoints.is_some() && dirs.iter().all(|d| d.join(sweep::FINISHED).exists()) {
            let _ = std::fs::remove_file(distribute::lock_path(out, group));
            eprintln!("group {}/{}: finished before, skipped", g + 1, groups.len());
            continue;
        }
        eprintln!(
            "group {}/{}: {} runs batched ({} {})",
            g + 1,
            groups.len(),
            group.len(),
            group[0].config.run.task,
            group[0].config.run.method.name()
        );
        let checkpoint = match checkpoints {
            Some(every) => {
                let path = sweep::checkpoint_path(out, group);
                std::fs::create_dir_all(path.parent().expect("checkpoints live in a folder"))?;
                Some(CheckpointSpec { path, every })
            }
            None => None,
        };
        // a log file shows no progress bar: it gets a line of the loop's timing every evaluation instead
        let report_every = (progress && stderr_is_a_log()).then_some(group[0].config.run.eval_every);
        let opts = TrainOptions {
            progress,
            checkpoint: checkpoint.clone(),
            resume: checkpoints.is_some(),
            report_every,
            overlap_env: qpa_train::overlap_env_requested(),
            ..Default::default()
        };
        let s = match train_group(group, &dirs, device, &opts) {
            Ok(s) => s,
            Err(e) if e.stopped().is_some() => return Err(e.into()),
            Err(e) => {
                // The group ends here (an environment worker failed, a file could not be written): what its
                // runs logged so far stays, and each run directory says why it stopped.
                for d in &dirs {
                    let _ = std::fs::write(d.join("error.txt"), format!("{e:#}\n"));
                }
                return Err(e.into());
            }
        };
        if let Some(c) = &checkpoint {
            for d in &dirs {
                std::fs::write(d.join(sweep::FINISHED), "")?;
            }
            let _ = std::fs::remove_file(&c.path);
            let _ = std::fs::remove_file(distribute::lock_path(out, group));
        }
        if let Some(first) = s.first() {
            eprintln!("group {}/{} timing: {}", g + 1, groups.len(), first.timing.line());
        }
        for r in &s {
            if let Some(e) = r.evals.last() {
                let nan = if r.nan_resets > 0 { format!("  env/nan_resets {}", r.nan_resets) } else { String::new() };
                println!("{}  step {}  eval return {:.2}  {}{nan}", r.dir.display(), e.step, e.true_return, final_info(group, e));
            }
        }
        summaries.extend(s.into_iter().zip(group.iter().cloned()));
    }
    print_means(labelled, &summaries);
    let failed: Vec<&str> = summaries.iter().filter_map(|(s, _)| s.error.as_deref()).collect();
    if !failed.is_empty() {
        anyhow::bail!("{} of {} runs stopped early: {}", failed.len(), summaries.len(), failed.join("; "));
    }
    Ok(summaries.into_iter().map(|(s, _)| s).collect())
}

fn final_info(group: &[RunPlan], e: &qpa_train::EvalResult) -> String {
    let spec_names = match group[0].config.run.task.as_str() {
        "nav2d" => vec![("final_distance", 1.0)],
        t if t.starts_with("metaworld_") => vec![("success_rate", 100.0)],
        _ => vec![],
    };
    spec_names.iter().zip(&e.final_info).map(|((n, scale), v)| format!("{n} {:.3}", v * scale)).collect::<Vec<_>>().join(" ")
}

/// Mean ± sample std (n − 1, as `qpa report`) over seeds of the last evaluation's return, per (config,
/// method, swept values).
fn print_means(labelled: &[(String, RunPlan)], done: &[(RunSummary, RunPlan)]) {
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
        let sd = if v.len() > 1 { (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt() } else { 0.0 };
        println!("  {label:<60} {mean:>9.2} ± {sd:.2}  ({} seeds)", v.len());
    }
}
