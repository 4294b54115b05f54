//! The seed paper's Table beside ours: `qpa report --paper results/seed_table.csv` reads a CSV of
//! `task,feedback,method,mean,std` rows (our task names, the table's method labels; `#` lines are comments)
//! and lists, for every cell both have, our mean ± std next to the paper's and their difference.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result, bail};

use super::CellStats;

/// One cell of the paper's table.
#[derive(Debug, Clone, PartialEq)]
pub struct PaperCell {
    pub task: String,
    pub feedback: u64,
    pub method: String,
    pub mean: f64,
    pub std: f64,
}

const HEADER: &str = "task,feedback,method,mean,std";

/// The cells of `path`; a malformed line is named by file and line.
pub fn read(path: &Path) -> Result<Vec<PaperCell>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with('#'));
    match lines.next() {
        Some((_, h)) if h.trim() == HEADER => {}
        Some((n, h)) => bail!("{}:{}: the header must be `{HEADER}`, not `{h}`", path.display(), n + 1),
        None => bail!("{}: no header `{HEADER}`", path.display()),
    }
    let mut cells = Vec::new();
    for (n, line) in lines {
        let at = || format!("{}:{}", path.display(), n + 1);
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        if f.len() != 5 {
            bail!("{}: {} fields where `{HEADER}` has 5: `{line}`", at(), f.len());
        }
        let num = |i: usize, name: &str| f[i].parse::<f64>().with_context(|| format!("{}: {name} `{}` is not a number", at(), f[i]));
        let feedback = f[1].parse::<u64>().with_context(|| format!("{}: feedback `{}` is not a whole number", at(), f[1]))?;
        cells.push(PaperCell { task: f[0].into(), feedback, method: f[2].into(), mean: num(3, "mean")?, std: num(4, "std")? });
    }
    Ok(cells)
}

/// Our cells `(task, feedback, label, stats)` beside the paper's where both have the cell; ours without a
/// paper value and the paper's without ours are left out (the counts say how many).
pub fn comparison_markdown(ours: &[(String, u64, String, CellStats)], paper: &[PaperCell], source: &Path) -> String {
    let mut md = String::new();
    let _ = writeln!(md, "Beside the seed paper's Table ({}): ours is mean ± std as in the table above.\n", source.display());
    let _ = writeln!(md, "| Task - total feedback | method | ours | seeds | step reached | paper | ours − paper | ours / paper |");
    let _ = writeln!(md, "| --- | --- | --- | --- | --- | --- | --- | --- |");
    let mut matched = 0;
    for (task, feedback, label, s) in ours {
        // "PEBBLE (disagreement)" is the paper's "PEBBLE" where the paper has no row of that variant
        let base = label.split(" (").next().unwrap_or(label);
        let cell = |m: &str| paper.iter().find(|p| p.task == *task && p.feedback == *feedback && p.method == m);
        let Some(p) = cell(label).or_else(|| cell(base)) else { continue };
        matched += 1;
        let ratio = if p.mean != 0.0 { format!("{:.2}", s.mean / p.mean) } else { "–".into() };
        let _ = writeln!(
            md,
            "| {task}-{feedback} | {label} | {:.2} ± {:.2} | {} | {} | {:.2} ± {:.2} | {:+.2} | {ratio} |",
            s.mean,
            s.std,
            s.seeds,
            super::steps_text(s.steps),
            p.mean,
            p.std,
            s.mean - p.mean
        );
    }
    let _ = writeln!(md, "\n{matched} of our {} cells have a paper value; the paper file has {} cells.", ours.len(), paper.len());
    md
}
