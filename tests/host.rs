//! The host backend: Gymnasium and MetaWorld environments in worker processes. Cross-checks against the
//! same environments stepped directly by gymnasium/metaworld in a Python process of their own, and the
//! failure paths (a worker that raises, dies, hangs or is killed). Needs what `tests/run.sh` sets up: the
//! main venv with gymnasium (`PYO3_PYTHON`) and the MetaWorld venv (`host_env/setup_metaworld.sh`).

use std::io::Write;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use burn::tensor::Device;
use qpa_env::BatchEnv;
use qpa_env::host::{HostOptions, HostPool, HostTask};
use qpa_train::{TrainOptions, create_run_dirs, train_group};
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
    let actions = wavy_actions(steps, n, 1);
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

/// Step `a` and `b` with the same actions and assert the same results, bit for bit.
fn assert_same_steps(a: &mut dyn BatchEnv, b: &mut dyn BatchEnv, actions: &[Vec<f32>]) {
    for (t, act) in actions.iter().enumerate() {
        let (x, y) = (a.step(act).unwrap(), b.step(act).unwrap());
        assert_eq!(x.next_obs, y.next_obs, "next_obs at step {t}");
        assert_eq!(x.obs, y.obs, "obs at step {t}");
        assert_eq!(x.reward, y.reward, "reward at step {t}");
        assert_eq!((&x.terminated, &x.truncated, &x.info), (&y.terminated, &y.truncated, &y.info), "flags at step {t}");
    }
}

/// `steps` rows of `n × act` actions in [-1, 1], the same for every call.
fn wavy_actions(steps: usize, n: usize, act: usize) -> Vec<Vec<f32>> {
    (0..steps).map(|t| (0..n * act).map(|i| ((t * n * act + i) as f32 * 0.37).sin()).collect()).collect()
}

/// Save a pool of `workers` mid-episode, step it on, and restore the state into a pool of another worker
/// count made from other seeds: the restored one must step exactly as the saved one did.
fn assert_restores_exactly(task: &str, opts: &HostOptions, episode_len: usize, before: usize, after: usize) {
    let seeds = [5u64, 6, 7];
    let mut saved = HostPool::new(task, opts, &seeds, episode_len, ROOT).unwrap();
    let act = saved.spec().act_dim;
    let actions = wavy_actions(before + after, seeds.len(), act);
    saved.reset();
    for a in &actions[..before] {
        saved.step(a).unwrap();
    }
    let state = saved.save_state().unwrap();
    let other = HostOptions { workers: if opts.workers == 1 { 3 } else { 1 }, ..opts.clone() };
    let mut restored = HostPool::new(task, &other, &[90, 91, 92], episode_len, ROOT).unwrap();
    restored.reset();
    restored.step(&actions[0]).unwrap(); // somewhere else in its own episodes first
    restored.load_state(&state).unwrap();
    assert_same_steps(&mut saved, &mut restored, &actions[before..]);
}

#[test]
fn a_gymnasium_pool_restored_from_its_saved_state_steps_exactly_as_the_saved_one() {
    // 23-step episodes: 40 steps after the save cross a reset, whose draw comes from the saved RNG
    assert_restores_exactly("gym", &gym("Pendulum-v1", json!({ "g": 9.5 }), 2), 23, 11, 40);
}

#[test]
fn a_metaworld_pool_restored_from_its_saved_state_steps_exactly_as_the_saved_one() {
    // MetaWorld moves the door and lock in its model at every reset and its solver warm-starts: both are in
    // the state; 60-step episodes, so the 100 steps after the save cross a reset to a new random goal
    let opts = HostOptions { workers: 1, ..HostOptions::default() };
    assert_restores_exactly("metaworld_door-unlock", &opts, 60, 45, 100);
}

/// A MetaWorld env saved and restored in float64, as the worker does it, against the env it was saved from:
/// the pool's float32 observations can hide a last-bit difference that the float64 rewards show.
const METAWORLD_RESTORE_F64: &str = r#"
import json, sys
import numpy as np
from host_env.worker import make_env
cfg = json.load(sys.stdin)
saved = make_env("metaworld", cfg["id"], {}, cfg["seed"], 200)
saved.reset()
actions = np.random.default_rng(0).uniform(-1, 1, size=(cfg["before"] + cfg["after"], saved.act_dim)).astype(np.float32)
def step(env, a):
    o, r, term, trunc, _ = env.step(a)
    if term or trunc:
        o = env.reset()
    return o, r
for a in actions[: cfg["before"]]:
    step(saved, a)
state = saved.get_state()
restored = make_env("metaworld", cfg["id"], {}, cfg["seed"] + 1, 200)
restored.reset()
restored.set_state(state)
first_difference = None
for t, a in enumerate(actions[cfg["before"] :]):
    (o1, r1), (o2, r2) = step(saved, a), step(restored, a)
    if first_difference is None and (r1 != r2 or not np.array_equal(o1, o2)):
        first_difference = t
print(json.dumps({"first_difference": first_difference, "state_bytes": len(state["env"])}))
"#;

#[test]
fn a_restored_metaworld_env_matches_the_saved_one_to_the_last_bit_of_its_float64_rewards() {
    // the solver's warm start is what float32 hides: mj_forward after mj_setState moves it by ~1e-14, and
    // without putting it back this run's rewards part at step 18
    let opts = HostOptions::default();
    let python = HostTask::resolve("metaworld_door-unlock", &opts).unwrap().python(&opts);
    let out = python_json(&python, METAWORLD_RESTORE_F64, &json!({ "id": "door-unlock-v3", "seed": 7, "before": 150, "after": 400 }));
    assert_eq!(out["first_difference"], Value::Null, "{out}");
    assert!(out["state_bytes"].as_u64().unwrap() < 100_000, "the model and data are saved apart, not pickled whole: {out}");
}

#[test]
fn a_host_state_of_another_task_or_size_is_refused_by_what_it_was_saved_for() {
    let mut a = HostPool::new("gym", &gym("Pendulum-v1", json!({}), 1), &[1, 2], 50, ROOT).unwrap();
    a.reset();
    let state = a.save_state().unwrap();
    let mut b = HostPool::new("gym", &gym("Pendulum-v1", json!({ "g": 3.0 }), 1), &[1, 2], 50, ROOT).unwrap();
    let e = b.load_state(&state).unwrap_err().to_string();
    assert!(e.starts_with("environment state: saved for the host environments") && e.contains(r#""g":3.0"#), "{e}");
    let mut c = HostPool::new("gym", &gym("Pendulum-v1", json!({}), 1), &[1, 2, 3], 50, ROOT).unwrap();
    assert!(c.load_state(&state).unwrap_err().to_string().contains(r#""envs":2"#));
    assert!(c.load_state(b"not json").unwrap_err().to_string().starts_with("environment state: not a host pool's state"));
    c.reset();
    c.step(&[0.0; 3]).expect("a refused state leaves the pool as it was");
}

#[test]
fn an_environment_pickle_cannot_save_is_refused_with_the_reason_and_the_pool_steps_on() {
    let opts = gym("host_env.testing:Faulty-v0", json!({ "mode": "unpicklable" }), 1);
    let mut env = HostPool::new("gym", &opts, &[1, 2], 50, ROOT).unwrap();
    env.reset();
    let e = env.save_state().unwrap_err().to_string();
    assert!(e.starts_with("gymnasium `host_env.testing:Faulty-v0` (task gym) cannot be checkpointed: TypeError:"), "{e}");
    env.step(&[0.5; 2]).expect("the pool goes on stepping");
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
