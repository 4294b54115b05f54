//! The baselines beyond PEBBLE learn the fast task from preferences: PrefPPO (on-policy, 16 environments a
//! run), MRN (bilevel reward updates) and RUNE (ensemble-spread bonus) each reach the nav2d goal with the
//! deterministic policy. A random policy returns ≈ −330 and ends ≈ 12 from the goal; the optimum is −50.9.
//! Thresholds were checked on 8 (PrefPPO) and 12 (MRN, RUNE) seeds: every run ended within 1.1 of the goal
//! with a return above −90.

use burn::tensor::Device;
use qpa_train::{RunSummary, TrainOptions, create_run_dirs};

use crate::util::plans;

/// PEBBLE-scheduled SAC methods at test size: 3000 steps, 40 queries of 10-step segments.
const SMALL_PREF: &str = r#"
[run]
task = "nav2d"
method = "pebble"
seeds = [0, 1]
total_steps = 3000
seed_steps = 300
eval_every = 3000
eval_episodes = 2
[env]
episode_len = 30
[sac]
hidden_dim = 32
hidden_layers = 2
batch_size = 64
actor_lr = 1e-3
critic_lr = 1e-3
alpha_lr = 1e-3
replay_capacity = 10000
[pebble]
unsup_steps = 300
reset_update = 50
[query]
method = "disagreement"
max_feedback = 40
per_session = 5
every = 250
segment_len = 10
buffer_episodes = 100
large_batch = 5
[reward]
ensemble = 3
hidden_dim = 32
hidden_layers = 2
update = 100
[mrn]
num_meta_steps = 25
"#;

fn train(text: &str, sets: &[&str]) -> Vec<RunSummary> {
    let p = plans(text, sets);
    let tmp = tempfile::tempdir().unwrap();
    let dirs = create_run_dirs(tmp.path(), &p).unwrap();
    qpa_train::train_group(&p, &dirs, &Device::flex().autodiff(), &TrainOptions::default()).unwrap()
}

fn assert_reaches_the_goal(out: &[RunSummary]) {
    for s in out {
        let last = s.evals.last().expect("an evaluation at the end");
        assert!(s.error.is_none(), "{:?}", s.error);
        assert!(
            last.final_info[0] < 2.0 && last.true_return > -150.0,
            "seed {}: distance {}, return {}",
            s.seed,
            last.final_info[0],
            last.true_return
        );
    }
}

#[test]
fn prefppo_reaches_the_nav2d_goal_from_60_preferences() {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/nav2d_prefppo.toml")).unwrap();
    let out = train(
        &text,
        &[
            "run.seeds=[0, 3]",
            "run.total_steps=4800",
            "run.eval_every=4800",
            "query.max_feedback=60",
            "query.per_session=10",
            "query.every=480",
            "query.segment_len=10",
            "reward.hidden_dim=32",
            "ppo.hidden_dim=32",
        ],
    );
    assert_eq!(out[0].evals.last().unwrap().step, 4800);
    // the group's timing is PPO's own, as `qpa train` prints it (it used to print 0 steps in 0.0 s)
    let t = &out[0].timing;
    assert_eq!(t.steps, 4800);
    let parts = t.env + t.act + t.updates + t.sessions + t.eval;
    assert!(t.env > 0.0 && t.act > 0.0 && t.updates > 0.0 && t.sessions > 0.0 && t.eval > 0.0, "{t:?}");
    assert!(parts <= t.total && parts > 0.5 * t.total, "the parts cover most of the loop: {t:?}");
    assert_reaches_the_goal(&out);
}

#[test]
fn mrn_reaches_the_nav2d_goal_from_40_preferences() {
    assert_reaches_the_goal(&train(SMALL_PREF, &["run.method=\"mrn\""]));
}

#[test]
fn rune_reaches_the_nav2d_goal_from_40_preferences() {
    assert_reaches_the_goal(&train(SMALL_PREF, &["run.method=\"rune\""]));
}

fn rel_close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * a.abs().max(b.abs()).max(1e-6)
}

/// Seed 2 trained alone and inside a batch of three: the same losses update by update and the same
/// evaluations. MRN's bilevel steps, SURF's unlabelled batches and PrefPPO's rollouts draw only from each run's
/// own streams.
fn alone_equals_in_a_batch(text: &str, sets: &[&str]) {
    let device = Device::flex().autodiff();
    let opts = TrainOptions { trace_losses: true, ..Default::default() };
    let tmp = tempfile::tempdir().unwrap();
    let run = |seeds: &str, dir: &str| {
        let mut all = sets.to_vec();
        all.push(seeds);
        let p = plans(text, &all);
        let dirs = create_run_dirs(&tmp.path().join(dir), &p).unwrap();
        qpa_train::train_group(&p, &dirs, &device, &opts).unwrap()
    };
    let alone = run("run.seeds=[2]", "alone").remove(0);
    let batch = run("run.seeds=[0, 1, 2]", "batch");
    let inside = batch.iter().find(|s| s.seed == 2).unwrap();
    assert!(!alone.loss_trace.is_empty());
    assert_eq!(alone.loss_trace.len(), inside.loss_trace.len());
    for (u, (x, y)) in alone.loss_trace.iter().zip(&inside.loss_trace).enumerate() {
        for k in 0..2 {
            assert!(rel_close(x[k] as f64, y[k] as f64, 1e-4), "update {u} loss {k}: {} vs {}", x[k], y[k]);
        }
    }
    for (x, y) in alone.evals.iter().zip(&inside.evals) {
        assert!(rel_close(x.true_return, y.true_return, 1e-4), "{} vs {}", x.true_return, y.true_return);
    }
    assert_ne!(batch[0].loss_trace.last(), inside.loss_trace.last(), "different seeds are different runs");
}

#[test]
fn prefppo_and_mrn_runs_train_the_same_alone_and_in_a_batch() {
    let ppo = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/nav2d_prefppo.toml")).unwrap();
    alone_equals_in_a_batch(
        &ppo,
        &[
            "run.envs_per_run=4",
            "run.total_steps=960",
            "run.eval_every=480",
            "ppo.n_steps=60",
            "ppo.unsup_steps=240",
            "ppo.n_epochs=2",
            "ppo.unsup_epochs=2",
            "query.every=240",
            "query.max_feedback=4",
            "ppo.hidden_dim=16",
            "reward.hidden_dim=16",
        ],
    );
    // two sessions (601, 851) and bilevel steps every 25 steps between them
    alone_equals_in_a_batch(SMALL_PREF, &["run.method=\"mrn\"", "run.total_steps=1000", "run.eval_every=1000", "sac.hidden_dim=16"]);
}

#[test]
fn surf_runs_train_the_same_alone_and_in_a_batch() {
    // two sessions; every reward iteration walks each member's permutation of the run's unlabelled pool
    alone_equals_in_a_batch(
        SMALL_PREF,
        &[
            "run.method=\"surf\"",
            "run.total_steps=1000",
            "run.eval_every=1000",
            "sac.hidden_dim=16",
            "surf.stored_len=12",
            "surf.crop_min=9",
            "surf.crop_max=11",
            "surf.inv_label_ratio=10",
            "reward.batch_size=16",
            "reward.update=20",
        ],
    );
}
