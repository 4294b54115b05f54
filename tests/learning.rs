//! SAC learns the fast task: on nav2d the deterministic policy ends its episodes at the goal.

use burn::tensor::Device;
use qpa_train::{TrainOptions, create_run_dirs, train_group};

use crate::util::plans;

#[test]
fn sac_reaches_the_nav2d_goal_within_4000_steps() {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/nav2d_sac.toml")).unwrap();
    let runs = plans(&text, &["run.seeds=[11]", "run.total_steps=4000", "run.eval_every=4000"]);
    let tmp = tempfile::tempdir().unwrap();
    let dirs = create_run_dirs(tmp.path(), &runs).unwrap();
    let out = train_group(&runs, &dirs, &Device::flex().autodiff(), &TrainOptions::default()).unwrap();
    let last = out[0].evals.last().unwrap();
    // Optimal return is -36·√2 ≈ -50.9 (nine diagonal moves, then staying); a random policy scores ≈ -330.
    assert!(last.final_info[0] < 1.0, "final distance {}", last.final_info[0]);
    assert!(last.true_return > -70.0, "return {}", last.true_return);
}

#[test]
fn sac_with_f16_matmul_operands_still_reaches_the_nav2d_goal() {
    // Its own process: the matmul precision is process-wide. f16 operands, f32 master weights and
    // accumulation, the loss scaled by 2^10 (the GPU sweeps' setting); on the CPU the operands are rounded.
    let tmp = tempfile::tempdir().unwrap();
    let cfg = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/nav2d_sac.toml");
    let out = std::process::Command::new(crate::util::qpa())
        .args(["train", "--quiet", "--matmul-precision", "f16", "--config", cfg])
        .args(["--set", "run.seeds=[11]", "--set", "run.total_steps=4000", "--set", "run.eval_every=4000", "--out"])
        .arg(tmp.path())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let eval = std::fs::read_to_string(tmp.path().join("nav2d__sac__0__11/eval.csv")).unwrap();
    let header: Vec<&str> = eval.lines().next().unwrap().split(',').collect();
    let last: Vec<f64> = eval.lines().last().unwrap().split(',').map(|x| x.parse().unwrap()).collect();
    let col = |name: &str| last[header.iter().position(|h| *h == name).unwrap()];
    assert_eq!(col("step"), 4000.0);
    assert!(col("final_distance") < 1.0, "final distance {}", col("final_distance"));
    assert!(col("true_episode_reward") > -70.0, "return {}", col("true_episode_reward"));
}
