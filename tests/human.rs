//! A person in the loop (`teacher.kind = "human"`): a headless Chromium labels whole sessions on the page
//! and the preference buffer holds exactly what was clicked; a trainer killed mid-session loses no
//! acknowledged label and does not ask it again; the label log replays as a teacher.
//!
//! The browser test needs Debian's `chromium` and `npm ci` in tests/browser (tests/run.sh does both).

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use burn::tensor::Device;
use qpa_human::client::Page;
use qpa_train::{TrainOptions, create_run_dirs, train_group};

use crate::util::{plans, qpa, write};

/// Sessions at steps 101 (first) and 151, ...; 3 queries each; budget 4. With one can't-tell in the first
/// session the second asks the remaining 2.
const HUMAN_NAV2D: &str = r#"
[run]
task = "nav2d"
method = "pebble"
seeds = [0]
total_steps = 300
seed_steps = 50
eval_every = 100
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
method = "uniform"
max_feedback = 4
per_session = 3
every = 50
segment_len = 4
buffer_episodes = 20
[reward]
ensemble = 2
hidden_dim = 16
batch_size = 8
update = 5
[teacher]
kind = "human"
port = 0
"#;

fn browser_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/browser")
}

fn sessions(dir: &Path) -> Vec<Vec<String>> {
    let text = std::fs::read_to_string(dir.join("sessions.csv")).unwrap();
    text.lines().skip(1).map(|l| l.split(',').map(|s| s.to_string()).collect()).collect()
}

fn log_records(path: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path).unwrap_or_default().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

#[test]
fn a_person_labels_whole_sessions_in_the_browser_and_the_buffer_holds_exactly_the_clicks() {
    let node_modules = browser_dir().join("node_modules/playwright-core");
    assert!(
        node_modules.exists() && Path::new("/usr/bin/chromium").exists(),
        "needs Debian's chromium and `npm ci --prefix tests/browser` (tests/run.sh installs both)"
    );
    let p = plans(HUMAN_NAV2D, &[]);
    let tmp = tempfile::tempdir().unwrap();
    let dirs = create_run_dirs(tmp.path(), &p).unwrap();
    let (p2, d2) = (p.clone(), dirs.clone());
    let trainer = std::thread::spawn(move || train_group(&p2, &d2, &Device::flex().autodiff(), &TrainOptions::default()));
    let start = Instant::now();
    let url = loop {
        if let Some(u) = qpa_train::human::page_url() {
            break u;
        }
        assert!(!trainer.is_finished(), "training ended without opening the page");
        assert!(start.elapsed() < Duration::from_secs(120), "no page after 120 s");
        std::thread::sleep(Duration::from_millis(50));
    };
    // first session: left, can't tell, right (2 count); second: right, left (budget 4 spent)
    let out = Command::new("node")
        .arg(browser_dir().join("label.mjs"))
        .args(["--url", &url, "--plan", "LSRRL"])
        .stderr(Stdio::inherit())
        .output()
        .expect("node runs");
    assert!(out.status.success(), "the browser script failed");
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let (probes, clicks): (Vec<_>, Vec<_>) = lines.into_iter().partition(|l| l.get("refused").is_some());
    // the page's own origin, without the token and with a wrong one: 403 to both answers and to the state
    assert_eq!(probes.len(), 1, "{probes:?}");
    assert_eq!(probes[0]["refused"], serde_json::json!([403, 403, 403]), "{probes:?}");
    assert_eq!(probes[0]["answered_before"], probes[0]["answered_after"], "a refused answer is not counted");
    let chosen: Vec<&str> = clicks.iter().map(|c| c["choice"].as_str().unwrap()).collect();
    assert_eq!(chosen, ["left", "cant_tell", "right", "right", "left"]);

    let summary = trainer.join().unwrap().unwrap();
    let want: Vec<f32> = chosen
        .iter()
        .filter_map(|c| match *c {
            "left" => Some(0.0),
            "right" => Some(1.0),
            _ => None,
        })
        .collect();
    assert_eq!(summary[0].labels, want, "the preference buffer holds exactly the clicked labels, in order");
    let s = sessions(&dirs[0]);
    let counts: Vec<(&str, &str, &str)> = s.iter().map(|r| (r[1].as_str(), r[2].as_str(), r[3].as_str())).collect();
    assert_eq!(counts, [("101", "2", "2"), ("151", "4", "4")], "(step, total, labelled): can't-tell is not counted");
    let last_eval = summary[0].evals.last().unwrap().step;
    assert!(last_eval == 300 && summary[0].evals.iter().filter(|e| e.step > 151).count() >= 2, "training resumed after the sessions");
    let log: Vec<String> = log_records(&dirs[0].join("labels.jsonl")).iter().map(|r| r["choice"].as_str().unwrap().to_string()).collect();
    assert_eq!(log, chosen, "every click is in the run's label log");
}

/// A `qpa train` child with the page on a free port; returns it and the page (address and token).
fn spawn_trainer(cfg: &Path, out: &Path, labels: &Path) -> (Child, Page) {
    let mut cmd = Command::new(qpa());
    cmd.arg("--set").arg(format!("teacher.labels=\"{}\"", labels.display()));
    spawn(cmd, cfg, out)
}

/// `cmd` (the `qpa` binary with `--set`s and environment) training `cfg` into `out`.
fn spawn(cmd: Command, cfg: &Path, out: &Path) -> (Child, Page) {
    let (child, page, _) = spawn_keeping_stderr(cmd, cfg, out);
    (child, page)
}

/// [`spawn`], also collecting the child's later stderr lines.
fn spawn_keeping_stderr(cmd: Command, cfg: &Path, out: &Path) -> (Child, Page, std::sync::Arc<std::sync::Mutex<Vec<String>>>) {
    let mut full = Command::new(cmd.get_program());
    full.args(["train", "--quiet", "--config"]).arg(cfg).arg("--out").arg(out).args(cmd.get_args());
    for (k, v) in cmd.get_envs() {
        if let Some(v) = v {
            full.env(k, v);
        }
    }
    let mut child = full.stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let page = loop {
        let line = lines.next().expect("the trainer printed the page's address").unwrap();
        if let Some(rest) = line.strip_prefix("labelling page: ") {
            break Page::from_url(rest.split_whitespace().next().unwrap()).unwrap_or_else(|| panic!("an address with a token: {line}"));
        }
        assert!(!line.starts_with("error"), "{line}");
    };
    // keep draining stderr so the child never blocks on a full pipe
    let kept = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let k = kept.clone();
    std::thread::spawn(move || lines.map_while(|l| l.ok()).for_each(|l| k.lock().unwrap().push(l)));
    (child, page, kept)
}

/// The page's state, once a pair is open.
fn next_pair(page: &Page) -> serde_json::Value {
    let start = Instant::now();
    loop {
        let r = page.get("/api/state").unwrap();
        let v: serde_json::Value = serde_json::from_str(&r.body).unwrap();
        if !v["next"].is_null() {
            return v;
        }
        assert!(start.elapsed() < Duration::from_secs(120), "no pair after 120 s");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn a_sigint_while_the_page_waits_withdraws_the_session_and_stops_the_trainer_keeping_its_answers() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write(tmp.path(), "human.toml", HUMAN_NAV2D);
    let labels = tmp.path().join("labels.jsonl");
    let mut cmd = Command::new(qpa());
    cmd.arg("--set").arg(format!("teacher.labels=\"{}\"", labels.display()));
    let (mut child, page, stderr) = spawn_keeping_stderr(cmd, &cfg, &tmp.path().join("a"));
    let v = next_pair(&page);
    assert_eq!(page.answer(v["next"]["id"].as_str().unwrap(), "left").unwrap().status, 200);
    let open = next_pair(&page)["next"]["id"].as_str().unwrap().to_string();
    assert!(Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap().success());
    let status = child.wait().unwrap();
    std::thread::sleep(Duration::from_millis(100)); // the last stderr lines
    let said = stderr.lock().unwrap().join("\n");
    assert_eq!(status.code(), Some(128 + 2), "exit code of a SIGINT stop; stderr:\n{said}");
    assert!(said.contains("stopped by SIGINT at step") && said.contains("during a labelling session"), "{said}");
    assert_eq!(log_records(&labels).len(), 1, "the answer given is kept");
    // the page went with the trainer: the open pair can no longer be answered
    assert!(page.answer(&open, "right").is_err());
}

#[test]
fn a_killed_trainer_loses_no_acknowledged_label_and_is_not_asked_them_again() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write(tmp.path(), "human.toml", HUMAN_NAV2D);
    let labels = tmp.path().join("labels.jsonl");

    let (mut first, page) = spawn_trainer(&cfg, &tmp.path().join("a"), &labels);
    let mut acked = vec![];
    for choice in ["left", "right"] {
        let v = next_pair(&page);
        let id = v["next"]["id"].as_str().unwrap().to_string();
        assert_eq!(page.answer(&id, choice).unwrap().status, 200);
        acked.push(choice);
    }
    first.kill().unwrap(); // SIGKILL, mid-session (one pair of the first session is open)
    first.wait().unwrap();
    let kept = log_records(&labels);
    assert_eq!(kept.iter().map(|r| r["choice"].as_str().unwrap()).collect::<Vec<_>>(), acked, "every acknowledged label is on disk");

    let (mut second, page) = spawn_trainer(&cfg, &tmp.path().join("b"), &labels);
    let v = next_pair(&page);
    assert_eq!(v["next"]["query"], 2, "the two answered pairs are not asked again");
    assert_eq!((v["sessions"][0]["reused"].as_u64(), v["sessions"][0]["answered"].as_u64()), (Some(2), Some(2)));
    let mut asked = 0;
    while second.try_wait().unwrap().is_none() {
        let Ok(r) = page.get("/api/state") else { break };
        let v: serde_json::Value = serde_json::from_str(&r.body).unwrap_or_default();
        if let Some(id) = v["next"]["id"].as_str() {
            assert_eq!(page.answer(id, "right").unwrap().status, 200);
            asked += 1;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(second.wait().unwrap().success(), "the restarted trainer finishes");
    assert_eq!(asked, 2, "one pair left of the first session (total 3), then the second session's 1");
    let all = log_records(&labels);
    assert_eq!(&all[..2], &kept[..], "the old labels are untouched");
    let digests: std::collections::BTreeSet<&str> = all.iter().map(|r| r["pair"].as_str().unwrap()).collect();
    assert_eq!((all.len(), digests.len()), (4, 4), "no pair was labelled twice");
    let run_b = tmp.path().join("b").join(plans(HUMAN_NAV2D, &[])[0].dir_name());
    let s = sessions(&run_b);
    assert_eq!((s[1][2].as_str(), s[1][3].as_str()), ("4", "4"));

    // The log plays back as a teacher: the same labels, so the same sessions, with no page.
    let out = Command::new(qpa())
        .args(["train", "--quiet", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(tmp.path().join("c"))
        .args(["--set", "teacher.kind=\"replay\"", "--set"])
        .arg(format!("teacher.labels=\"{}\"", labels.display()))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(!String::from_utf8_lossy(&out.stderr).contains("labelling page"));
    let run_c = tmp.path().join("c").join(plans(HUMAN_NAV2D, &[])[0].dir_name());
    assert_eq!(std::fs::read_to_string(run_c.join("sessions.csv")).unwrap(), std::fs::read_to_string(run_b.join("sessions.csv")).unwrap());
}

#[test]
fn a_replay_of_a_log_that_lacks_a_pair_is_refused_by_key() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write(tmp.path(), "c.toml", HUMAN_NAV2D);
    let labels = write(tmp.path(), "empty.jsonl", "");
    let run = |labels: &str| {
        Command::new(qpa())
            .args(["train", "--quiet", "--config"])
            .arg(&cfg)
            .arg("--out")
            .arg(tmp.path().join("runs"))
            .args(["--set", "teacher.kind=\"replay\"", "--set"])
            .arg(format!("teacher.labels=\"{labels}\""))
            .output()
            .unwrap()
    };
    let out = run("/nonexistent/labels.jsonl");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("teacher.labels: /nonexistent/labels.jsonl"), "{err}");
    assert!(!tmp.path().join("runs").exists(), "refused before anything is written");
    let out = run(&labels.display().to_string());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("teacher.labels:") && err.contains("holds no label for pair 0"), "{err}");
}

#[test]
fn walker_segments_are_rendered_by_mujoco_and_served_from_the_run_directory() {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/walker_walk_pebble.toml")).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write(tmp.path(), "walker.toml", &text);
    let mut cmd = Command::new(qpa());
    cmd.env("MUJOCO_GL", "osmesa");
    for s in [
        "run.seeds=[0]",
        "env.backend=\"cpu\"",
        "env.episode_len=10",
        "run.total_steps=60",
        "run.seed_steps=20",
        "run.eval_every=60",
        "run.eval_episodes=1",
        "sac.hidden_dim=16",
        "sac.batch_size=16",
        "sac.replay_capacity=1000",
        "pebble.unsup_steps=20",
        "pebble.reset_update=2",
        "query.max_feedback=2",
        "query.per_session=2",
        "query.segment_len=4",
        "reward.ensemble=2",
        "reward.hidden_dim=16",
        "reward.batch_size=2",
        "reward.update=2",
        "query.method=\"uniform\"",
        "teacher.kind=\"human\"",
        "teacher.port=0",
    ] {
        cmd.args(["--set", s]);
    }
    let (mut child, page) = spawn(cmd, &cfg, &tmp.path().join("runs"));
    let v = next_pair(&page);
    let pair = &v["next"];
    assert_eq!((pair["left"]["kind"].as_str(), pair["left"]["frames"].as_u64()), (Some("strip"), Some(4)));
    let id = pair["id"].as_str().unwrap().to_string();
    let img = page.get(&format!("/media/{id}/left")).unwrap();
    assert_eq!(img.status, 200);
    assert!(img.body.contains("PNG\r\n"), "a PNG comes back");
    let run = tmp.path().join("runs").join(plans(&text, &["run.seeds=[0]", "query.max_feedback=2"])[0].dir_name());
    assert!(run.join("media/session-1/pair-0-left.png").is_file() && run.join("media/session-1/pair-1-right.png").is_file());
    for choice in ["left", "right"] {
        let v = next_pair(&page);
        assert_eq!(page.answer(v["next"]["id"].as_str().unwrap(), choice).unwrap().status, 200);
    }
    assert!(child.wait().unwrap().success());
    let s = sessions(&run);
    assert_eq!((s[0][2].as_str(), s[0][3].as_str()), ("2", "2"));
}
