//! The `qpa` binary: bad input exits non-zero with one line naming the key, and leaves no run directory;
//! good input leaves B-Pref-shaped CSVs and the resolved config.

use std::process::Command;

use crate::util::{TINY_NAV2D, qpa, write};

/// Run `qpa train` on `text` with `sets`; returns (success, stderr).
fn train(text: &str, sets: &[&str]) -> (bool, String, tempfile::TempDir) {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write(tmp.path(), "c.toml", text);
    let mut cmd = Command::new(qpa());
    cmd.args(["train", "--quiet", "--config"]).arg(&cfg).arg("--out").arg(tmp.path().join("runs"));
    for s in sets {
        cmd.args(["--set", s]);
    }
    let out = cmd.output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned(), tmp)
}

fn assert_rejected(text: &str, sets: &[&str], needle: &str) {
    let (ok, err, tmp) = train(text, sets);
    assert!(!ok, "expected failure");
    let lines: Vec<&str> = err.lines().collect();
    assert_eq!(lines.len(), 1, "one line of error, got: {err}");
    assert!(lines[0].starts_with("error: ") && lines[0].contains(needle), "`{needle}` not in: {err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(!tmp.path().join("runs").exists(), "a rejected config must leave no run directory");
}

#[test]
fn missing_config_file_is_named() {
    let out = Command::new(qpa()).args(["train", "--config", "/nonexistent/x.toml"]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("cannot read config /nonexistent/x.toml"), "{err}");
}

#[test]
fn unknown_key_is_rejected_with_its_name() {
    assert_rejected(&format!("{TINY_NAV2D}learning_rate = 3\n"), &[], "learning_rate");
}

#[test]
fn wrong_type_is_rejected_with_its_path() {
    assert_rejected(TINY_NAV2D, &["sac.batch_size=\"big\""], "sac.batch_size:");
}

#[test]
fn negative_steps_are_rejected() {
    assert_rejected(TINY_NAV2D, &["run.total_steps=-1"], "run.total_steps:");
}

#[test]
fn batch_larger_than_buffer_is_rejected() {
    assert_rejected(TINY_NAV2D, &["sac.batch_size=64", "sac.replay_capacity=50"], "sac.batch_size: must be <= sac.replay_capacity (50)");
}

#[test]
fn impossible_discount_is_rejected() {
    assert_rejected(TINY_NAV2D, &["sac.discount=1.5"], "sac.discount: must be in (0, 1] (got 1.5)");
}

#[test]
fn unknown_device_is_rejected() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write(tmp.path(), "c.toml", TINY_NAV2D);
    let out = Command::new(qpa()).args(["train", "--device", "tpu", "--config"]).arg(&cfg).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown device `tpu`"));
}

#[test]
fn toml_syntax_error_is_one_line() {
    assert_rejected("[run\ntask = 1", &[], "TOML syntax");
}

#[test]
fn training_writes_bpref_columns_and_the_resolved_config() {
    let (ok, err, tmp) = train(TINY_NAV2D, &["run.seeds=[5, 6]", "sac.critic_tau=0.01"]);
    assert!(ok, "{err}");
    for seed in [5, 6] {
        let dir = tmp.path().join(format!("runs/nav2d__sac__0__{seed}"));
        let train = std::fs::read_to_string(dir.join("train.csv")).unwrap();
        let header: Vec<&str> = train.lines().next().unwrap().split(',').collect();
        for col in [
            "episode",
            "step",
            "episode_reward",
            "true_episode_reward",
            "total_feedback",
            "labeled_feedback",
            "duration",
            "critic_loss",
            "actor_loss",
            "alpha_value",
        ] {
            assert!(header.contains(&col), "train.csv lacks {col}");
        }
        // 300 steps of 30-step episodes: 10 rows, every row as wide as the header.
        let rows: Vec<&str> = train.lines().skip(1).collect();
        assert_eq!(rows.len(), 10);
        assert!(rows.iter().all(|r| r.split(',').count() == header.len()));
        let eval = std::fs::read_to_string(dir.join("eval.csv")).unwrap();
        assert_eq!(
            eval.lines().next().unwrap(),
            "episode,step,episode_reward,true_episode_reward,total_feedback,labeled_feedback,diverged_episodes,final_distance"
        );
        assert_eq!(eval.lines().count(), 3, "evaluations at 150 and 300");
        let resolved = std::fs::read_to_string(dir.join("config.toml")).unwrap();
        let back = qpa_core::config::parse(&resolved, &[]).unwrap();
        assert_eq!(back.run.seeds, vec![seed]);
        assert_eq!(back.sac.critic_tau, 0.01);
    }
}

#[test]
fn training_logged_to_a_file_reports_its_progress_every_evaluation() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write(tmp.path(), "c.toml", TINY_NAV2D);
    let out = Command::new(qpa()).args(["train", "--config"]).arg(&cfg).arg("--out").arg(tmp.path().join("runs")).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("step ")).collect();
    assert_eq!(lines.len(), 2, "one line at each evaluation (150, 300): {err}");
    assert!(lines[0].starts_with("step 150/300: 150 steps per run in ") && lines[1].starts_with("step 300/300: "), "{err}");
    assert!(lines.iter().all(|l| l.contains("updates") && l.contains("eval")), "{err}");
}

#[test]
fn existing_run_directory_is_not_overwritten() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write(tmp.path(), "c.toml", TINY_NAV2D);
    let kept = tmp.path().join("runs/nav2d__sac__0__0");
    std::fs::create_dir_all(&kept).unwrap();
    std::fs::write(kept.join("train.csv"), "precious").unwrap();
    let out =
        Command::new(qpa()).args(["train", "--quiet", "--config"]).arg(&cfg).arg("--out").arg(tmp.path().join("runs")).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("already exists"));
    assert_eq!(std::fs::read_to_string(kept.join("train.csv")).unwrap(), "precious");
}

#[test]
fn several_envs_per_run_share_the_run_and_its_step_count() {
    let (ok, err, tmp) = train(TINY_NAV2D, &["run.envs_per_run=3", "run.total_steps=180", "run.eval_every=180"]);
    assert!(ok, "{err}");
    let train = std::fs::read_to_string(tmp.path().join("runs/nav2d__sac__0__0/train.csv")).unwrap();
    // 180 steps of one run over 3 envs: 60 steps each, 2 episodes each, logged at steps 90 and 180
    let steps: Vec<&str> = train.lines().skip(1).map(|l| l.split(',').nth(1).unwrap()).collect();
    assert_eq!(steps, vec!["90", "90", "90", "180", "180", "180"]);
}

#[test]
fn evaluating_more_often_leaves_training_and_the_common_evaluations_unchanged() {
    // (evaluation episodes have their own env seeds and act deterministically: a sweep may evaluate more
    // often without changing what it learns)
    let (ok, err, every_150) = train(TINY_NAV2D, &["run.eval_every=150"]);
    assert!(ok, "{err}");
    let (ok, err, every_50) = train(TINY_NAV2D, &["run.eval_every=50"]);
    assert!(ok, "{err}");
    let read = |t: &tempfile::TempDir, f: &str| std::fs::read_to_string(t.path().join("runs/nav2d__sac__0__0").join(f)).unwrap();
    // every column of the training log but its third, the episode's wall-clock duration
    let without_duration = |csv: String| -> Vec<String> {
        csv.lines().map(|l| l.split(',').enumerate().filter(|(i, _)| *i != 2).map(|(_, c)| c).collect::<Vec<_>>().join(",")).collect()
    };
    let (a, b) = (without_duration(read(&every_150, "train.csv")), without_duration(read(&every_50, "train.csv")));
    assert!(a.len() > 5 && a[0].contains("critic_loss"), "{a:?}");
    assert_eq!(a, b);
    let evals = |t: &tempfile::TempDir| read(t, "eval.csv").lines().skip(1).map(String::from).collect::<Vec<_>>();
    let (sparse, dense) = (evals(&every_150), evals(&every_50));
    assert_eq!((sparse.len(), dense.len()), (2, 6));
    for row in &sparse {
        assert!(dense.contains(row), "{row} not among {dense:?}");
    }
}

#[test]
fn every_preset_config_is_valid() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs");
    let mut n = 0;
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let plans = qpa_cli::load_plans(&path, &[]).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
            assert!(!plans.is_empty());
            n += 1;
        }
    }
    assert_eq!(
        n,
        7 + 2 + 24 + 3 + 12,
        "nav2d sac/pebble/surf/qpa/prefppo/mrn/rune, nav2d_paper qpa/pebble, 6 DMC tasks x 4 methods, walker_walk prefppo/mrn/rune, 3 MetaWorld tasks x 4 methods"
    );
}

#[test]
fn bench_times_a_whole_training_iteration_and_projects_the_run() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("bench.md");
    let cfg = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/nav2d_qpa.toml");
    let small = [
        "run.seeds=[0,1]",
        "run.seed_steps=100",
        "pebble.unsup_steps=100",
        "run.total_steps=5000",
        "sac.hidden_dim=16",
        "sac.batch_size=16",
    ];
    let mut cmd = Command::new(qpa());
    cmd.args(["bench", "--runs", "1", "--hidden", "8", "--batch", "8", "--iters", "1", "--no-reward", "--matmul", "16"]);
    cmd.args(["--iteration", cfg, "--iteration-steps", "300", "--out"]).arg(&out);
    for s in small {
        cmd.args(["--iteration-set", s]);
    }
    let status = cmd.output().unwrap();
    let err = String::from_utf8_lossy(&status.stderr);
    assert!(status.status.success(), "{err}");
    // a cut-off call's log still says how far the training got
    assert!(err.contains("step 250/500: 250 steps per run in ") && err.contains("step 500/500: "), "{err}");
    let md = std::fs::read_to_string(&out).unwrap();
    let row = md.lines().find(|l| l.starts_with("| nav2d qpa")).unwrap_or_else(|| panic!("no iteration row: {md}"));
    let cells: Vec<&str> = row.split('|').map(str::trim).collect();
    assert_eq!(cells[2], "f32", "the networks' matmul precision: {row}");
    assert_eq!(cells[3], "2 × 1", "the group's runs batched: {row}");
    // the steady steps' time split into its parts, none counted twice (the rest is the loop's own work)
    let split: Vec<(&str, f64)> = cells[7]
        .split(", ")
        .map(|p| {
            let mut w = p.split(' ');
            (w.next().unwrap(), w.next().unwrap().parse().unwrap())
        })
        .collect();
    let names: Vec<&str> = split.iter().map(|(n, _)| *n).collect();
    assert_eq!(names, ["env", "act", "sample", "reward", "updates", "store", "sessions", "other"], "{row}");
    assert!(split.iter().all(|&(_, p)| p >= 0.0), "no part of a steady step is negative or counted twice: {row}");
    assert!(split[4].1 > 50.0, "a steady step of this small network is mostly its update: {row}");
    assert!(md.contains("warm-up run to step 210 s"), "warm-up to seed + unsupervised steps + 10: {md}");
    let per_step: f64 = cells[6].parse().unwrap();
    assert!(per_step > 0.0, "a positive steady per-step cost: {row}");
    assert!(cells[10].ends_with("min**"), "a projected wall-clock for 5000 steps: {row}");
    // the projection is the warm-up plus 4790 more steps at the steady cost and more (rounded to 0.1 min)
    let (warm, projected): (f64, f64) = (cells[4].parse().unwrap(), cells[10].trim_matches('*').trim_end_matches(" min").parse().unwrap());
    assert!(projected * 60.0 + 3.1 >= warm + 4790.0 * per_step / 1e3, "{row}");
    // the later sessions (2..8 of the budget of 8, one label each, every 500 steps from step 200) bounded
    // by their minibatches at a timed minibatch's cost, and added to the projection
    assert!(cells[11].starts_with("≤ 550 minibatches × ") && cells[11].ends_with(" min"), "{row}");
    let with: f64 = cells[12].trim_end_matches(" min").parse().unwrap();
    assert!(with >= projected, "{row}");

    let ppo = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/nav2d_prefppo.toml");
    let status = Command::new(qpa())
        .args(["bench", "--runs", "1", "--hidden", "8", "--batch", "8", "--matmul", "16", "--iteration", ppo])
        .output()
        .unwrap();
    assert!(!status.status.success());
    assert!(String::from_utf8_lossy(&status.stderr).contains("PrefPPO"), "{}", String::from_utf8_lossy(&status.stderr));
}

#[test]
fn bench_writes_a_table_with_every_workload() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("bench.md");
    let status = Command::new(qpa())
        .args(["bench", "--runs", "1,2", "--hidden", "8", "--batch", "8", "--iters", "1", "--relabel", "10", "--matmul", "16"])
        .args(["--precision", "f32,bf16", "--check-cpu", "3", "--pipelined", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    let md = std::fs::read_to_string(&out).unwrap();
    assert!(md.contains("f32 matmul 16x16") && md.contains("bf16 matmul 16x16"), "{md}");
    assert_eq!(md.matches("| SAC update (").count(), 4, "R = 1, 2 at f32 and bf16 operands");
    // each beside its pipelined row, which times updates at a positive rate
    let pipelined: Vec<&str> = md.lines().filter(|l| l.starts_with("| SAC update pipelined (")).collect();
    assert_eq!(pipelined.len(), 4, "{md}");
    for row in pipelined {
        let rate: f64 = row.split('|').nth(6).unwrap().trim().parse().unwrap_or_else(|_| panic!("{row}"));
        assert!(rate > 0.0, "{row}");
    }
    // the CPU backend against itself: identical from the same start
    assert!(md.contains("of the losses **0.00e0**, of the updated parameters **0.00e0**"), "{md}");
    assert!(md.contains("per-update losses **0.00e0** (first update at ≥ 1e-4: none; update 0: 0.00e0)"), "{md}");
    // the reward model at 3 members a run and at 1, every stage identical
    for members in ["3 member(s)", "1 member(s)"] {
        let line =
            md.lines().find(|l| l.contains(&format!("reward model, {members} a run"))).unwrap_or_else(|| panic!("no {members} line: {md}"));
        assert_eq!(line.matches("**0.00e0**").count(), 7, "{line}");
        assert!(
            line.contains("(first minibatch at ≥ 1e-4: none, none, none, none, none, none)")
                && line.contains("**0.00e0** (0 of the 1 at ≥ 1e-4)")
                && line.contains("parameters 0.00e0, predictions 0.00e0"),
            "{line}"
        );
    }
    // the control's first batch differs from the others' by one ulp in every reward
    assert!(md.contains("control, CPU against CPU with every reward of the first batch moved by one ulp"), "{md}");
    // and the reward model's control, inputs moved by one ulp, does move the gradient (Adam's first moments)
    // and the parameters of one step
    for line in md.lines().filter(|l| l.contains("reward model, ")) {
        for figure in ["Adam's first moments after one minibatch **", ") and the parameters **"] {
            let after = line.split(figure).nth(1).unwrap_or_else(|| panic!("no control {figure}: {line}"));
            let control: f64 = after.split("**").next().unwrap().parse().unwrap();
            assert!(control > 0.0 && control < 1e-1, "{figure}: {line}");
        }
    }
    assert_eq!(md.matches("| reward minibatch").count(), 2);
    assert_eq!(md.matches("| relabel 10 transitions per run").count(), 2);
}

#[test]
fn bench_mlp_scan_names_a_malformed_shape_and_says_where_its_ways_run() {
    let bad = Command::new(qpa()).args(["bench", "--device", "cpu", "--mlp-scan", "4x100x7x200x2x3,4x100x7x0x2x3"]).output().unwrap();
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("--mlp-scan \"4x100x7x0x2x3\": expected SxMxIxHxLxO, six positive integers"), "{err}");
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("mlp.md");
    let ok = Command::new(qpa()).args(["bench", "--device", "cpu", "--mlp-scan", "4x100x7x200x2x3", "--out"]).arg(&out).output().unwrap();
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    let md = std::fs::read_to_string(&out).unwrap();
    assert!(md.contains("the fused ways need cuda with QPA_MATMUL=cublas"), "{md}");
}

#[test]
fn bench_scans_compare_products_and_predictions_with_references() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("scan.md");
    // one shape of few rows, one past the 32,768 rows of a piece (2 x 40,000)
    let status = Command::new(qpa())
        .args(["bench", "--device", "cpu", "--precision", "f32,f16", "--matmul", "16", "--matmul-scan", "3x100x16x1,2x40000x2x3"])
        .args(["--predict-scan", "50,120", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    let md = std::fs::read_to_string(&out).unwrap();
    let rows: Vec<&str> = md.lines().filter(|l| l.starts_with("| 3x100") || l.starts_with("| 2x40000")).collect();
    // burn's way at both precisions, and in pieces too where the rows pass a piece
    assert_eq!(rows.len(), 6, "{md}");
    assert_eq!(rows.iter().filter(|l| l.contains("| Pieces |")).count(), 2, "{md}");
    for row in rows {
        let cells: Vec<&str> = row.split('|').map(str::trim).collect();
        let bound = if cells[3] == "f32" { 1e-5 } else { 1e-2 };
        for e in &cells[5..8] {
            let e: f64 = e.parse().unwrap_or_else(|_| panic!("{row}"));
            assert!(e < bound, "{row}");
        }
    }
    // the CPU against itself: every prediction and every op identical
    let scan: Vec<&str> = md.lines().filter(|l| l.starts_with("| 3 | ") || l.starts_with("| 1 | ")).collect();
    assert_eq!(scan.len(), 4, "{md}");
    assert!(scan.iter().all(|l| l.contains("| 0.00e0 | none | 0.00e0 / 0.00e0 / 0.00e0 | none |")), "{md}");
    let way =
        Command::new(qpa()).env("QPA_MATMUL", "piece").args(["bench", "--device", "cpu", "--matmul-scan", "3x100x16x1"]).output().unwrap();
    assert_eq!(way.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&way.stderr).contains("QPA_MATMUL=\"piece\": expected burn, pieces or cublas"),
        "{}",
        String::from_utf8_lossy(&way.stderr)
    );
    let bad = Command::new(qpa()).args(["bench", "--device", "cpu", "--matmul-scan", "3x100x16"]).output().unwrap();
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("--matmul-scan \"3x100x16\": expected SxMxKxN"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
}

#[test]
fn bench_without_the_sac_rows_times_the_reward_model_and_relabel_alone() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("bench.md");
    let status = Command::new(qpa())
        .args(["bench", "--runs", "1,2", "--iters", "1", "--relabel", "10", "--matmul", "16", "--no-sac", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    let md = std::fs::read_to_string(&out).unwrap();
    assert_eq!(md.matches("SAC update").count(), 0, "{md}");
    assert_eq!(md.matches("| reward minibatch").count(), 2, "{md}");
    assert_eq!(md.matches("| relabel 10 transitions per run").count(), 2, "{md}");
    let both = Command::new(qpa()).args(["bench", "--no-sac", "--no-reward"]).output().unwrap();
    assert!(!both.status.success() && String::from_utf8_lossy(&both.stderr).contains("--no-reward"));
}

#[test]
fn bench_refuses_to_list_kernels_on_the_cpu_before_timing_anything() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("bench.md");
    let status = Command::new(qpa()).args(["bench", "--kernels", "--device", "cpu", "--out"]).arg(&out).output().unwrap();
    let err = String::from_utf8_lossy(&status.stderr);
    assert!(!status.status.success() && err.contains("--kernels") && err.contains("vulkan"), "{err}");
    assert!(!out.exists(), "nothing timed, nothing written");
}
