//! A run trained alone and the same run trained inside a batch give the same losses and returns.

use burn::tensor::Device;
use qpa_cli::train::{TrainOptions, create_run_dirs, train_group};

use crate::util::{TINY_NAV2D, plans};

fn rel_close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * a.abs().max(b.abs()).max(1e-8)
}

#[test]
fn run_alone_equals_run_in_a_batch_of_eight() {
    let device = Device::flex().autodiff();
    let opts = TrainOptions { progress: false, trace_losses: true };
    let tmp = tempfile::tempdir().unwrap();

    let alone = plans(TINY_NAV2D, &["run.seeds=[3]"]);
    let dirs = create_run_dirs(&tmp.path().join("alone"), &alone).unwrap();
    let alone = train_group(&alone, &dirs, &device, &opts).unwrap().remove(0);

    let batch = plans(TINY_NAV2D, &["run.seeds=[0, 1, 2, 3, 4, 5, 6, 7]"]);
    let dirs = create_run_dirs(&tmp.path().join("batch"), &batch).unwrap();
    let batch = train_group(&batch, &dirs, &device, &opts).unwrap();
    let inside = batch.iter().find(|s| s.seed == 3).unwrap();

    assert_eq!(alone.loss_trace.len(), 200, "one update per step after the 100 seed steps");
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
