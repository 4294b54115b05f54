//! Saved agents: every finished run keeps its own networks (`agent.safetensors`); `qpa eval` on them gives
//! the final evaluation of training again, to the last digit, on nav2d and on dm_control's walker (the cpu
//! backend, through the Python bridge `tests/run.sh` sets up); `qpa train --init-from` starts runs from
//! them; a damaged or mismatched file is refused, naming the file and why.

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::util::{TINY_NAV2D, qpa, write};

/// `qpa` with `args`; returns (success, stdout, stderr).
fn run(args: &[&str]) -> (bool, String, String) {
    run_with(Command::new(qpa()).args(args))
}

fn run_with(cmd: &mut Command) -> (bool, String, String) {
    let out = cmd.output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into_owned(), String::from_utf8_lossy(&out.stderr).into_owned())
}

/// An animated PNG's frame count as its header says it, every frame decoded, and the first and last.
fn apng_frames(path: &Path) -> (u32, Vec<Vec<u8>>) {
    let file = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut reader = png::Decoder::new(std::io::BufReader::new(file)).read_info().unwrap();
    let n = reader.info().animation_control.expect("an animated PNG").num_frames;
    let mut frames = Vec::new();
    let mut buf = vec![0; reader.output_buffer_size()];
    for _ in 0..n {
        reader.next_frame(&mut buf).unwrap();
        frames.push(buf.clone());
    }
    (n, frames)
}

/// `qpa train --quiet` of `config` (a file) with `--set` overrides `sets` (space-separated) and `extra`
/// arguments into `out`; panics with its stderr where it fails.
fn train(config: &Path, sets: &str, extra: &[&str], out: &Path) {
    let mut args = vec!["train", "--quiet", "--config", config.to_str().unwrap(), "--out", out.to_str().unwrap()];
    for s in sets.split_whitespace() {
        args.extend(["--set", s]);
    }
    args.extend(extra);
    let (ok, _, err) = run(&args);
    assert!(ok, "training failed: {err}");
}

fn preset(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs").join(name)
}

/// The rows of a CSV as maps from column to field, as written.
fn rows(path: &Path) -> Vec<std::collections::BTreeMap<String, String>> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut lines = text.lines();
    let header: Vec<String> = lines.next().unwrap().split(',').map(String::from).collect();
    lines.map(|l| header.iter().cloned().zip(l.split(',').map(String::from)).collect()).collect()
}

fn run_dirs(out: &Path) -> Vec<PathBuf> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(out).unwrap().map(|e| e.unwrap().path()).filter(|p| p.is_dir()).collect();
    dirs.sort();
    dirs
}

/// `qpa eval` of every run under `out` (no seeds: the final evaluation replayed): each run's
/// `eval_saved.csv` has the return and final info of its `eval.csv`'s last row, digit for digit.
fn assert_eval_reproduces_the_final_evaluation(out: &Path, runs: usize) -> Vec<PathBuf> {
    let dirs = run_dirs(out);
    assert_eq!(dirs.len(), runs);
    let mut args = vec!["eval"];
    args.extend(dirs.iter().map(|d| d.to_str().unwrap()));
    let (ok, stdout, err) = run(&args);
    assert!(ok, "qpa eval failed: {err}");
    assert_eq!(stdout.lines().count(), runs, "one line per run: {stdout}");
    for d in &dirs {
        let last = rows(&d.join("eval.csv")).pop().unwrap();
        let again = rows(&d.join("eval_saved.csv"));
        assert_eq!(again.len(), 1, "{}", d.display());
        let again = &again[0];
        assert_eq!((again["replayed"].as_str(), again["stochastic"].as_str()), ("1", "0"));
        assert_eq!(again["step"], last["step"]);
        assert_eq!(again["true_episode_reward"], last["true_episode_reward"], "{}: the final evaluation's return", d.display());
        for (k, v) in last.iter().filter(|(k, _)| k.starts_with("final_")) {
            assert_eq!(&again[k], v, "{}: {k}", d.display());
        }
        let line = stdout.lines().find(|l| l.contains(d.to_str().unwrap())).expect("a line per run");
        assert!(line.contains("the final evaluation replayed; as in eval.csv"), "{line}");
    }
    dirs
}

#[test]
fn eval_of_saved_nav2d_policies_reproduces_each_runs_final_evaluation() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write(tmp.path(), "c.toml", TINY_NAV2D);
    let out = tmp.path().join("runs");
    // two runs in one batch, each keeping its own slot; evaluations every 100 steps, saves every 150
    train(&cfg, "run.seeds=[5,6] run.eval_every=100 run.save_every=150", &[], &out);
    let dirs = assert_eval_reproduces_the_final_evaluation(&out, 2);
    let names: Vec<String> = std::fs::read_dir(&dirs[1]).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    assert!(names.contains(&"agent.safetensors".into()) && names.contains(&"agent-150.safetensors".into()), "{names:?}");
    assert!(!names.iter().any(|n| n.ends_with(".tmp")), "{names:?}");
    // the two runs' networks differ (each its own slot), and the file is small
    let size = std::fs::metadata(dirs[0].join("agent.safetensors")).unwrap().len();
    assert!(size < 100_000, "{size} bytes for 32-unit networks");
    assert_ne!(std::fs::read(dirs[0].join("agent.safetensors")).unwrap(), std::fs::read(dirs[1].join("agent.safetensors")).unwrap());

    // fresh episodes: seeds, an episode count, sampled actions; and a periodic save
    let periodic = dirs[0].join("agent-150.safetensors");
    let (ok, stdout, err) = run(&["eval", periodic.to_str().unwrap(), "--seeds", "1,2", "--episodes", "3", "--stochastic"]);
    assert!(ok, "{err}");
    assert!(stdout.contains("step 150") && stdout.contains("6 sampled episodes, fresh, seeds 1,2"), "{stdout}");
    let again = rows(&dirs[0].join("eval_saved.csv"));
    assert_eq!(again.len(), 2);
    for (row, seed) in again.iter().zip(["1", "2"]) {
        assert_eq!((row["eval_seed"].as_str(), row["replayed"].as_str(), row["stochastic"].as_str()), (seed, "0", "1"));
        assert_eq!((row["episodes"].as_str(), row["step"].as_str()), ("3", "150"));
        assert!(row["reward_accuracy"].is_empty(), "SAC has no reward model");
    }

    // a drawn episode: one frame a step, the agent moving
    let video = tmp.path().join("video");
    let (ok, _, err) = run(&["eval", dirs[1].to_str().unwrap(), "--video", video.to_str().unwrap()]);
    assert!(ok, "{err}");
    let name = format!("{}__agent.png", dirs[1].file_name().unwrap().to_str().unwrap());
    let (n, frames) = apng_frames(&video.join(&name));
    assert_eq!((n, frames.len()), (30, 30), "nav2d's 30 steps");
    assert_ne!(frames[0], frames[29]);
}

#[test]
fn eval_of_saved_pebble_agents_reproduces_the_final_evaluation_and_ranks_fresh_pairs_with_the_reward_model() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("runs");
    // the preset's two query schemes x two seeds: four runs in one batch, every session's reward model trained
    let sets = "run.seeds=[0,1] run.total_steps=900 run.seed_steps=200 pebble.unsup_steps=100 run.eval_every=300 \
                query.every=200 sac.hidden_dim=32 sac.batch_size=32 reward.hidden_dim=16 reward.update=20";
    train(&preset("nav2d_pebble.toml"), sets, &[], &out);
    let dirs = assert_eval_reproduces_the_final_evaluation(&out, 4);
    for d in &dirs {
        let row = &rows(&d.join("eval_saved.csv"))[0];
        let acc: f64 = row["reward_accuracy"].parse().unwrap_or_else(|_| panic!("{}: a ranking accuracy", d.display()));
        let pairs: usize = row["reward_pairs"].parse().unwrap();
        assert!((0.0..=1.0).contains(&acc) && pairs > 0, "{acc} on {pairs} pairs");
    }
}

#[test]
fn eval_of_saved_walker_policies_on_dm_control_reproduces_each_runs_final_evaluation() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("runs");
    // three evaluations of 50-step episodes: the last starts where the evaluation streams had got to
    let sets = "env.backend=\"cpu\" run.seeds=[0,1] run.total_steps=300 run.seed_steps=100 run.eval_every=100 \
                run.eval_episodes=2 env.episode_len=50 sac.hidden_dim=16 sac.hidden_layers=1 sac.batch_size=16 \
                sac.replay_capacity=1000";
    train(&preset("walker_walk_sac.toml"), sets, &[], &out);
    let dirs = assert_eval_reproduces_the_final_evaluation(&out, 2);
    // fresh episodes of the run's seed are the first evaluation's starts, not the last's
    let (ok, _, err) = run(&["eval", dirs[0].to_str().unwrap(), "--seeds", "0"]);
    assert!(ok, "{err}");
    let fresh = &rows(&dirs[0].join("eval_saved.csv"))[0];
    let last = rows(&dirs[0].join("eval.csv")).pop().unwrap();
    assert_eq!(fresh["replayed"], "0");
    assert_ne!(fresh["true_episode_reward"], last["true_episode_reward"]);

    // a rendered episode (MuJoCo through OSMesa): one frame a step
    let video = tmp.path().join("video");
    let (ok, _, err) = run_with(Command::new(qpa()).env("MUJOCO_GL", "osmesa").args([
        "eval",
        dirs[1].to_str().unwrap(),
        "--video",
        video.to_str().unwrap(),
    ]));
    assert!(ok, "{err}");
    let (n, frames) = apng_frames(&video.join(format!("{}__agent.png", dirs[1].file_name().unwrap().to_str().unwrap())));
    assert_eq!((n, frames.len()), (50, 50), "the episode's 50 steps");
    assert_ne!(frames[0], frames[49]);

    // a walker agent does not fit nav2d: refused by its dimensions, naming the file
    let cfg = write(tmp.path(), "c.toml", TINY_NAV2D);
    let (ok, _, err) = run(&[
        "train",
        "--quiet",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        tmp.path().join("b").to_str().unwrap(),
        "--set",
        "sac.hidden_dim=16",
        "--set",
        "sac.hidden_layers=1",
        "--init-from",
        dirs[0].to_str().unwrap(),
    ]);
    assert!(!ok);
    let file = dirs[0].join("agent.safetensors");
    assert!(
        err.contains(&file.display().to_string()) && err.contains("obs_dim 24, act_dim 6") && err.contains("nav2d has obs_dim 2"),
        "{err}"
    );
}

#[test]
fn a_run_started_from_a_saved_policy_evaluates_it_at_step_0_as_it_was_saved() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write(tmp.path(), "c.toml", TINY_NAV2D);
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    train(&cfg, "run.seeds=[5]", &[], &a);
    let from = run_dirs(&a).pop().unwrap();
    // another seed, another run: its first evaluation, before any step, is the saved policy's
    train(&cfg, "run.seeds=[9]", &["--init-from", from.to_str().unwrap()], &b);
    let started = run_dirs(&b).pop().unwrap();
    let first = rows(&started.join("eval.csv")).remove(0);
    let saved = rows(&from.join("eval.csv")).pop().unwrap();
    assert_eq!(first["step"], "0");
    assert_eq!(first["true_episode_reward"], saved["true_episode_reward"]);
    let config = std::fs::read_to_string(started.join("config.toml")).unwrap();
    assert!(config.contains(&format!("init_from = \"{}\"", from.canonicalize().unwrap().display())), "{config}");

    // networks of other shapes are refused before any run directory is made, naming the tensor
    let c = tmp.path().join("c");
    let (ok, _, err) = run(&[
        "train",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        c.to_str().unwrap(),
        "--set",
        "sac.hidden_dim=64",
        "--init-from",
        from.to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(err.contains("actor.layers.0.weight") && err.contains("agent.safetensors"), "{err}");
    assert!(!c.exists(), "a refused start leaves no run directory");
    // and SAC's agent has no reward model to give
    let (ok, _, err) = run(&[
        "train",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        c.to_str().unwrap(),
        "--set",
        "run.method=\"pebble\"",
        "--set",
        "query.segment_len=5",
        "--init-from",
        from.to_str().unwrap(),
        "--init-parts",
        "policy,reward",
    ]);
    assert!(!ok && err.contains("has no reward model"), "{err}");
}

#[test]
fn a_truncated_or_damaged_agent_file_is_refused_naming_the_file_and_why() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write(tmp.path(), "c.toml", TINY_NAV2D);
    let out = tmp.path().join("runs");
    train(&cfg, "", &[], &out);
    let dir = run_dirs(&out).pop().unwrap();
    let file = dir.join("agent.safetensors");
    let bytes = std::fs::read(&file).unwrap();
    // cut in half; one bit flipped in a weight; and in the evaluation environments' state (the file's end)
    let weight = bytes.len() - 16 * 3 - 40;
    for (damaged, why) in
        [(bytes[..bytes.len() / 2].to_vec(), "truncated"), (flip(&bytes, weight), "checksum"), (flip(&bytes, bytes.len() - 1), "checksum")]
    {
        std::fs::write(&file, &damaged).unwrap();
        let (ok, _, err) = run(&["eval", dir.to_str().unwrap()]);
        assert!(!ok, "a damaged file was read");
        assert!(err.starts_with("error: ") && err.contains(&file.display().to_string()) && err.contains(why), "`{why}`: {err}");
    }
    let (ok, _, err) = run(&["eval", tmp.path().to_str().unwrap()]);
    assert!(!ok && err.contains("has no saved agent (agent.safetensors)"), "{err}");
}

fn flip(bytes: &[u8], at: usize) -> Vec<u8> {
    let mut b = bytes.to_vec();
    b[at] ^= 0x01;
    b
}

/// A saved nav2d policy called from Python (`qpa.Policy`, the class the `qpa-py` extension exports) on numpy
/// batches: its actions, stepped through nav2d's dynamics written in numpy float32, give the final
/// evaluation's return of `eval.csv`.
#[test]
fn a_saved_policy_called_from_python_on_numpy_observations_replays_the_final_evaluation() {
    use pyo3::prelude::*;
    use pyo3::types::{PyDict, PyModule};

    let tmp = tempfile::tempdir().unwrap();
    let cfg = write(tmp.path(), "c.toml", TINY_NAV2D);
    let out = tmp.path().join("runs");
    train(&cfg, "run.seeds=[4]", &[], &out);
    let dir = run_dirs(&out).pop().unwrap();
    let want: f64 = rows(&dir.join("eval.csv")).pop().unwrap()["true_episode_reward"].parse().unwrap();
    let code = cr#"
import numpy as np
policy = qpa.Policy(path)
assert (policy.obs_dim, policy.act_dim, policy.task, policy.step) == (2, 2, "nav2d", 300), repr(policy)
# nav2d: start (1, 1), goal (10, 10), moves clipped to [-1, 1] and the border to [-10, 10], reward -distance
pos = np.full((2, 2), 1.0, np.float32)
ret = np.zeros(2)
for _ in range(30):
    a = policy(pos / np.float32(10))
    assert a.dtype == np.float32 and a.shape == (2, 2)
    pos = np.clip(pos + np.clip(a, -1, 1), -10, 10).astype(np.float32)
    ret += -np.sqrt(np.square(pos[:, 0] - 10) + np.square(pos[:, 1] - 10))
ret = float(ret.mean())
one = policy(np.array([0.1, 0.1])).shape
sampled = policy(np.zeros((4, 2)), deterministic=False)
spread = float(np.abs(sampled - policy(np.zeros((4, 2)))).max())
try:
    policy(np.zeros((3, 5)))
    refused = ""
except ValueError as e:
    refused = str(e)
"#;
    Python::attach(|py| -> PyResult<()> {
        let m = PyModule::new(py, "qpa")?;
        m.add_class::<qpa_cli::py_policy::Policy>()?;
        let locals = PyDict::new(py);
        locals.set_item("qpa", m)?;
        locals.set_item("path", dir.to_str().unwrap())?;
        py.run(code, None, Some(&locals))?;
        let get = |k: &str| locals.get_item(k).unwrap().expect(k);
        assert_eq!(get("ret").extract::<f64>()?, want, "the final evaluation's return");
        assert_eq!(get("one").extract::<Vec<usize>>()?, vec![2], "one observation, one action");
        assert!(get("spread").extract::<f64>()? > 0.0, "sampled actions differ from the mean");
        let refused: String = get("refused").extract()?;
        assert!(refused.contains("[3, 5]") && refused.contains("takes [n, 2]"), "{refused}");
        Ok(())
    })
    .unwrap();
}
