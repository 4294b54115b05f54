//! What every run of a group records, for either training loop: its summary (evaluations, non-finite
//! resets, why it stopped), its `train.csv` and `eval.csv` rows, and the counts of both a checkpoint
//! keeps. A run whose numbers go non-finite stops here, alone: runs share no arithmetic, so the others of
//! its batch go on. Nothing here decides when anything happens; the loops do.

use std::path::PathBuf;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use qpa_core::query::Budget;
use qpa_env::EnvSpec;

use crate::csvlog::{CsvLog, EVAL_COLUMNS, TRAIN_COLUMNS, columns};
use crate::eval::Evaluation;
use crate::progress::Timing;

/// One finished evaluation of one run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalResult {
    pub step: u64,
    /// Mean ground-truth return over the evaluation episodes.
    pub true_return: f64,
    /// Mean over episodes of each info value at the episode's last step (`final_<name>`).
    pub final_info: Vec<f64>,
}

/// What a run leaves besides its files.
#[derive(Debug, Clone)]
pub struct RunSummary {
    pub dir: PathBuf,
    pub seed: u64,
    pub evals: Vec<EvalResult>,
    /// Per-run losses of every update, when asked for (tests compare runs alone and in a batch).
    pub loss_trace: Vec<[f32; 2]>,
    /// Environments reset because their state went non-finite (`env/nan_resets`): training environments
    /// and evaluation episodes (those also in `eval.csv`'s `diverged_episodes`).
    pub nan_resets: u64,
    /// Why the run stopped early (a non-finite loss or parameter), if it did; also in `error.txt`.
    pub error: Option<String>,
    /// Wall-clock seconds of the group's loop by phase (the same for every run of a group).
    pub timing: Timing,
    /// `timing` as it stood when the loop reached [`TrainOptions::mark_step`] (`total` then: the loop's
    /// seconds so far), where one was asked for and reached.
    pub timing_at_mark: Option<Timing>,
    /// y of every pair in the run's preference buffer at the end, in labelling order (empty for SAC).
    pub labels: Vec<f32>,
}

impl RunSummary {
    /// A run that has not trained yet.
    pub fn new(dir: PathBuf, seed: u64) -> Self {
        RunSummary {
            dir,
            seed,
            evals: vec![],
            loss_trace: vec![],
            nan_resets: 0,
            error: None,
            timing: Timing::default(),
            timing_at_mark: None,
            labels: vec![],
        }
    }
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

/// The logs of a group's runs, as the training loops write them.
pub(crate) struct RunLogs<'a> {
    pub train: &'a mut [CsvLog],
    pub eval: &'a mut [CsvLog],
    pub summaries: &'a mut [RunSummary],
}

impl RunLogs<'_> {
    /// One evaluation of every run still going: its `eval.csv` row (both logs flushed) and its summary.
    pub fn evaluation(&mut self, results: Vec<Evaluation>, steps: u64, episodes: &[u64], budgets: &[Budget], spec: &EnvSpec) -> Result<()> {
        for (r, e) in results.into_iter().enumerate() {
            if self.summaries[r].error.is_some() {
                continue;
            }
            let (ret, info) = (e.mean_return, e.mean_info);
            if e.diverged > 0 {
                let s = &mut self.summaries[r];
                s.nan_resets += e.diverged as u64;
                eprintln!(
                    "warning: run {} (seed {}): {} evaluation episode(s) at step {steps} diverged (non-finite physics); {}",
                    s.dir.display(),
                    s.seed,
                    e.diverged,
                    if e.diverged < e.episodes {
                        "left out of the means"
                    } else {
                        "every one did: the return is the mean of the returns up to the divergence, the final info is empty"
                    }
                );
            }
            let fb = budgets[r];
            let mut row = vec![
                Some(episodes[r] as f64),
                Some(steps as f64),
                Some(ret),
                Some(ret),
                Some(fb.total as f64),
                Some(fb.labeled as f64),
                Some(e.diverged as f64),
            ];
            // no episode reached its end: no final info (an empty cell, not a made-up value)
            row.extend(spec.eval_values(&info).into_iter().map(|v| v.is_finite().then_some(v)));
            self.eval[r].row(&row)?;
            self.eval[r].flush()?;
            self.train[r].flush()?;
            self.summaries[r].evals.push(EvalResult { step: steps, true_return: ret, final_info: info });
        }
        Ok(())
    }
}

/// Stop every run whose value in one of the named per-run `checks` is not finite, naming the first such.
pub(crate) fn stop_non_finite(checks: &[(&str, &[f32])], step: u64, summaries: &mut [RunSummary]) -> Result<()> {
    let bad = (0..summaries.len())
        .filter_map(|r| {
            let (name, v) = checks.iter().find(|(_, v)| v.get(r).is_some_and(|x| !x.is_finite()))?;
            Some((r, format!("non-finite {name} ({}) by step {step}", v[r])))
        })
        .collect();
    stop_runs(bad, summaries)
}

/// [`stop_run`] for each `(run, why)` whose run is still going.
pub(crate) fn stop_runs(which: Vec<(usize, String)>, summaries: &mut [RunSummary]) -> Result<()> {
    for (r, why) in which {
        if summaries[r].error.is_none() {
            stop_run(&mut summaries[r], why)?;
        }
    }
    Ok(())
}

/// Stop run `s` because of `why`: the reason goes to its summary, `error.txt` and stderr; it logs nothing
/// more, and its slot keeps computing, contained to itself.
pub(crate) fn stop_run(s: &mut RunSummary, why: String) -> Result<()> {
    let msg = format!("run {} (seed {}): {why}; run stopped", s.dir.display(), s.seed);
    std::fs::write(s.dir.join("error.txt"), format!("{msg}\n")).with_context(|| format!("cannot write {}/error.txt", s.dir.display()))?;
    eprintln!("error: {msg}");
    s.error = Some(msg);
    Ok(())
}

/// Set every non-finite value of `actions` (`per_run` values a run, run-major) to 0 and return the runs
/// that had one. A diverged run's actor gives NaN actions, and a physics engine given a NaN control
/// raises (dm_control's `PhysicsError`), which would end every run of the group.
pub(crate) fn zero_non_finite_actions(actions: &mut [f32], per_run: usize) -> Vec<usize> {
    let mut runs = Vec::new();
    for (r, chunk) in actions.chunks_mut(per_run).enumerate() {
        let mut bad = false;
        for x in chunk.iter_mut().filter(|x| !x.is_finite()) {
            *x = 0.0;
            bad = true;
        }
        if bad {
            runs.push(r);
        }
    }
    runs
}

/// [`zero_non_finite_actions`] in a training loop: a run with a non-finite action that is still going
/// stops (its actor diverged before its losses were read back, at its episode's end).
pub(crate) fn contain_non_finite_actions(actions: &mut [f32], per_run: usize, step: u64, summaries: &mut [RunSummary]) -> Result<()> {
    let bad = zero_non_finite_actions(actions, per_run);
    stop_runs(bad.into_iter().map(|r| (r, format!("non-finite action at step {step} (its networks diverged)"))).collect(), summaries)
}
