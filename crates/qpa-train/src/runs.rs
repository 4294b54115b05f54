//! What every run of a group records, for either training loop: its evaluations, non-finite resets and why
//! it stopped ([`RunRecords`], which a checkpoint keeps with the byte lengths of the logs), and its
//! `train.csv` and `eval.csv` rows ([`RunLogs`]). A run whose numbers go non-finite stops here, alone: runs
//! share no arithmetic, so the others of its batch go on. Nothing here decides when anything happens; the
//! loops do.

use std::path::PathBuf;

use crate::error::{Context, Result};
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
    /// `timing` as it stood when the loop reached [`crate::TrainOptions::mark_step`] (`total` then: the loop's
    /// seconds so far), where one was asked for and reached.
    pub timing_at_mark: Option<Timing>,
    /// y of every pair in the run's preference buffer at the end, in labelling order (empty for SAC).
    pub labels: Vec<f32>,
}

/// What every run of a group has logged and counted, for either training loop: non-finite resets, why it
/// stopped (if it did), its evaluations, and (as of the last checkpoint) the byte length of its `train.csv`
/// and `eval.csv`. Part of each loop's state: the loop updates it in place.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunRecords {
    pub nan_resets: Vec<u64>,
    pub errors: Vec<Option<String>>,
    pub evals: Vec<Vec<EvalResult>>,
    pub train_csv: Vec<u64>,
    pub eval_csv: Vec<u64>,
}

impl RunRecords {
    /// The records of `runs` runs that have not trained yet.
    pub fn new(runs: usize) -> Self {
        RunRecords {
            nan_resets: vec![0; runs],
            errors: vec![None; runs],
            evals: vec![vec![]; runs],
            train_csv: vec![0; runs],
            eval_csv: vec![0; runs],
        }
    }

    /// Whether run `r` stopped early.
    pub fn stopped(&self, r: usize) -> bool {
        self.errors[r].is_some()
    }
}

/// A group's runs as the loops log them: each run's directory and seed, its `train.csv` and `eval.csv`
/// (the task's `final_<info>` columns after the common ones of `eval.csv`).
pub struct RunLogs {
    dirs: Vec<PathBuf>,
    seeds: Vec<u64>,
    train: Vec<CsvLog>,
    eval: Vec<CsvLog>,
}

impl RunLogs {
    /// The logs of runs in `dirs`: created, or for a resumed group reopened and cut back to the lengths its
    /// checkpoint recorded.
    pub fn open(dirs: &[PathBuf], seeds: &[u64], info_cols: &[String], resumed: Option<&RunRecords>) -> Result<Self> {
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
        Ok(RunLogs { dirs: dirs.to_vec(), seeds: seeds.to_vec(), train, eval })
    }

    /// Run `r`'s `train.csv` row of an episode that ended ([`TRAIN_COLUMNS`]).
    pub fn train_row(&mut self, r: usize, row: &[Option<f64>]) -> Result<()> {
        self.train[r].row(row)
    }

    /// One evaluation of every run still going: its `eval.csv` row (both logs flushed) and its records.
    pub fn evaluation(
        &mut self,
        records: &mut RunRecords,
        results: Vec<Evaluation>,
        steps: u64,
        episodes: &[u64],
        budgets: &[Budget],
        spec: &EnvSpec,
    ) -> Result<()> {
        for (r, e) in results.into_iter().enumerate() {
            if records.stopped(r) {
                continue;
            }
            let (ret, info) = (e.mean_return, e.mean_info);
            if e.diverged > 0 {
                records.nan_resets[r] += e.diverged as u64;
                eprintln!(
                    "warning: run {} (seed {}): {} evaluation episode(s) at step {steps} diverged (non-finite physics); {}",
                    self.dirs[r].display(),
                    self.seeds[r],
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
            records.evals[r].push(EvalResult { step: steps, true_return: ret, final_info: info });
        }
        Ok(())
    }

    /// Flush every log and put its length in `records` (a checkpoint is being made).
    pub fn record_lengths(&mut self, records: &mut RunRecords) -> Result<()> {
        records.train_csv = self.train.iter_mut().map(|l| l.offset()).collect::<Result<_>>()?;
        records.eval_csv = self.eval.iter_mut().map(|l| l.offset()).collect::<Result<_>>()?;
        Ok(())
    }

    /// Flush every log (the loop ends, finished or stopped).
    pub fn flush(&mut self) -> Result<()> {
        for log in self.train.iter_mut().chain(self.eval.iter_mut()) {
            log.flush()?;
        }
        Ok(())
    }

    /// Stop every run whose value in one of the named per-run `checks` is not finite, naming the first such.
    pub fn stop_non_finite(&self, records: &mut RunRecords, checks: &[(&str, &[f32])], step: u64) -> Result<()> {
        let bad = (0..self.dirs.len())
            .filter_map(|r| {
                let (name, v) = checks.iter().find(|(_, v)| v.get(r).is_some_and(|x| !x.is_finite()))?;
                Some((r, format!("non-finite {name} ({}) by step {step}", v[r])))
            })
            .collect();
        self.stop_runs(records, bad)
    }

    /// Stop each run of `which` that is still going because of its `why`: the reason goes to its records,
    /// `error.txt` and stderr; it logs nothing more, and its slot keeps computing, contained to itself.
    pub fn stop_runs(&self, records: &mut RunRecords, which: Vec<(usize, String)>) -> Result<()> {
        for (r, why) in which {
            if records.stopped(r) {
                continue;
            }
            let dir = &self.dirs[r];
            let msg = format!("run {} (seed {}): {why}; run stopped", dir.display(), self.seeds[r]);
            std::fs::write(dir.join("error.txt"), format!("{msg}\n"))
                .with_context(|| format!("cannot write {}/error.txt", dir.display()))?;
            eprintln!("error: {msg}");
            records.errors[r] = Some(msg);
        }
        Ok(())
    }

    /// [`zero_non_finite_actions`] in a training loop: a run with a non-finite action that is still going
    /// stops (its actor diverged before its losses were read back, at its episode's end).
    pub fn contain_non_finite_actions(&self, records: &mut RunRecords, actions: &mut [f32], per_run: usize, step: u64) -> Result<()> {
        let bad = zero_non_finite_actions(actions, per_run);
        self.stop_runs(records, bad.into_iter().map(|r| (r, format!("non-finite action at step {step} (its networks diverged)"))).collect())
    }

    /// What the runs leave besides their files, from their records and the group's timing.
    pub fn summaries(&self, records: &RunRecords, timing: &Timing, timing_at_mark: Option<&Timing>) -> Vec<RunSummary> {
        (0..self.dirs.len())
            .map(|r| RunSummary {
                dir: self.dirs[r].clone(),
                seed: self.seeds[r],
                evals: records.evals[r].clone(),
                loss_trace: vec![],
                nan_resets: records.nan_resets[r],
                error: records.errors[r].clone(),
                timing: timing.clone(),
                timing_at_mark: timing_at_mark.cloned(),
                labels: vec![],
            })
            .collect()
    }
}

/// Set every non-finite value of `actions` (`per_run` values a run, run-major) to 0 and return the runs
/// that had one. A diverged run's actor gives NaN actions, and a physics engine given a NaN control
/// raises (dm_control's `PhysicsError`), which would end every run of the group.
pub fn zero_non_finite_actions(actions: &mut [f32], per_run: usize) -> Vec<usize> {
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
