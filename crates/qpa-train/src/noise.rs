//! The loops' per-run draws from their random streams: policy noise and the seed steps' uniform actions,
//! each run's values from its own generator, run-major.

use rand::Rng as _;
use rand_distr::{Distribution, StandardNormal};

use qpa_core::rng::Rng;

/// `per_run` standard-normal values for each run, run-major.
pub fn normals(rngs: &mut [Rng], per_run: usize) -> Vec<f32> {
    rngs.iter_mut().flat_map(|rng| (0..per_run).map(|_| StandardNormal.sample(rng)).collect::<Vec<f32>>()).collect()
}

/// `per_run` uniform values in [-1, 1] for each run, run-major.
pub fn uniform_actions(rngs: &mut [Rng], per_run: usize) -> Vec<f32> {
    rngs.iter_mut().flat_map(|rng| (0..per_run).map(|_| rng.random_range(-1.0f32..=1.0)).collect::<Vec<_>>()).collect()
}
