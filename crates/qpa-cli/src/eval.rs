//! `qpa eval RUN_DIR...`: the saved agents of runs evaluated again (`qpa_train::saved_eval`), one
//! `eval_saved.csv` per directory (rewritten by each call) and one line per agent on stdout.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use burn::tensor::Device;

use qpa_train::csvlog::{CsvLog, columns};
use qpa_train::saved::SavedAgent;
use qpa_train::saved_eval::{EvalSpec, SavedEvaluation, evaluate_saved};

/// The file `qpa eval` writes beside a run's `eval.csv`.
pub const EVAL_SAVED: &str = "eval_saved.csv";

/// Leading columns of `eval_saved.csv`, one row per agent and evaluation seed: the agent's step, the seed its
/// episodes' environments were seeded from, whether they replayed the final evaluation (1) or were fresh (0),
/// whether actions were sampled (1) or the policy's mean (0), the episodes, their mean true return and how
/// many diverged (`eval.csv`'s meanings); the task's `final_<info>` columns follow, then the reward model's
/// ranking accuracy on segment pairs of these episodes and how many pairs counted (empty without a model).
pub const EVAL_SAVED_COLUMNS: &[&str] =
    &["step", "eval_seed", "replayed", "stochastic", "episodes", "true_episode_reward", "diverged_episodes"];

/// Evaluate the agent of every path (a run directory, or an agent file), write each directory's
/// `eval_saved.csv` and print one line per agent; with `video`, the first episode of each agent's first
/// evaluation as `video/<run dir>__<agent file>.png` ([`crate::video`]).
pub fn run_eval(paths: &[PathBuf], spec: &EvalSpec, device: &Device, video: Option<&Path>) -> Result<()> {
    if let Some(v) = video {
        std::fs::create_dir_all(v).with_context(|| format!("cannot create {}", v.display()))?;
    }
    let spec = &EvalSpec { record_episode: video.is_some(), ..spec.clone() };
    // per directory: its header and rows (agents of one directory share its file)
    type Rows = Vec<Vec<Option<f64>>>;
    let mut by_dir: Vec<(PathBuf, Vec<String>, Rows)> = Vec::new();
    for path in paths {
        let (agent, file) = SavedAgent::load_from(path)?;
        let dir = file.parent().map_or_else(|| PathBuf::from("."), Path::to_path_buf);
        let (task, evals) = evaluate_saved(&agent, &file, spec, device)?;
        let mut header = columns(EVAL_SAVED_COLUMNS);
        header.extend(task.eval_columns());
        header.extend(["reward_accuracy".to_string(), "reward_pairs".to_string()]);
        let rows: Vec<Vec<Option<f64>>> = evals.iter().map(|e| row(agent.step, spec.stochastic, e, &task)).collect();
        println!("{}", line(&file, &agent, spec, &evals, &dir));
        if let (Some(v), Some(ep)) = (video, evals.first().and_then(|e| e.episode.as_ref())) {
            let name = |p: &Path| p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
            let out = v.join(format!("{}__{}.png", name(&dir), name(&file)));
            let frames = crate::video::write_episode(&out, &agent.config.run.task, ep)?;
            eprintln!("wrote {} ({frames} frames)", out.display());
        }
        match by_dir.iter_mut().find(|(d, h, _)| *d == dir && *h == header) {
            Some((_, _, r)) => r.extend(rows),
            None => by_dir.push((dir, header, rows)),
        }
    }
    for (dir, header, rows) in by_dir {
        let path = dir.join(EVAL_SAVED);
        let mut log = CsvLog::create(&path, header)?;
        for r in rows {
            log.row(&r)?;
        }
        log.flush().with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

fn row(step: u64, stochastic: bool, e: &SavedEvaluation, task: &qpa_env::EnvSpec) -> Vec<Option<f64>> {
    let v = &e.evaluation;
    let mut row = vec![
        Some(step as f64),
        Some(e.eval_seed as f64),
        Some(e.replayed as u8 as f64),
        Some(stochastic as u8 as f64),
        Some(v.episodes as f64),
        Some(v.mean_return),
        Some(v.diverged as f64),
    ];
    row.extend(task.eval_values(&v.mean_info).into_iter().map(|x| x.is_finite().then_some(x)));
    row.push(e.reward_ranking.map(|r| r.0));
    row.push(e.reward_ranking.map(|r| r.1 as f64));
    row
}

/// `<file>  step S  eval return R  (...)`, and the ranking where there is a reward model; a replayed final
/// evaluation says the return `eval.csv` has for it.
fn line(file: &Path, agent: &SavedAgent, spec: &EvalSpec, evals: &[SavedEvaluation], dir: &Path) -> String {
    let mean = |f: &dyn Fn(&SavedEvaluation) -> f64| evals.iter().map(f).sum::<f64>() / evals.len() as f64;
    let ret = mean(&|e| e.evaluation.mean_return);
    let episodes: usize = evals.iter().map(|e| e.evaluation.episodes).sum();
    let how = if spec.stochastic { "sampled" } else { "deterministic" };
    let what = if evals.iter().all(|e| e.replayed) {
        let logged = match last_eval_return(&dir.join("eval.csv")) {
            Some(x) if x.parse::<f64>().ok() == Some(ret) => "; as in eval.csv".to_string(),
            Some(x) => format!("; eval.csv has {x}"),
            None => String::new(),
        };
        format!("the final evaluation replayed{logged}")
    } else {
        let seeds: Vec<String> = evals.iter().map(|e| e.eval_seed.to_string()).collect();
        format!("fresh, seeds {}", seeds.join(","))
    };
    let mut out = format!("{}  step {}  eval return {ret:.2}  ({episodes} {how} episodes, {what})", file.display(), agent.step);
    let ranked: Vec<(f64, usize)> = evals.iter().filter_map(|e| e.reward_ranking).collect();
    if !ranked.is_empty() {
        let pairs: usize = ranked.iter().map(|r| r.1).sum();
        let acc = ranked.iter().map(|r| r.0 * r.1 as f64).sum::<f64>() / pairs as f64;
        out.push_str(&format!("  reward ranking {acc:.3} on {pairs} pairs"));
    } else if agent.has_reward() && spec.pairs > 0 {
        out.push_str("  reward ranking: no pair of segments with different true returns");
    }
    out
}

/// The `true_episode_reward` of the last row of an `eval.csv`, as written.
fn last_eval_return(path: &Path) -> Option<String> {
    let text = std::fs::read_to_string(path).ok()?;
    let mut lines = text.lines();
    let col = lines.next()?.split(',').position(|c| c == "true_episode_reward")?;
    lines.last()?.split(',').nth(col).map(str::to_string)
}
