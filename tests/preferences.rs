//! Preference learning end to end on nav2d, at small sizes: every method and query scheme runs its
//! schedule, the budget is honoured, skipped queries are not labelled, and QPA's hybrid replay stops once
//! the budget is spent.

use burn::tensor::Device;
use qpa_train::feedback::Feedback;
use qpa_train::{TrainOptions, create_run_dirs, train_group};

use crate::util::plans;

/// A tiny preference schedule: sessions at steps 101 (first), 151, 201, 251; 3 queries each; budget 10.
const TINY_PREF: &str = r#"
[run]
task = "nav2d"
method = "pebble"
seeds = [0]
total_steps = 300
seed_steps = 50
eval_every = 300
eval_episodes = 2
[env]
episode_len = 10
[sac]
hidden_dim = 16
batch_size = 16
replay_capacity = 1000
[pebble]
unsup_steps = 50
reset_update = 5
[query]
max_feedback = 10
per_session = 3
every = 50
segment_len = 4
buffer_episodes = 20
large_batch = 4
[reward]
ensemble = 2
hidden_dim = 16
batch_size = 8
update = 5
"#;

fn sessions(dir: &std::path::Path) -> Vec<Vec<String>> {
    let text = std::fs::read_to_string(dir.join("sessions.csv")).unwrap();
    text.lines().skip(1).map(|l| l.split(',').map(|s| s.to_string()).collect()).collect()
}

fn run(sets: &[&str]) -> Vec<std::path::PathBuf> {
    let p = plans(TINY_PREF, sets);
    let tmp = tempfile::tempdir().unwrap().keep();
    let dirs = create_run_dirs(&tmp, &p).unwrap();
    let out = train_group(&p, &dirs, &Device::flex().autodiff(), &TrainOptions::default()).unwrap();
    assert!(out.iter().all(|s| !s.evals.is_empty()));
    dirs
}

#[test]
fn every_query_scheme_spends_exactly_the_budget_over_its_sessions() {
    let dirs = run(&[
        "run.seeds=[0, 1, 2, 3, 4, 5]",
        "sweep.query.method=[\"uniform\", \"disagreement\", \"entropy\", \"kcenter\", \"kcenter_disagreement\", \"kcenter_entropy\"]",
    ]);
    assert_eq!(dirs.len(), 36);
    for d in dirs {
        let s = sessions(&d);
        let totals: Vec<&str> = s.iter().map(|r| r[2].as_str()).collect();
        assert_eq!(totals, vec!["3", "6", "9", "10"], "{}", d.display());
        let steps: Vec<&str> = s.iter().map(|r| r[1].as_str()).collect();
        assert_eq!(steps, vec!["101", "151", "201", "251"]);
        let train = std::fs::read_to_string(d.join("train.csv")).unwrap();
        let last = train.lines().last().unwrap().split(',').collect::<Vec<_>>();
        assert_eq!((last[5], last[6]), ("10", "10"), "train.csv logs total and labelled feedback");
    }
}

#[test]
fn an_always_wrong_teacher_is_counted_as_noisy() {
    let dirs = run(&["teacher.eps_mistake=1.0"]);
    let s = sessions(&dirs[0]);
    let last = s.last().unwrap();
    assert_eq!((last[2].as_str(), last[3].as_str()), ("10", "10"));
    assert_eq!(last[4], "10", "every answer of an always-wrong teacher is noisy");
}

#[test]
fn surf_and_qpa_run_their_schedules() {
    let surf = run(&["run.method=\"surf\"", "surf.stored_len=6", "surf.crop_min=3", "surf.crop_max=5", "reward.schedule=\"iterations\""]);
    assert_eq!(sessions(&surf[0]).len(), 4);
    let qpa = run(&[
        "run.method=\"qpa\"",
        "reward.ensemble=1",
        "query.method=\"policy_aligned\"",
        "qpa.policy_aligned_episodes=3",
        "qpa.explore_fraction=0.34",
        "qpa.hybrid_ratio=0.5",
        "reward.snippets=4",
        "reward.snippet_min=2",
        "reward.snippet_max=3",
        "reward.schedule=\"iterations\"",
    ]);
    let s = sessions(&qpa[0]);
    assert_eq!(s.len(), 4);
    assert!(s.iter().all(|r| !r[8].is_empty()), "log-likelihood of the queried segments is logged");
}

#[test]
fn qpa_hybrid_replay_stops_once_the_budget_is_spent() {
    let sets = ["run.method=\"qpa\"", "reward.ensemble=1", "query.method=\"policy_aligned\"", "qpa.hybrid_ratio=0.5"];
    let p = plans(TINY_PREF, &sets);
    let tmp = tempfile::tempdir().unwrap();
    let dirs = create_run_dirs(tmp.path(), &p).unwrap();
    let mut feedback = Feedback::new(&p, &dirs, 2, 2, 10, &Device::flex().autodiff()).unwrap();
    // (qpa::hybrid_experience_replay's tests: no finished episode yet is a window of one episode)
    assert_eq!(feedback.recent_episodes(), vec![Some(0)], "hybrid replay while the run asks for feedback");
    feedback.budgets[0].record(10, 10, 0);
    assert_eq!(feedback.recent_episodes(), vec![None], "uniform replay once its budget is spent");
}

/// Every CSV column but `duration` (wall-clock seconds between episodes).
pub fn without_duration(csv: &str) -> String {
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let skip = header.iter().position(|c| *c == "duration");
    std::iter::once(header.clone())
        .chain(lines.map(|l| l.split(',').collect()))
        .map(|row: Vec<&str>| row.iter().enumerate().filter(|(i, _)| Some(*i) != skip).map(|(_, v)| *v).collect::<Vec<_>>().join(","))
        .collect::<Vec<_>>()
        .join("\n")
}

#[test]
fn same_config_and_seed_give_identical_logs_on_the_cpu() {
    let sets = [
        "run.method=\"qpa\"",
        "reward.ensemble=1",
        "query.method=\"policy_aligned\"",
        "qpa.hybrid_ratio=0.5",
        "reward.snippets=2",
        "reward.snippet_min=2",
        "reward.snippet_max=3",
    ];
    let (a, b) = (run(&sets), run(&sets));
    for file in ["train.csv", "eval.csv", "sessions.csv"] {
        let read = |d: &std::path::Path| std::fs::read_to_string(d.join(file)).unwrap();
        let (x, y) = (read(&a[0]), read(&b[0]));
        if file == "train.csv" {
            assert_eq!(without_duration(&x), without_duration(&y), "{file}");
        } else {
            assert_eq!(x, y, "{file} must be byte-identical");
        }
    }
}
