//! SAC learns the fast task: on nav2d the deterministic policy ends its episodes at the goal.

use burn::tensor::Device;
use qpa_cli::train::{TrainOptions, create_run_dirs, train_group};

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
