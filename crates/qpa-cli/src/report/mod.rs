//! `qpa report`: read finished (or still running) run directories, group them by their resolved config
//! less the seed, and write the paper's figures and table: learning curves with a 95% band over seeds and
//! a dashed line at the last feedback step, the query log-likelihood curves (seed Appendix, "verify"), and
//! mean ± std of the evaluation return over the final evaluations and all seeds (seed Table "summary").
//! It reads only `config.toml`, `eval.csv`, `sessions.csv` and `error.txt`; it trains nothing.

mod csv;
pub mod paper;
mod plot;
pub mod stats;

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

pub use csv::{CsvTable, read_csv};
/// Width and height of every figure, in pixels.
pub use plot::SIZE as FIGURE_SIZE;

/// One run directory as read from disk.
#[derive(Debug, Clone)]
pub struct Run {
    pub dir: PathBuf,
    pub task: String,
    /// `run.method` (`sac`, `pebble`, `surf`, `qpa`).
    pub method: String,
    /// `query.method` (`uniform`, `disagreement`, `policy_aligned`, …).
    pub query: String,
    /// Feedback budget: `query.max_feedback`, 0 for SAC.
    pub budget: u64,
    pub total_steps: u64,
    /// The resolved config without `run.seeds`, flattened to `table.key` → TOML value text.
    pub settings: BTreeMap<String, String>,
    /// `(step, evaluation return)` per row of `eval.csv`, in file order.
    pub evals: Vec<(f64, f64)>,
    /// `(step, total_feedback, mean query log-likelihood)` per row of `sessions.csv`.
    pub sessions: Vec<(f64, f64, Option<f64>)>,
    /// First line of `error.txt`: the run stopped early.
    pub stopped: Option<String>,
}

impl Run {
    /// Step of the session that spent the budget; `None` while budget is left (or for SAC).
    pub fn last_feedback_step(&self) -> Option<f64> {
        let &(step, total, _) = self.sessions.last()?;
        (self.budget > 0 && total >= self.budget as f64).then_some(step)
    }

    /// Step of the last evaluation (0 before the first).
    pub fn step_reached(&self) -> f64 {
        self.evals.last().map_or(0.0, |e| e.0)
    }

    pub fn finished(&self) -> bool {
        self.stopped.is_none() && self.step_reached() >= self.total_steps as f64
    }

    /// The run as it was at `step`: its evaluations and sessions after it dropped.
    pub fn truncate(&mut self, step: f64) {
        self.evals.retain(|e| e.0 <= step);
        self.sessions.retain(|s| s.0 <= step);
    }
}

/// Runs whose settings agree: one curve, one table cell.
#[derive(Debug, Clone)]
pub struct Group {
    /// "QPA", "PEBBLE (uniform)", … plus `key=value` for what tells it apart from a same-named group.
    pub label: String,
    pub runs: Vec<Run>,
}

impl Group {
    fn first(&self) -> &Run {
        &self.runs[0]
    }
}

/// What one table cell summarises.
#[derive(Debug, Clone, PartialEq)]
pub struct CellStats {
    pub mean: f64,
    /// Sample std (n − 1) of the pooled final evaluations of all seeds.
    pub std: f64,
    /// Runs with at least one evaluation (the ones the numbers pool).
    pub seeds: usize,
    /// Runs of the group without any evaluation yet.
    pub empty: usize,
    /// Fewest and most evaluations a run contributed (`last` unless a run has fewer).
    pub evals: (usize, usize),
    /// Fewest and most steps a run reached.
    pub steps: (f64, f64),
    /// The earliest and the latest step of the evaluations pooled.
    pub pooled_steps: (f64, f64),
    pub unfinished: usize,
    pub stopped: usize,
}

/// Mean and sample std over the last `last` evaluations of every run of `g`, pooled.
pub fn cell_stats(g: &Group, last: usize) -> Option<CellStats> {
    let mut pooled = Vec::new();
    let (mut emin, mut emax, mut smin, mut smax) = (usize::MAX, 0, f64::INFINITY, 0.0f64);
    let (mut pfirst, mut plast) = (f64::INFINITY, 0.0f64);
    for r in g.runs.iter().filter(|r| !r.evals.is_empty()) {
        let rets: Vec<f64> = r.evals.iter().map(|e| e.1).collect();
        let tail = stats::last_k(&rets, last);
        pooled.extend_from_slice(tail);
        pfirst = pfirst.min(r.evals[r.evals.len() - tail.len()].0);
        plast = plast.max(r.evals[r.evals.len() - 1].0);
        emin = emin.min(tail.len());
        emax = emax.max(tail.len());
        smin = smin.min(r.step_reached());
        smax = smax.max(r.step_reached());
    }
    if pooled.is_empty() {
        return None;
    }
    Some(CellStats {
        mean: stats::mean(&pooled),
        std: stats::sample_std(&pooled),
        seeds: g.runs.iter().filter(|r| !r.evals.is_empty()).count(),
        empty: g.runs.iter().filter(|r| r.evals.is_empty()).count(),
        evals: (emin, emax),
        steps: (smin, smax),
        pooled_steps: (pfirst, plast),
        unfinished: g.runs.iter().filter(|r| r.stopped.is_none() && !r.finished()).count(),
        stopped: g.runs.iter().filter(|r| r.stopped.is_some()).count(),
    })
}

/// Every run directory (one holding `config.toml`) at or below each path, sorted, without repeats.
pub fn find_run_dirs(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    fn walk(p: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
        if p.join("config.toml").is_file() {
            out.push(p.to_path_buf());
            return Ok(());
        }
        let entries = std::fs::read_dir(p).with_context(|| format!("cannot read directory {}", p.display()))?;
        let mut subs: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_dir()).collect();
        subs.sort();
        for s in subs {
            walk(&s, out)?;
        }
        Ok(())
    }
    let mut out = Vec::new();
    for p in paths {
        if !p.is_dir() {
            bail!("{} is not a directory", p.display());
        }
        walk(p, &mut out)?;
    }
    out.sort();
    out.dedup();
    if out.is_empty() {
        bail!(
            "no run directory (one with a config.toml) under {}",
            paths.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
        );
    }
    Ok(out)
}

fn flatten(prefix: &str, v: &toml::Value, out: &mut BTreeMap<String, String>) {
    match v {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                flatten(&key, v, out);
            }
        }
        other => {
            out.insert(prefix.to_string(), other.to_string());
        }
    }
}

/// Read one run directory: its config, evaluations, sessions and stop reason.
pub fn load_run(dir: &Path) -> Result<Run> {
    let cfg_path = dir.join("config.toml");
    let text = std::fs::read_to_string(&cfg_path).with_context(|| format!("cannot read {}", cfg_path.display()))?;
    let cfg: toml::Value = toml::from_str(&text).with_context(|| format!("{}: not TOML", cfg_path.display()))?;
    let get = |path: &str| -> Result<&toml::Value> {
        path.split('.').try_fold(&cfg, |v, k| v.get(k)).with_context(|| format!("{}: no key `{path}`", cfg_path.display()))
    };
    let text_of = |path: &str| -> Result<String> {
        get(path)?.as_str().map(str::to_string).with_context(|| format!("{}: `{path}` is not a string", cfg_path.display()))
    };
    let int_of = |path: &str| -> Result<u64> {
        get(path)?
            .as_integer()
            .and_then(|i| u64::try_from(i).ok())
            .with_context(|| format!("{}: `{path}` is not a non-negative integer", cfg_path.display()))
    };
    let method = text_of("run.method")?;
    let query = text_of("query.method")?;
    let budget = if method == "sac" { 0 } else { int_of("query.max_feedback")? };
    let mut settings = BTreeMap::new();
    flatten("", &cfg, &mut settings);
    settings.remove("run.seeds");

    let eval = read_csv(&dir.join("eval.csv"))?;
    let (step, ret) = (eval.column("step")?, eval.column("true_episode_reward")?);
    let evals = eval.rows_with(&[step, ret])?.into_iter().map(|v| (v[0], v[1])).collect();
    let sessions_path = dir.join("sessions.csv");
    let sessions = if sessions_path.exists() {
        let s = read_csv(&sessions_path)?;
        let (step, total, ll) = (s.column("step")?, s.column("total_feedback")?, s.column("query_log_likelihood")?);
        let rows = s.rows_with(&[step, total])?;
        rows.iter().zip(&s.rows).map(|(v, raw)| (v[0], v[1], raw.values[ll])).collect()
    } else {
        Vec::new()
    };
    let stopped = std::fs::read_to_string(dir.join("error.txt")).ok().map(|t| t.lines().next().unwrap_or("").to_string());
    Ok(Run {
        dir: dir.to_path_buf(),
        task: text_of("run.task")?,
        method,
        query,
        budget,
        total_steps: int_of("run.total_steps")?,
        settings,
        evals,
        sessions,
        stopped,
    })
}

/// The paper's name of a method, with the query scheme where it is not the method's own.
pub fn base_label(method: &str, query: &str) -> String {
    match method {
        "sac" => "SAC".into(),
        "qpa" if query == "policy_aligned" => "QPA".into(),
        "surf" if query == "disagreement" => "SURF".into(),
        "prefppo" => format!("PrefPPO ({query})"),
        m => format!("{} ({query})", m.to_uppercase()),
    }
}

/// Group runs by settings (everything but the seed), in the paper's method order, and label each group;
/// groups of the same task and method name get the `key=value` settings that tell them apart.
pub fn group_runs(runs: Vec<Run>) -> Vec<Group> {
    let mut groups: Vec<Group> = Vec::new();
    for r in runs {
        match groups.iter_mut().find(|g| g.first().settings == r.settings) {
            Some(g) => g.runs.push(r),
            None => groups.push(Group { label: base_label(&r.method, &r.query), runs: vec![r] }),
        }
    }
    let bases: Vec<String> = groups.iter().map(|g| g.label.clone()).collect();
    let mut extra = vec![String::new(); groups.len()];
    for (i, g) in groups.iter().enumerate() {
        let same: Vec<&Group> = groups
            .iter()
            .zip(&bases)
            .filter(|(h, b)| **b == bases[i] && h.first().task == g.first().task && h.first().budget == g.first().budget)
            .map(|(h, _)| h)
            .collect();
        if same.len() > 1 {
            let differing: Vec<String> = g
                .first()
                .settings
                .iter()
                .filter(|(k, v)| same.iter().any(|h| h.first().settings.get(*k) != Some(*v)))
                .map(|(k, v)| format!("{k}={}", v.trim_matches('"')))
                .collect();
            extra[i] = format!(" {}", differing.join(" "));
        }
    }
    for (g, e) in groups.iter_mut().zip(extra) {
        g.label.push_str(&e);
    }
    groups.sort_by_key(|g| (g.first().task.clone(), method_rank(&g.first().method, &g.first().query), g.label.clone()));
    groups
}

/// Column order of the paper's table: SAC, PEBBLE, SURF, QPA, then anything else.
fn method_rank(method: &str, query: &str) -> (u8, u8) {
    let m = match method {
        "sac" => 0,
        "pebble" => 1,
        "surf" => 2,
        "qpa" => 3,
        _ => 4,
    };
    let q = match query {
        "uniform" => 0,
        "disagreement" => 1,
        "entropy" => 2,
        "policy_aligned" => 3,
        _ => 4,
    };
    (m, q)
}

/// One figure (and one table row): a task at one feedback budget, with the SAC groups of that task.
struct Panel<'a> {
    task: String,
    budget: u64,
    /// File stem suffix: `<task>` or, with several budgets of a task, `<task>_<budget>`.
    stem: String,
    groups: Vec<&'a Group>,
}

fn panels(groups: &[Group]) -> Vec<Panel<'_>> {
    let mut tasks: Vec<String> = groups.iter().map(|g| g.first().task.clone()).collect();
    tasks.dedup();
    let mut out = Vec::new();
    for task in tasks {
        let of_task: Vec<&Group> = groups.iter().filter(|g| g.first().task == task).collect();
        let mut budgets: Vec<u64> = of_task.iter().map(|g| g.first().budget).filter(|&b| b > 0).collect();
        budgets.sort();
        budgets.dedup();
        if budgets.is_empty() {
            budgets.push(0);
        }
        let several = budgets.len() > 1;
        for &b in &budgets {
            let gs = of_task.iter().copied().filter(|g| g.first().budget == b || g.first().budget == 0).collect();
            let stem = if several { format!("{task}_{b}") } else { task.clone() };
            out.push(Panel { task: task.clone(), budget: b, stem, groups: gs });
        }
    }
    out
}

/// Mean and 95% band over the runs of `g` at every x where at least one run has a value.
fn band(series: Vec<Vec<(f64, f64)>>) -> Vec<plot::Point> {
    let mut at: BTreeMap<u64, (f64, Vec<f64>)> = BTreeMap::new();
    for s in series {
        for (x, y) in s {
            if y.is_finite() {
                at.entry(x.to_bits()).or_insert((x, Vec::new())).1.push(y);
            }
        }
    }
    let mut pts: Vec<plot::Point> = at
        .into_values()
        .map(|(x, ys)| {
            let m = stats::mean(&ys);
            let h = stats::ci95_half_width(&ys).unwrap_or(0.0);
            plot::Point { x, mean: m, lo: m - h, hi: m + h }
        })
        .collect();
    pts.sort_by(|a, b| a.x.total_cmp(&b.x));
    pts
}

fn title(p: &Panel) -> String {
    if p.budget == 0 { p.task.clone() } else { format!("{}, total feedback = {}", p.task, p.budget) }
}

/// Write the figures and `table.md` into `out`; returns the table's markdown.
pub fn report(paths: &[PathBuf], out: &Path, last: usize) -> Result<String> {
    report_against(paths, out, last, None, None)
}

/// `--up-to`: compare every run as it was at one step, or at the last evaluation every run of its task got to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UpTo {
    Step(u64),
    /// Per task, the last evaluation step that every run of the task reached.
    Common,
}

impl std::str::FromStr for UpTo {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "common" => Ok(UpTo::Common),
            _ => match s.parse::<u64>() {
                Ok(0) => Err("must be a step >= 1 (got 0) or `common`".into()),
                Ok(n) => Ok(UpTo::Step(n)),
                Err(_) => Err(format!("`{s}` is neither a step (a whole number >= 1) nor `common`")),
            },
        }
    }
}

/// The step each task's runs are cut at for `--up-to common`: the smallest last evaluation step over the
/// task's runs. A run with no evaluation yet is an error naming it (there is nothing to compare it at).
fn common_steps(runs: &[Run]) -> Result<BTreeMap<String, u64>> {
    let mut steps: BTreeMap<String, u64> = BTreeMap::new();
    for r in runs {
        let Some(&(last, _)) = r.evals.last() else {
            bail!("--up-to common: {} has no evaluation yet, so its task has no step every run reached", r.dir.display());
        };
        let e = steps.entry(r.task.clone()).or_insert(u64::MAX);
        *e = (*e).min(last as u64);
    }
    Ok(steps)
}

/// [`report`], and with `paper` (a CSV of the seed paper's table, [`paper::read`]) our cells beside the
/// paper's in `comparison.md`, appended to the returned text. With `up_to`, every run as it was at that
/// step (evaluations and sessions after it left out), so that methods whose runs got to different steps
/// are compared at one; [`UpTo::Common`] picks that step per task.
pub fn report_against(paths: &[PathBuf], out: &Path, last: usize, paper: Option<&Path>, up_to: Option<UpTo>) -> Result<String> {
    if last == 0 {
        bail!("--last: must be >= 1 (got 0)");
    }
    if up_to == Some(UpTo::Step(0)) {
        bail!("--up-to: must be a step >= 1 (got 0)");
    }
    let paper = match paper {
        Some(p) => Some((p, paper::read(p)?)),
        None => None,
    };
    let mut runs = find_run_dirs(paths)?.iter().map(|d| load_run(d)).collect::<Result<Vec<_>>>()?;
    let cut_note = match up_to {
        None => None,
        Some(UpTo::Step(n)) => {
            runs.iter_mut().for_each(|r| r.truncate(n as f64));
            Some(format!("Every run as it was at step {n} (`--up-to {n}`): later evaluations and sessions are left out.\n\n"))
        }
        Some(UpTo::Common) => {
            let steps = common_steps(&runs)?;
            runs.iter_mut().for_each(|r| r.truncate(steps[&r.task] as f64));
            let at: Vec<String> = steps.iter().map(|(t, n)| format!("{t} at step {n}")).collect();
            Some(format!(
                "Every run as it was at the last evaluation all runs of its task reached (`--up-to common`): {}. Later evaluations and sessions are left out.\n\n",
                at.join(", ")
            ))
        }
    };
    let groups = group_runs(runs);
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let panels = panels(&groups);
    for p in &panels {
        let curves: Vec<plot::Curve> = p
            .groups
            .iter()
            .enumerate()
            .map(|(i, g)| plot::Curve {
                label: g.label.clone(),
                color: plot::color_for(&g.first().method, &g.first().query, i),
                points: band(g.runs.iter().map(|r| r.evals.clone()).collect()),
            })
            .collect();
        let mut vlines: Vec<f64> = p.groups.iter().flat_map(|g| g.runs.iter().filter_map(Run::last_feedback_step)).collect();
        vlines.sort_by(f64::total_cmp);
        vlines.dedup();
        let fig = plot::Figure {
            title: title(p),
            x_desc: "Environment steps".into(),
            y_desc: "Episode return".into(),
            curves,
            vlines,
            vline_label: "last feedback".into(),
        };
        plot::draw(&fig, &out.join(format!("curves_{}.png", p.stem)))?;

        let ll: Vec<plot::Curve> = p
            .groups
            .iter()
            .enumerate()
            .filter(|(_, g)| g.runs.iter().any(|r| r.sessions.iter().any(|s| s.2.is_some())))
            .map(|(i, g)| plot::Curve {
                label: g.label.clone(),
                color: plot::color_for(&g.first().method, &g.first().query, i),
                points: band(g.runs.iter().map(|r| r.sessions.iter().filter_map(|s| Some((s.0, s.2?))).collect()).collect()),
            })
            .collect();
        if !ll.is_empty() {
            let fig = plot::Figure {
                title: title(p),
                x_desc: "Environment steps".into(),
                y_desc: "Log likelihood of π on queried segments".into(),
                curves: ll,
                vlines: vec![],
                vline_label: String::new(),
            };
            plot::draw(&fig, &out.join(format!("loglik_{}.png", p.stem)))?;
        }
    }
    let mut table = table_markdown(&panels, last, &groups);
    if let Some(note) = cut_note {
        table.insert_str(0, &note);
    }
    std::fs::write(out.join("table.md"), &table).with_context(|| format!("cannot write {}/table.md", out.display()))?;
    if let Some((source, cells)) = paper {
        let ours: Vec<(String, u64, String, CellStats)> = panels
            .iter()
            .flat_map(|p| p.groups.iter().filter_map(|g| cell_stats(g, last).map(|s| (p.task.clone(), p.budget, g.label.clone(), s))))
            .collect();
        let cmp = paper::comparison_markdown(&ours, &cells, source);
        std::fs::write(out.join("comparison.md"), &cmp).with_context(|| format!("cannot write {}/comparison.md", out.display()))?;
        table.push('\n');
        table.push_str(&cmp);
    }
    Ok(table)
}

fn steps_text(s: (f64, f64)) -> String {
    if s.0 == s.1 { format!("{}", s.0) } else { format!("{}–{}", s.0, s.1) }
}

fn table_markdown(panels: &[Panel], last: usize, groups: &[Group]) -> String {
    let mut columns: Vec<&str> = Vec::new();
    for g in groups {
        if !columns.contains(&g.label.as_str()) {
            columns.push(&g.label);
        }
    }
    let which = if last == 1 { "the final evaluation".to_string() } else { format!("the final {last} evaluations") };
    let mut rows = String::new();
    let mut details = Vec::new();
    let (mut any_unfinished, mut any_short) = (false, false);
    for p in panels {
        let cells: Vec<Option<(&Group, CellStats)>> =
            columns.iter().map(|c| p.groups.iter().find(|g| g.label == *c).and_then(|g| cell_stats(g, last).map(|s| (*g, s)))).collect();
        let best = cells.iter().flatten().filter(|(g, _)| g.first().method != "sac").map(|(_, s)| s.mean).fold(f64::NEG_INFINITY, f64::max);
        let texts: Vec<String> = cells
            .iter()
            .map(|c| match c {
                None => "–".into(),
                Some((g, s)) => {
                    let v = format!("{:.2} ± {:.2}", s.mean, s.std);
                    let (unfinished, short) = (s.unfinished + s.stopped > 0, s.evals.0 < last);
                    any_unfinished |= unfinished;
                    any_short |= short;
                    let mark = format!("{}{}", if unfinished { "†" } else { "" }, if short { "‡" } else { "" });
                    if g.first().method != "sac" && s.mean == best { format!("**{v}**{mark}") } else { format!("{v}{mark}") }
                }
            })
            .collect();
        let _ = writeln!(rows, "| {}-{} | {} |", p.task, p.budget, texts.join(" | "));
        details.extend(cells.into_iter().flatten().map(|(g, s)| (p.task.clone(), p.budget, g.label.clone(), s)));
    }
    let mut md = String::new();
    let _ = write!(
        md,
        "Episode return: mean ± std over {which} of each run and all its seeds (sample std, n − 1, of the \
         pooled values; the steps pooled are in the details below); bold: best non-SAC mean of the row"
    );
    if any_unfinished {
        let _ = write!(md, "; † some runs are unfinished");
    }
    if any_short {
        let _ = write!(
            md,
            "; ‡ a run has fewer than {last} evaluations, so all of its evaluations are pooled, the early ones \
             (the untrained policy's) too: read it beside the final evaluation (`--last 1`)"
        );
    }
    let _ = writeln!(md, ".\n");
    let _ = writeln!(md, "| Task - total feedback | {} |", columns.join(" | "));
    let _ = writeln!(md, "| --- |{}", " --- |".repeat(columns.len()));
    md.push_str(&rows);
    let _ =
        writeln!(md, "\n| task | feedback | method | seeds | evaluations per run | steps pooled | step reached | mean ± std | status |");
    let _ = writeln!(md, "| --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    for (task, budget, label, s) in details {
        let evals = if s.evals.0 == s.evals.1 { format!("{}", s.evals.0) } else { format!("{}–{}", s.evals.0, s.evals.1) };
        let mut status = Vec::new();
        let n = s.seeds + s.empty;
        if s.unfinished > 0 {
            status.push(format!("unfinished: {} of {n} runs", s.unfinished));
        }
        if s.stopped > 0 {
            status.push(format!("stopped early (error.txt): {} of {n} runs", s.stopped));
        }
        if s.empty > 0 {
            status.push(format!("{} of {n} runs without an evaluation yet, left out", s.empty));
        }
        if s.evals.0 < last {
            status.push(format!("fewer than {last} evaluations: all pooled (‡)"));
        }
        let status = if status.is_empty() { "finished".to_string() } else { status.join("; ") };
        let _ = writeln!(
            md,
            "| {task} | {budget} | {label} | {} | {evals} | {} | {} | {:.2} ± {:.2} | {status} |",
            s.seeds,
            steps_text(s.pooled_steps),
            steps_text(s.steps),
            s.mean,
            s.std
        );
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(method: &str, query: &str, ratio: &str, sessions: Vec<(f64, f64, Option<f64>)>) -> Run {
        let settings: BTreeMap<String, String> =
            [("run.method", format!("\"{method}\"")), ("query.method", format!("\"{query}\"")), ("qpa.hybrid_ratio", ratio.to_string())]
                .into_iter()
                .map(|(k, v)| (k.to_string(), v))
                .collect();
        Run {
            dir: PathBuf::new(),
            task: "nav2d".into(),
            method: method.into(),
            query: query.into(),
            budget: 8,
            total_steps: 100,
            settings,
            evals: vec![],
            sessions,
            stopped: None,
        }
    }

    #[test]
    fn groups_are_named_like_the_paper_and_same_names_get_their_differing_settings() {
        let runs = vec![
            run("qpa", "policy_aligned", "0.5", vec![]),
            run("pebble", "disagreement", "0.5", vec![]),
            run("qpa", "policy_aligned", "0.3", vec![]),
            run("qpa", "policy_aligned", "0.5", vec![]),
            run("pebble", "uniform", "0.5", vec![]),
            run("surf", "disagreement", "0.5", vec![]),
        ];
        let labels: Vec<(String, usize)> = group_runs(runs).into_iter().map(|g| (g.label, g.runs.len())).collect();
        let want = [
            ("PEBBLE (uniform)", 1),
            ("PEBBLE (disagreement)", 1),
            ("SURF", 1),
            ("QPA qpa.hybrid_ratio=0.3", 1),
            ("QPA qpa.hybrid_ratio=0.5", 2),
        ];
        assert_eq!(labels, want.map(|(l, n)| (l.to_string(), n)));
    }

    #[test]
    fn the_last_feedback_step_is_the_session_that_spent_the_budget() {
        let spent = run("qpa", "policy_aligned", "0.5", vec![(100.0, 4.0, None), (200.0, 8.0, None)]);
        assert_eq!(spent.last_feedback_step(), Some(200.0));
        let left = run("qpa", "policy_aligned", "0.5", vec![(100.0, 4.0, None)]);
        assert_eq!(left.last_feedback_step(), None);
    }

    #[test]
    fn band_is_the_mean_and_t_interval_over_runs_at_each_step() {
        // step 1: 1, 2, 3 → mean 2, half-width 4.30265/√3 = 2.48414; step 2: one run → no width
        let pts = band(vec![vec![(1.0, 1.0), (2.0, 5.0)], vec![(1.0, 2.0)], vec![(1.0, 3.0)]]);
        assert_eq!(pts.len(), 2);
        assert!((pts[0].mean - 2.0).abs() < 1e-12 && (pts[0].hi - 2.0 - 2.48414).abs() < 1e-4);
        assert_eq!((pts[1].lo, pts[1].mean, pts[1].hi), (5.0, 5.0, 5.0));
    }
}
