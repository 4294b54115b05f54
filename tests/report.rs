//! `qpa report` over synthetic run directories: the table's numbers worked by hand, PNGs that decode at
//! the figure size, unfinished runs reported at the step they reached, and a malformed CSV named by file
//! and line.

use std::path::Path;
use std::process::Command;

use crate::util::qpa;

/// A run directory with a minimal resolved config, `eval.csv` rows `(step, return)` and optional sessions
/// `(step, total_feedback, log-likelihood)`.
fn run_dir(root: &Path, name: &str, method: &str, query: &str, seed: u64, evals: &[(u64, f64)], sessions: Option<&[(u64, u64, f64)]>) {
    let d = root.join(name);
    std::fs::create_dir_all(&d).unwrap();
    let cfg = format!(
        "[run]\ntask = \"toy\"\nmethod = \"{method}\"\nseeds = [{seed}]\ntotal_steps = 1200\neval_every = 100\n\n\
         [query]\nmethod = \"{query}\"\nmax_feedback = 4\n"
    );
    std::fs::write(d.join("config.toml"), cfg).unwrap();
    let mut eval = String::from("episode,step,episode_reward,true_episode_reward,total_feedback,labeled_feedback\n");
    for (i, (s, r)) in evals.iter().enumerate() {
        eval.push_str(&format!("{i},{s},{r},{r},0,0\n"));
    }
    std::fs::write(d.join("eval.csv"), eval).unwrap();
    if let Some(rows) = sessions {
        let mut text = String::from(
            "session,step,total_feedback,labeled_feedback,noisy_feedback,reward_accuracy,reward_loss,reward_iterations,query_log_likelihood\n",
        );
        for (i, (s, f, ll)) in rows.iter().enumerate() {
            text.push_str(&format!("{},{s},{f},{f},0,1,0.5,10,{ll}\n", i + 1));
        }
        std::fs::write(d.join("sessions.csv"), text).unwrap();
    }
}

fn evals(n: usize, f: impl Fn(usize) -> f64) -> Vec<(u64, f64)> {
    (0..n).map(|i| (100 * (i as u64 + 1), f(i))).collect()
}

/// QPA: 2 seeds, 12 evaluations each; the last 10 are 1..=10 and 11..=20. PEBBLE: seed 0 finished with
/// 4.0 throughout, seed 1 stopped writing after 5 evaluations of 2.0, seed 2 has none yet. SAC: one seed
/// at 100.
fn synthetic(root: &Path) {
    let sess: &[(u64, u64, f64)] = &[(300, 1, -3.0), (500, 2, -2.0), (700, 4, -1.0)];
    run_dir(root, "toy__qpa__4__0", "qpa", "policy_aligned", 0, &evals(12, |i| if i < 2 { 0.0 } else { (i - 1) as f64 }), Some(sess));
    run_dir(root, "toy__qpa__4__1", "qpa", "policy_aligned", 1, &evals(12, |i| if i < 2 { 0.0 } else { (i + 9) as f64 }), Some(sess));
    run_dir(root, "toy__pebble__4__0", "pebble", "uniform", 0, &evals(12, |_| 4.0), Some(sess));
    run_dir(root, "toy__pebble__4__1", "pebble", "uniform", 1, &evals(5, |_| 2.0), Some(&sess[..2]));
    run_dir(root, "toy__pebble__4__2", "pebble", "uniform", 2, &[], Some(&[]));
    run_dir(root, "toy__sac__0__0", "sac", "uniform", 0, &evals(12, |_| 100.0), None);
}

fn png_size(path: &Path) -> (u32, u32) {
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    (info.width, info.height)
}

#[test]
fn report_tables_the_final_evaluations_and_draws_decodable_pngs() {
    let tmp = tempfile::tempdir().unwrap();
    synthetic(&tmp.path().join("runs"));
    let out_dir = tmp.path().join("rep");
    let out = Command::new(qpa()).arg("report").arg(tmp.path().join("runs")).arg("--out").arg(&out_dir).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let table = std::fs::read_to_string(out_dir.join("table.md")).unwrap();
    assert!(stdout.contains(&table), "the table is printed");
    // Paper order of columns, SAC in the row of the budget.
    assert!(table.contains("| Task - total feedback | SAC | PEBBLE (uniform) | QPA |"), "{table}");
    // QPA pooled 1..=20: mean 10.5, sample std √(665/19) = √35 = 5.916. Best non-SAC mean, so bold.
    // PEBBLE: ten 4s and five 2s: mean 50/15 = 3.333, std √((10·(2/3)² + 5·(4/3)²)/14) = 0.976.
    // PEBBLE's seed 1 has 5 evaluations: all pooled, from its first (step 100) on, so ‡ as well as †
    assert!(table.contains("| toy-4 | 100.00 ± 0.00 | 3.33 ± 0.98†‡ | **10.50 ± 5.92** |"), "{table}");
    assert!(table.contains("| toy | 4 | PEBBLE (uniform) | 2 | 5–10 | 100–1200 | 500–1200 | 3.33 ± 0.98 | unfinished: 2 of 3 runs; 1 of 3 runs without an evaluation yet, left out; fewer than 10 evaluations: all pooled (‡) |"), "{table}");
    assert!(table.contains("| toy | 4 | QPA | 2 | 10 | 300–1200 | 1200 | 10.50 ± 5.92 | finished |"), "{table}");
    assert!(table.contains("† some runs are unfinished") && table.contains("‡ a run has fewer than 10 evaluations"), "{table}");
    // the finished QPA runs alone: no row is marked, and the note promises no mark
    let qpa_only = tmp.path().join("rep-qpa");
    let runs = tmp.path().join("runs");
    let out = Command::new(qpa())
        .arg("report")
        .arg(runs.join("toy__qpa__4__0"))
        .arg(runs.join("toy__qpa__4__1"))
        .arg("--out")
        .arg(&qpa_only)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let table = std::fs::read_to_string(qpa_only.join("table.md")).unwrap();
    assert!(!table.contains('†') && !table.contains('‡'), "{table}");
    let size = qpa_cli::report::FIGURE_SIZE;
    assert_eq!(png_size(&out_dir.join("curves_toy.png")), size);
    assert_eq!(png_size(&out_dir.join("loglik_toy.png")), size);
}

#[test]
fn paper_puts_our_cells_beside_the_seed_tables_and_names_a_bad_line() {
    let tmp = tempfile::tempdir().unwrap();
    synthetic(&tmp.path().join("runs"));
    let csv = tmp.path().join("seed.csv");
    std::fs::write(
        &csv,
        "# a comment\ntask,feedback,method,mean,std\ntoy,4,QPA,12.0,1.0\ntoy,4,SURF,3,1\nother,4,QPA,1,1\ntoy,4,PEBBLE,3,1\n",
    )
    .unwrap();
    let out_dir = tmp.path().join("rep");
    let out = Command::new(qpa())
        .arg("report")
        .arg(tmp.path().join("runs"))
        .arg("--out")
        .arg(&out_dir)
        .arg("--paper")
        .arg(&csv)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let cmp = std::fs::read_to_string(out_dir.join("comparison.md")).unwrap();
    // ours: QPA 10.50 ± 5.92 over 2 seeds at step 1200 (see the test above); paper 12 ± 1
    assert!(cmp.contains("| toy-4 | QPA | 10.50 ± 5.92 | 2 | 1200 | 12.00 ± 1.00 | -1.50 | 0.88 |"), "{cmp}");
    // our PEBBLE with uniform queries beside the paper's PEBBLE, which has no variant named
    assert!(cmp.contains("| toy-4 | PEBBLE (uniform) | 3.33 ± 0.98 | 2 | 500–1200 | 3.00 ± 1.00 | +0.33 | 1.11 |"), "{cmp}");
    assert!(!cmp.contains("| SURF |") && !cmp.contains("other-4"), "only cells both have: {cmp}");
    assert!(cmp.contains("2 of our 3 cells have a paper value; the paper file has 4 cells."), "{cmp}");
    assert!(String::from_utf8_lossy(&out.stdout).contains(&cmp), "printed after the table");

    std::fs::write(&csv, "task,feedback,method,mean,std\ntoy,4,QPA,12.0,1.0\ntoy,four,QPA,1,1\n").unwrap();
    let fresh = tmp.path().join("rep2");
    let out =
        Command::new(qpa()).arg("report").arg(tmp.path().join("runs")).arg("--out").arg(&fresh).arg("--paper").arg(&csv).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("seed.csv:3: feedback `four` is not a whole number"), "{err}");
    assert!(!fresh.exists(), "a bad paper file is refused before anything is written");
}

#[test]
fn the_committed_seed_table_parses_with_four_methods_per_task() {
    let cells = qpa_cli::report::paper::read(Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../results/seed_table.csv"))).unwrap();
    assert_eq!(cells.len(), 15 * 4, "15 task-feedback rows of the seed's table, SAC/PEBBLE/SURF/QPA each");
    let qpa = cells.iter().find(|c| c.task == "walker_walk" && c.feedback == 100 && c.method == "QPA").unwrap();
    assert_eq!((qpa.mean, qpa.std), (802.65, 133.44));
}

#[test]
fn last_takes_fewer_final_evaluations() {
    let tmp = tempfile::tempdir().unwrap();
    synthetic(tmp.path());
    let table = qpa_cli::report::report(&[tmp.path().to_path_buf()], &tmp.path().join("rep"), 1).unwrap();
    // last evaluation only: QPA 10 and 20 → 15 ± 7.07; PEBBLE 4 and 2 → 3 ± 1.41
    assert!(table.contains("| toy-4 | 100.00 ± 0.00 | 3.00 ± 1.41† | **15.00 ± 7.07** |"), "{table}");
}

#[test]
fn a_malformed_csv_is_named_by_file_and_line() {
    let tmp = tempfile::tempdir().unwrap();
    synthetic(tmp.path());
    let bad = tmp.path().join("toy__qpa__4__1").join("eval.csv");
    let mut text = std::fs::read_to_string(&bad).unwrap();
    text = text.replacen("\n2,300,", "\n2,300,oops,", 1);
    std::fs::write(&bad, text).unwrap();
    let out = Command::new(qpa()).arg("report").arg(tmp.path()).arg("--out").arg(tmp.path().join("rep")).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(&format!("{}:4: 7 fields, the header has 6", bad.display())), "{err}");
    assert!(!tmp.path().join("rep").join("table.md").exists(), "nothing is written from a bad run set");
}

#[test]
fn a_directory_without_runs_is_an_error() {
    let tmp = tempfile::tempdir().unwrap();
    let e = qpa_cli::report::report(&[tmp.path().to_path_buf()], &tmp.path().join("rep"), 10).unwrap_err().to_string();
    assert!(e.starts_with("no run directory"), "{e}");
}

#[test]
fn up_to_compares_every_run_as_it_was_at_that_step() {
    let tmp = tempfile::tempdir().unwrap();
    synthetic(tmp.path());
    let out = Command::new(qpa())
        .arg("report")
        .arg(tmp.path())
        .args(["--last", "2", "--up-to", "500", "--out"])
        .arg(tmp.path().join("rep"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let table = std::fs::read_to_string(tmp.path().join("rep").join("table.md")).unwrap();
    assert!(table.starts_with("Every run as it was at step 500 (`--up-to 500`)"), "{table}");
    // evaluations at 400 and 500 only: QPA 2, 3 and 12, 13 → 7.5 ± √(101/3) = 5.80; PEBBLE 4, 4 and 2, 2 →
    // 3 ± √(4/3) = 1.15; every run is cut before its end (†)
    assert!(table.contains("| toy-4 | 100.00 ± 0.00† | 3.00 ± 1.15† | **7.50 ± 5.80**† |"), "{table}");
    assert!(table.contains("| toy | 4 | QPA | 2 | 2 | 400–500 | 500 | 7.50 ± 5.80 | unfinished: 2 of 2 runs |"), "{table}");
    let zero =
        Command::new(qpa()).arg("report").arg(tmp.path()).args(["--up-to", "0", "--out"]).arg(tmp.path().join("r0")).output().unwrap();
    assert!(!zero.status.success() && String::from_utf8_lossy(&zero.stderr).contains("--up-to"));
}

#[test]
fn up_to_common_cuts_each_task_at_the_last_evaluation_all_its_runs_reached() {
    let tmp = tempfile::tempdir().unwrap();
    synthetic(tmp.path());
    let report = |up_to: &str, out: &str| {
        Command::new(qpa())
            .arg("report")
            .arg(tmp.path().join("runs"))
            .args(["--last", "2", "--up-to", up_to, "--out"])
            .arg(tmp.path().join(out))
            .output()
            .unwrap()
    };
    std::fs::create_dir_all(tmp.path().join("runs")).unwrap();
    for d in ["toy__qpa__4__0", "toy__qpa__4__1", "toy__pebble__4__0", "toy__pebble__4__1", "toy__pebble__4__2", "toy__sac__0__0"] {
        std::fs::rename(tmp.path().join(d), tmp.path().join("runs").join(d)).unwrap();
    }
    // PEBBLE seed 2 has no evaluation: no step is common to every run, and the error names the run
    let out = report("common", "none");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("toy__pebble__4__2 has no evaluation yet"), "{err}");
    assert!(!tmp.path().join("none").exists(), "nothing is written");
    // without it, PEBBLE seed 1's last evaluation (step 500) is the common step: the same table as --up-to 500
    std::fs::remove_dir_all(tmp.path().join("runs").join("toy__pebble__4__2")).unwrap();
    for (arg, dir) in [("common", "common"), ("500", "at500")] {
        let out = report(arg, dir);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    }
    let common = std::fs::read_to_string(tmp.path().join("common").join("table.md")).unwrap();
    let at500 = std::fs::read_to_string(tmp.path().join("at500").join("table.md")).unwrap();
    let (note, body) = common.split_once("\n\n").unwrap();
    assert_eq!(
        note,
        "Every run as it was at the last evaluation all runs of its task reached (`--up-to common`): toy at step 500. Later evaluations and sessions are left out."
    );
    assert_eq!(body, at500.split_once("\n\n").unwrap().1);
    // a value that is neither is refused with the option's name
    let bad = report("latest", "bad");
    assert!(
        !bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("neither a step"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
}
