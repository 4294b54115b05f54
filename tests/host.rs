//! The host backend: Gymnasium and MetaWorld environments in worker processes. Cross-checks against the
//! same environments stepped directly by gymnasium/metaworld in a Python process of their own, and the
//! failure paths (a worker that raises, dies, hangs or is killed). Needs what `tests/run.sh` sets up: the
//! main venv with gymnasium (`PYO3_PYTHON`) and the MetaWorld venv (`host_env/setup_metaworld.sh`).

use std::io::Write;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use burn::tensor::Device;
use qpa_cli::train::{TrainOptions, create_run_dirs, train_group};
use qpa_env::BatchEnv;
use qpa_env::host::{HostOptions, HostPool, HostTask};
use serde_json::{Value, json};

use crate::util::{plans, qpa, write};

const ROOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");

/// The interpreter with gymnasium (the main venv `tests/run.sh` exports as PYO3_PYTHON).
fn gym_python() -> String {
    std::env::var("PYO3_PYTHON").unwrap_or_else(|_| "python3".into())
}

fn gym(id: &str, kwargs: Value, workers: usize) -> HostOptions {
    HostOptions { python: gym_python(), gym_id: id.into(), gym_kwargs: kwargs, workers, ..HostOptions::default() }
}

/// Run `script` under `python` with `input` as JSON on stdin; its stdout is JSON.
fn python_json(python: &str, script: &str, input: &Value) -> Value {
    let mut child = Command::new(python)
        .args(["-c", script])
        .env("PYTHONPATH", ROOT)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot run {python}: {e}"));
    child.stdin.take().unwrap().write_all(input.to_string().as_bytes()).unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "reference script failed:\n{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

fn f32s(v: &Value) -> Vec<f32> {
    fn walk(v: &Value, out: &mut Vec<f32>) {
        match v {
            Value::Array(a) => a.iter().for_each(|x| walk(x, out)),
            Value::Bool(b) => out.push(if *b { 1.0 } else { 0.0 }),
            x => out.push(x.as_f64().unwrap() as f32),
        }
    }
    let mut out = vec![];
    walk(v, &mut out);
    out
}

fn flags(v: &[bool]) -> Vec<f32> {
    v.iter().map(|b| if *b { 1.0 } else { 0.0 }).collect()
}

fn reaped(pids: &[u32]) -> bool {
    pids.iter().all(|p| !std::path::Path::new(&format!("/proc/{p}")).exists())
}

/// Gymnasium directly: each env seeded at its first reset, actions mapped from [-1, 1] onto the Box,
/// reset right after an episode ends.
const DIRECT_GYM: &str = r#"
import json, sys
import numpy as np
import gymnasium as gym
cfg = json.load(sys.stdin)
envs = [gym.make(cfg["id"], max_episode_steps=cfg["episode_len"], **cfg["kwargs"]) for _ in cfg["seeds"]]
obs = [e.reset(seed=s)[0].astype(np.float32) for e, s in zip(envs, cfg["seeds"])]
out = {"first": [o.tolist() for o in obs], "steps": []}
for acts in cfg["actions"]:
    rec = {"next_obs": [], "obs": [], "reward": [], "terminated": [], "truncated": []}
    for i, e in enumerate(envs):
        sp = e.action_space
        a = np.asarray(acts[i], dtype=np.float32)
        a = np.clip(sp.low + (a + 1.0) * 0.5 * (sp.high - sp.low), sp.low, sp.high)
        o, r, term, trunc, _ = e.step(a)
        o = o.astype(np.float32)
        rec["next_obs"].append(o.tolist()); rec["reward"].append(float(np.float32(r)))
        rec["terminated"].append(bool(term)); rec["truncated"].append(bool(trunc))
        if term or trunc:
            o = e.reset()[0].astype(np.float32)
        rec["obs"].append(o.tolist())
    out["steps"].append(rec)
print(json.dumps(out))
"#;

#[test]
fn a_gymnasium_env_steps_through_the_pool_exactly_as_stepped_directly() {
    let seeds = [3u64, 1 << 40, 7, 12_345_678_901, 0];
    let (n, steps, ep) = (seeds.len(), 17, 7);
    let opts = gym("Pendulum-v1", json!({ "g": 9.5 }), 2);
    let mut env = HostPool::new("gym", &opts, &seeds, ep, ROOT).unwrap();
    assert_eq!((env.spec().obs_dim, env.spec().act_dim, env.num_envs()), (3, 1, n));
    let first = env.reset();
    let actions: Vec<Vec<f32>> = (0..steps).map(|t| (0..n).map(|i| ((t * n + i) as f32 * 0.37).sin()).collect()).collect();
    let results: Vec<_> = actions.iter().map(|a| env.step(a).unwrap()).collect();

    let input = json!({ "id": "Pendulum-v1", "kwargs": { "g": 9.5 }, "episode_len": ep, "seeds": seeds,
        "actions": actions.iter().map(|a| a.iter().map(|x| vec![*x]).collect::<Vec<_>>()).collect::<Vec<_>>() });
    let direct = python_json(&gym_python(), DIRECT_GYM, &input);
    assert_eq!(first, f32s(&direct["first"]), "first observations");
    for (t, (r, d)) in results.iter().zip(direct["steps"].as_array().unwrap()).enumerate() {
        assert_eq!(r.next_obs, f32s(&d["next_obs"]), "next_obs at step {t}");
        assert_eq!(r.obs, f32s(&d["obs"]), "obs at step {t}");
        assert_eq!(r.reward, f32s(&d["reward"]), "reward at step {t}");
        assert_eq!(flags(&r.truncated), f32s(&d["truncated"]), "truncated at step {t}");
        assert_eq!(flags(&r.terminated), f32s(&d["terminated"]), "terminated at step {t}");
        assert!(r.nan_reset.iter().all(|x| !x));
    }
    // episodes of 7 steps: steps 7 and 14 end them all, and the next observation is a fresh episode's
    assert!(results[6].truncated.iter().all(|x| *x) && results[13].truncated.iter().all(|x| *x));
    assert_ne!(results[6].next_obs, results[6].obs);
}

/// MetaWorld's scripted door-unlock policy on an env made as the worker makes it, recording its actions.
const SCRIPTED_DOOR_UNLOCK: &str = r#"
import json, sys
import numpy as np
from metaworld.env_dict import ALL_V3_ENVIRONMENTS
from metaworld.policies import SawyerDoorUnlockV3Policy
cfg = json.load(sys.stdin)
env = ALL_V3_ENVIRONMENTS["door-unlock-v3"]()
env._freeze_rand_vec = False; env._set_task_called = True; env.seeded_rand_vec = True
env.seed(cfg["seed"])
o, _ = env.reset()
first = o.astype(np.float32).tolist()
policy, actions, success, ret = SawyerDoorUnlockV3Policy(), [], 0.0, 0.0
for _ in range(500):
    a = np.clip(policy.get_action(o), -1, 1).astype(np.float32)
    o, r, term, trunc, info = env.step(a)
    actions.append(a.tolist()); success = max(success, float(info["success"])); ret += float(np.float32(r))
print(json.dumps({"first": first, "actions": actions, "success": success, "return": ret, "last": o.astype(np.float32).tolist()}))
"#;

#[test]
fn metaworld_door_unlock_runs_a_500_step_episode_and_reports_success() {
    let opts = HostOptions::default();
    let python = HostTask::resolve("metaworld_door-unlock", &opts).unwrap().python(&opts);
    let seed = 11u64;
    let scripted = python_json(&python, SCRIPTED_DOOR_UNLOCK, &json!({ "seed": seed }));
    assert_eq!(scripted["success"].as_f64(), Some(1.0), "the scripted policy unlocks the door");

    // env 0 replays the scripted actions, env 1 (another seed) stands still
    let mut env = qpa_env::make(
        &qpa_env::EnvOptions {
            task: "metaworld_door-unlock",
            backend: "host",
            solver: "fast",
            episode_len: 500,
            threads: 1,
            python_path: ROOT,
            host: opts,
        },
        &[seed, 12],
    )
    .unwrap();
    assert_eq!((env.spec().obs_dim, env.spec().act_dim), (39, 4));
    assert_eq!(env.spec().info_names, vec!["success"]);
    assert_eq!(env.spec().eval_columns(), vec!["success_rate"]);
    let first = env.reset();
    assert_eq!(first[..39], f32s(&scripted["first"])[..], "same seed, same randomised start");
    let (mut ret, mut last) = (0.0f64, None);
    for (t, a) in scripted["actions"].as_array().unwrap().iter().enumerate() {
        let mut actions = f32s(a);
        actions.extend([0.0; 4]);
        let r = env.step(&actions).unwrap();
        ret += r.reward[0] as f64;
        assert_eq!(r.truncated, vec![t == 499; 2], "500-step episodes (step {t})");
        assert!(r.info.iter().all(|s| *s == 0.0 || *s == 1.0));
        last = Some(r);
    }
    let last = last.unwrap();
    assert_eq!(last.info, vec![1.0, 0.0], "success: env 0 unlocked the door at some step, env 1 never did");
    assert_eq!(last.next_obs[..39], f32s(&scripted["last"])[..]);
    assert!((ret - scripted["return"].as_f64().unwrap()).abs() < 1e-3 * ret.abs().max(1.0), "return {ret} vs {}", scripted["return"]);
    assert_ne!(last.obs[..39], first[..39], "the next episode starts from a new random state");
    assert_eq!(env.spec().eval_values(&[0.5]), vec![50.0], "success_rate is in percent, as B-Pref logs it");
}

#[test]
fn a_killed_worker_ends_the_run_with_a_clear_error_and_no_zombies() {
    let mut env = HostPool::new("gym", &gym("Pendulum-v1", json!({}), 2), &[1, 2, 3, 4], 200, ROOT).unwrap();
    env.reset();
    env.step(&[0.0; 4]).unwrap();
    let pids = env.worker_pids();
    assert_eq!(pids.len(), 2);
    let killed = Command::new("kill").args(["-9", &pids[1].to_string()]).status().unwrap();
    assert!(killed.success());
    let t0 = Instant::now();
    let e = env.step(&[0.0; 4]).unwrap_err().to_string();
    assert!(t0.elapsed() < Duration::from_secs(10));
    assert!(e.starts_with("host worker 1 (envs 2..4 of gymnasium `Pendulum-v1`, task gym) was killed by signal 9 (SIGKILL)"), "{e}");
    assert!(reaped(&pids), "every worker is reaped once the pool has failed");
    assert_eq!(env.step(&[0.0; 4]).unwrap_err().to_string(), e, "a failed pool keeps failing with the same error");
}

fn faulty(mode: &str, fail_at: u64, timeout_s: f64) -> HostOptions {
    let mut o = gym("host_env.testing:Faulty-v0", json!({ "fail_at": fail_at, "mode": mode }), 1);
    o.timeout = Duration::from_secs_f64(timeout_s);
    o
}

#[test]
fn a_raising_worker_ends_the_run_with_its_traceback() {
    let mut env = HostPool::new("gym", &faulty("raise", 3, 60.0), &[5, 6], 100, ROOT).unwrap();
    env.reset();
    env.step(&[0.1, 0.2]).unwrap();
    env.step(&[0.1, 0.2]).unwrap();
    let pids = env.worker_pids();
    let e = env.step(&[0.1, 0.2]).unwrap_err().to_string();
    assert!(e.starts_with("host worker 0 (envs 0..2 of gymnasium `host_env.testing:Faulty-v0`, task gym) raised:"), "{e}");
    assert!(e.contains("Traceback (most recent call last)") && e.contains("RuntimeError: injected fault at step 3"), "{e}");
    assert!(e.contains("during `step`"), "{e}");
    assert!(reaped(&pids));
}

#[test]
fn a_worker_that_exits_is_reported_with_its_status() {
    let mut env = HostPool::new("gym", &faulty("exit", 1, 60.0), &[5], 100, ROOT).unwrap();
    env.reset();
    let e = env.step(&[0.0]).unwrap_err().to_string();
    assert!(e.contains("host worker 0") && e.contains("exited with status 3 during `step`"), "{e}");
}

#[test]
fn a_hung_worker_is_killed_after_the_timeout_and_its_stack_reported() {
    let mut env = HostPool::new("gym", &faulty("hang", 2, 2.0), &[5, 6], 100, ROOT).unwrap();
    env.reset();
    env.step(&[0.0, 0.0]).unwrap();
    let pids = env.worker_pids();
    let t0 = Instant::now();
    let e = env.step(&[0.0, 0.0]).unwrap_err().to_string();
    let waited = t0.elapsed();
    assert!(waited >= Duration::from_secs(2) && waited < Duration::from_secs(8), "{waited:?}");
    assert!(e.contains("did not answer within 2.000 s (env.worker_timeout) and was killed during `step`"), "{e}");
    assert!(e.contains("testing.py") && e.contains("_fault"), "the stack of the hung worker: {e}");
    assert!(reaped(&pids));
}

#[test]
fn an_unknown_gymnasium_id_fails_at_start_with_the_error_of_gymnasium() {
    let e = HostPool::new("gym", &gym("NoSuchEnv-v9", json!({}), 1), &[0], 10, ROOT).err().unwrap().to_string();
    assert!(e.contains("NoSuchEnv") && e.contains("during `start`") && e.contains("Traceback"), "{e}");
}

#[test]
fn a_worker_failure_stops_qpa_train_and_keeps_what_was_logged() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = format!(
        r#"
[run]
task = "gym"
seeds = [0]
total_steps = 200
seed_steps = 100
eval_every = 20
eval_episodes = 1
[env]
episode_len = 10
python = "{}"
gym_id = "host_env.testing:Faulty-v0"
gym_kwargs = {{ fail_at = 45, mode = "raise" }}
[sac]
hidden_dim = 8
batch_size = 8
replay_capacity = 1000
"#,
        gym_python()
    );
    let path = write(tmp.path(), "faulty.toml", &cfg);
    let out =
        Command::new(qpa()).args(["train", "--quiet", "--config"]).arg(&path).arg("--out").arg(tmp.path().join("runs")).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("RuntimeError: injected fault at step 45") && stderr.contains("host_env.testing:Faulty-v0"), "{stderr}");
    let dir = tmp.path().join("runs/gym_host_env.testing_Faulty-v0__sac__0__0");
    let train = std::fs::read_to_string(dir.join("train.csv")).unwrap();
    assert_eq!(train.lines().count(), 1 + 4, "the four episodes before the fault are logged:\n{train}");
    let eval = std::fs::read_to_string(dir.join("eval.csv")).unwrap();
    assert_eq!(eval.lines().count(), 1 + 2, "evaluations at steps 20 and 40:\n{eval}");
    assert!(std::fs::read_to_string(dir.join("error.txt")).unwrap().contains("injected fault at step 45"));
}

#[test]
fn metaworld_evaluation_writes_the_success_rate() {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/metaworld_door-unlock_sac.toml")).unwrap();
    let p = plans(
        &text,
        &[
            "run.seeds=[0]",
            "run.total_steps=500",
            "run.seed_steps=500",
            "run.eval_every=500",
            "run.eval_episodes=2",
            "sac.hidden_dim=16",
            "sac.batch_size=16",
            "sac.replay_capacity=1000",
            "env.workers=1",
        ],
    );
    let tmp = tempfile::tempdir().unwrap();
    let dirs = create_run_dirs(tmp.path(), &p).unwrap();
    let out = train_group(&p, &dirs, &Device::flex().autodiff(), &TrainOptions::default()).unwrap();
    let e = out[0].evals.last().unwrap();
    assert_eq!(e.step, 500);
    let eval = std::fs::read_to_string(dirs[0].join("eval.csv")).unwrap();
    let mut lines = eval.lines();
    assert!(lines.next().unwrap().ends_with(",success_rate"), "{eval}");
    let rate: f64 = lines.next().unwrap().rsplit(',').next().unwrap().parse().unwrap();
    assert!([0.0, 50.0, 100.0].contains(&rate), "two episodes give 0, 50 or 100 percent: {rate}");
    assert!(e.true_return > 0.0, "MetaWorld rewards are in [0, 10]: {}", e.true_return);
}
