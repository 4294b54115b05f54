//! CSV logs with B-Pref's column names. A row is a list of optional numbers; a missing value (a loss before
//! the first update) is written as an empty field, which pandas reads as NaN rather than a fake 0.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use crate::error::{Context, Result};

/// Columns of `train.csv`, one row per finished training episode (B-Pref's `train` format for SAC).
pub const TRAIN_COLUMNS: &[&str] = &[
    "episode",
    "step",
    "duration",
    "episode_reward",
    "true_episode_reward",
    "total_feedback",
    "labeled_feedback",
    "noisy_feedback",
    "batch_reward",
    "critic_loss",
    "actor_loss",
    "alpha_loss",
    "alpha_value",
    "actor_entropy",
];

/// Leading columns of `eval.csv` (B-Pref's, then how many of the evaluation's episodes diverged: left out
/// of its means); the task's `final_<info>` columns follow.
pub const EVAL_COLUMNS: &[&str] =
    &["episode", "step", "episode_reward", "true_episode_reward", "total_feedback", "labeled_feedback", "diverged_episodes"];

pub struct CsvLog {
    out: BufWriter<File>,
    columns: Vec<String>,
}

impl CsvLog {
    pub fn create(path: &Path, columns: Vec<String>) -> Result<Self> {
        let file = File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
        let mut out = BufWriter::new(file);
        writeln!(out, "{}", columns.join(","))?;
        Ok(CsvLog { out, columns })
    }

    pub fn row(&mut self, values: &[Option<f64>]) -> Result<()> {
        assert_eq!(values.len(), self.columns.len(), "row width must match the header");
        let fields: Vec<String> = values
            .iter()
            .map(|v| match v {
                None => String::new(),
                Some(x) if x.fract() == 0.0 && x.abs() < 1e15 => format!("{}", *x as i64),
                Some(x) => format!("{x}"),
            })
            .collect();
        writeln!(self.out, "{}", fields.join(","))?;
        Ok(())
    }

    pub fn flush(&mut self) -> Result<()> {
        self.out.flush()?;
        Ok(())
    }

    /// Flush and return the file's length: where a resumed run continues writing.
    pub fn offset(&mut self) -> Result<u64> {
        self.out.flush()?;
        Ok(self.out.get_ref().metadata()?.len())
    }

    /// Reopen a log written by [`CsvLog::create`], dropping everything after byte `offset` (rows written
    /// after the checkpoint that a resumed run writes again), and continue appending.
    pub fn resume(path: &Path, columns: Vec<String>, offset: u64) -> Result<Self> {
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(path)
            .with_context(|| format!("cannot reopen {} to resume", path.display()))?;
        let len = file.metadata()?.len();
        if len < offset {
            crate::bail!("{} has {len} bytes, fewer than the {offset} its checkpoint recorded: it was changed since", path.display());
        }
        let mut head = String::new();
        std::io::BufRead::read_line(&mut std::io::BufReader::new(&file), &mut head)?;
        if head.trim_end() != columns.join(",") {
            crate::bail!("{}: header `{}` is not the one this run writes", path.display(), head.trim_end());
        }
        file.set_len(offset)?;
        let mut file = file;
        std::io::Seek::seek(&mut file, std::io::SeekFrom::End(0))?;
        Ok(CsvLog { out: BufWriter::new(file), columns })
    }
}

pub fn columns(names: &[&str]) -> Vec<String> {
    names.iter().map(|s| s.to_string()).collect()
}
