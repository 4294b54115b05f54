//! A run trained alone and the same run trained inside a batch give the same losses and returns.

use burn::tensor::Device;
use qpa_train::{TrainOptions, create_run_dirs, train_group};

use crate::util::{TINY_NAV2D, plans};

fn rel_close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * a.abs().max(b.abs()).max(1e-8)
}

#[test]
fn run_alone_equals_run_in_a_batch_of_eight() {
    let device = Device::flex().autodiff();
    let opts = TrainOptions { trace_losses: true, ..Default::default() };
    let tmp = tempfile::tempdir().unwrap();

    let alone = plans(TINY_NAV2D, &["run.seeds=[3]"]);
    let dirs = create_run_dirs(&tmp.path().join("alone"), &alone).unwrap();
    let alone = train_group(&alone, &dirs, &device, &opts).unwrap().remove(0);

    let batch = plans(TINY_NAV2D, &["run.seeds=[0, 1, 2, 3, 4, 5, 6, 7]"]);
    let dirs = create_run_dirs(&tmp.path().join("batch"), &batch).unwrap();
    let batch = train_group(&batch, &dirs, &device, &opts).unwrap();
    let inside = batch.iter().find(|s| s.seed == 3).unwrap();

    // B-Pref's order, update then environment step: one update at each of steps 101..299 of the 300 (once
    // more than the 100 seed transitions are stored), none after the last transition
    assert_eq!(alone.loss_trace.len(), 199, "one update per step after the 100 seed steps, before the step");
    assert_eq!(alone.loss_trace.len(), inside.loss_trace.len());
    for (u, (x, y)) in alone.loss_trace.iter().zip(&inside.loss_trace).enumerate() {
        for k in 0..2 {
            assert!(rel_close(x[k] as f64, y[k] as f64, 1e-5), "update {u} loss {k}: {} vs {}", x[k], y[k]);
        }
    }
    assert_eq!(alone.evals.len(), inside.evals.len());
    for (x, y) in alone.evals.iter().zip(&inside.evals) {
        assert!(rel_close(x.true_return, y.true_return, 1e-5), "{} vs {}", x.true_return, y.true_return);
    }
    // Different seeds really are different runs.
    let other = batch.iter().find(|s| s.seed == 4).unwrap();
    assert_ne!(other.loss_trace[10], inside.loss_trace[10]);
}

#[test]
fn a_diverging_run_stops_alone_and_leaves_its_batch_untouched() {
    let device = Device::flex().autodiff();
    let tmp = tempfile::tempdir().unwrap();
    let runs = plans(TINY_NAV2D, &["run.seeds=[0, 1, 2]"]);
    let clean_dirs = create_run_dirs(&tmp.path().join("clean"), &runs).unwrap();
    let clean = train_group(&runs, &clean_dirs, &device, &TrainOptions { trace_losses: true, ..Default::default() }).unwrap();
    let dirs = create_run_dirs(&tmp.path().join("poisoned"), &runs).unwrap();
    let opts = TrainOptions { trace_losses: true, poison: Some((1, 200)), ..Default::default() };
    let hit = train_group(&runs, &dirs, &device, &opts).unwrap();

    let err = hit[1].error.as_deref().expect("run 1 stops");
    // its actor's first NaN action (step 201) stops it, before its losses are read at the episode's end (210)
    assert!(err.contains("seed 1") && err.contains("non-finite action at step 201"), "{err}");
    assert_eq!(std::fs::read_to_string(dirs[1].join("error.txt")).unwrap().trim(), err);
    // its logs end where it stopped: episodes up to step 180 and the evaluation at 150
    let train = std::fs::read_to_string(dirs[1].join("train.csv")).unwrap();
    assert_eq!(train.lines().last().unwrap().split(',').nth(1), Some("180"));
    assert_eq!(hit[1].evals.len(), 1);
    for r in [0, 2] {
        assert!(hit[r].error.is_none());
        assert_eq!(hit[r].loss_trace, clean[r].loss_trace, "run {r}'s updates are bit-identical to a clean batch");
        assert_eq!(hit[r].evals, clean[r].evals);
    }
}
