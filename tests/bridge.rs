//! The Rust–Python bridge: dm_control environments stepped from Rust through `jax_env`, and a short SAC
//! run on walker_walk through it. Needs the Python environment `tests/run.sh` sets up.

use burn::tensor::Device;
use qpa_env::EnvOptions;
use qpa_train::{TrainOptions, create_run_dirs, train_group};

use crate::util::plans;

fn opts(task: &str) -> EnvOptions<'_> {
    EnvOptions {
        task,
        backend: "cpu",
        solver: "fast",
        episode_len: 4,
        threads: 1,
        python_path: concat!(env!("CARGO_MANIFEST_DIR"), "/../.."),
        host: Default::default(),
    }
}

#[test]
fn dm_control_walker_steps_through_the_bridge_with_auto_reset() {
    let mut env = qpa_env::make(&opts("walker_walk"), &[1, 2, 3]).unwrap();
    assert_eq!((env.spec().obs_dim, env.spec().act_dim, env.num_envs()), (24, 6, 3));
    let obs = env.reset();
    assert_eq!(obs.len(), 3 * 24);
    let mut last = None;
    for _ in 0..4 {
        last = Some(env.step(&[0.1; 18]).unwrap());
    }
    let r = last.unwrap();
    assert_eq!(r.truncated, vec![true; 3]);
    assert_eq!(r.terminated, vec![false; 3]);
    assert!(r.reward.iter().all(|x| (0.0..=1.0).contains(x)));
    assert_ne!(r.next_obs, r.obs, "the next observation after a time limit is a fresh episode's");
    assert!(!(0..3).any(|i| r.diverged(i)));
}

#[test]
fn the_warp_backend_steps_walker_through_the_bridge_and_a_wrong_backend_is_named() {
    let mut env = qpa_env::make(&EnvOptions { backend: "warp", episode_len: 3, ..opts("walker_walk") }, &[1, 2]).unwrap();
    assert_eq!((env.spec().obs_dim, env.spec().act_dim, env.num_envs()), (24, 6, 2));
    env.reset();
    let r = (0..3).map(|_| env.step(&[0.1; 12]).unwrap()).last().unwrap();
    assert_eq!(r.truncated, vec![true; 2]);
    assert!(r.reward.iter().all(|x| (0.0..=1.0).contains(x)) && !(0..2).any(|i| r.diverged(i)));
    let states = env.states().expect("warp environments report their physics state").1;
    assert_eq!(states, 9 + 9, "walker's qpos and qvel");
    let e = qpa_env::make(&EnvOptions { backend: "wrap", ..opts("walker_walk") }, &[0]).err().unwrap().to_string();
    assert!(e.contains("env.backend must be one of mjx, warp, cpu for walker_walk, got 'wrap'"), "{e}");
}

#[test]
fn the_cpu_backend_on_two_cores_steps_and_restores_as_one_core_does() {
    // worker processes started from the embedded interpreter (whose sys.executable is not python)
    let two = EnvOptions { threads: 2, ..opts("walker_walk") };
    let seeds = [4, 5, 6];
    let (mut one, mut many) = (qpa_env::make(&opts("walker_walk"), &seeds).unwrap(), qpa_env::make(&two, &seeds).unwrap());
    assert_eq!(one.reset(), many.reset());
    let actions: Vec<Vec<f32>> = (0..12).map(|t| (0..18).map(|i| ((t * 18 + i) as f32 * 0.37).sin()).collect()).collect();
    let same = |a: &qpa_env::StepResult, b: &qpa_env::StepResult| {
        assert_eq!((&a.next_obs, &a.obs, &a.reward, &a.truncated), (&b.next_obs, &b.obs, &b.reward, &b.truncated));
    };
    for a in &actions[..6] {
        same(&one.step(a).unwrap(), &many.step(a).unwrap());
        assert_eq!(one.states().unwrap().0, many.states().unwrap().0, "qpos and qvel");
    }
    // a state saved on two cores continues on one, across the episode ends (every 4 steps)
    let saved = many.save_state().unwrap();
    let mut restored = qpa_env::make(&opts("walker_walk"), &[0, 1, 2]).unwrap();
    restored.reset();
    restored.load_state(&saved).unwrap();
    for a in &actions[6..] {
        let want = many.step(a).unwrap();
        same(&want, &restored.step(a).unwrap());
        same(&want, &one.step(a).unwrap());
    }
}

#[test]
fn a_wrong_action_batch_is_an_error_not_a_crash() {
    let mut env = qpa_env::make(&opts("cheetah_run"), &[0]).unwrap();
    env.reset();
    let e = env.step(&[0.0; 5]).unwrap_err().to_string();
    assert!(e.contains("expected 6"), "{e}");
}

/// walker_walk SAC on the cpu backend, 300 steps of 50-step episodes with tiny networks, and `sets`.
fn small_walker_sac(sets: &[&str]) -> Vec<qpa_core::config::RunPlan> {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/walker_walk_sac.toml")).unwrap();
    let mut all = vec![
        "env.backend=\"cpu\"",
        "env.episode_len=50",
        "run.total_steps=300",
        "run.seed_steps=100",
        "run.eval_every=300",
        "run.eval_episodes=1",
        "sac.hidden_dim=16",
        "sac.batch_size=16",
        "sac.replay_capacity=1000",
    ];
    all.extend_from_slice(sets);
    plans(&text, &all)
}

#[test]
fn sac_trains_on_walker_through_the_cpu_backend() {
    let p = small_walker_sac(&["run.seeds=[0]"]);
    let tmp = tempfile::tempdir().unwrap();
    let dirs = create_run_dirs(tmp.path(), &p).unwrap();
    let out = train_group(&p, &dirs, &Device::flex().autodiff(), &TrainOptions::default()).unwrap();
    let e = out[0].evals.last().unwrap();
    assert_eq!(e.step, 300);
    assert!(e.true_return.is_finite() && e.true_return >= 0.0);
    let train = std::fs::read_to_string(dirs[0].join("train.csv")).unwrap();
    assert_eq!(train.lines().count(), 1 + 6, "six 50-step episodes");
}

#[test]
fn the_environments_stepping_while_the_updates_are_queued_trains_as_stepping_after_them() {
    // (`QPA_ENV_OVERLAP=1`); on one core and on two worker processes, 300 steps crossing six episode ends
    for threads in [1, 2] {
        let threads = format!("env.threads={threads}");
        let p = small_walker_sac(&["run.seeds=[0, 1]", threads.as_str()]);
        let train = |overlap_env: bool| {
            let tmp = tempfile::tempdir().unwrap();
            let dirs = create_run_dirs(tmp.path(), &p).unwrap();
            let opts = TrainOptions { overlap_env, trace_losses: true, ..Default::default() };
            train_group(&p, &dirs, &Device::flex().autodiff(), &opts).unwrap()
        };
        let (after, during) = (train(false), train(true));
        for (a, d) in after.iter().zip(&during) {
            assert_eq!(a.loss_trace.len(), 199, "{threads}");
            assert_eq!(a.loss_trace, d.loss_trace, "{threads}: the losses of run {}", a.seed);
            let returns = |s: &qpa_train::RunSummary| s.evals.iter().map(|e| e.true_return).collect::<Vec<_>>();
            assert_eq!(returns(a), returns(d), "{threads}: the evaluations of run {}", a.seed);
        }
    }
}
