//! The loops' per-run draws from their random streams: policy noise and the seed steps' uniform actions,
//! each run's values from its own generator, run-major.

use rand::Rng as _;
use rand_distr::{Distribution, StandardNormal};

use qpa_core::rng::Rng;

/// Values a run draws at least, where [`normals`] draws the runs on several threads (below it one thread is
/// quicker than handing the work out).
const PARALLEL_PER_RUN: usize = 2048;

/// `per_run` standard-normal values for each run, run-major. Each run's values come from its own generator in
/// the same order whichever thread draws them; a minibatch's policy noise (2 x 1,024 x 6 values a run) is drawn
/// on several threads: one thread took ~1–2 ms for 15 runs, while the device waited for the update it feeds.
pub fn normals(rngs: &mut [Rng], per_run: usize) -> Vec<f32> {
    let mut out = vec![0f32; rngs.len() * per_run];
    let draw = |(chunk, rng): (&mut [f32], &mut Rng)| chunk.iter_mut().for_each(|x| *x = StandardNormal.sample(rng));
    if per_run >= PARALLEL_PER_RUN && rngs.len() > 1 {
        use rayon::prelude::*;
        out.par_chunks_mut(per_run).zip(rngs.par_iter_mut()).for_each(draw);
    } else if per_run > 0 {
        out.chunks_mut(per_run).zip(rngs.iter_mut()).for_each(draw);
    }
    out
}

/// `per_run` uniform values in [-1, 1] for each run, run-major.
pub fn uniform_actions(rngs: &mut [Rng], per_run: usize) -> Vec<f32> {
    rngs.iter_mut().flat_map(|rng| (0..per_run).map(|_| rng.random_range(-1.0f32..=1.0)).collect::<Vec<_>>()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use qpa_core::rng::{Stream, stream};

    fn serial(rngs: &mut [Rng], per_run: usize) -> Vec<f32> {
        rngs.iter_mut().flat_map(|rng| (0..per_run).map(|_| StandardNormal.sample(rng)).collect::<Vec<f32>>()).collect()
    }

    #[test]
    fn normals_drawn_on_several_threads_are_each_runs_own_draws_in_order() {
        for per_run in [0, 6, PARALLEL_PER_RUN, 6 * 1024] {
            let mut a: Vec<Rng> = (0..15).map(|s| stream(s, Stream::Replay, 0)).collect();
            let mut b = a.clone();
            assert_eq!(normals(&mut a, per_run), serial(&mut b, per_run), "per_run {per_run}");
            // and the generators are left where the serial draws leave them
            assert_eq!(normals(&mut a, 3), serial(&mut b, 3));
        }
    }
}
