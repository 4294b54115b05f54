//! Parameter initialisation done on the host with each run's own generator, so a run's initial weights do
//! not depend on which batch it trains in or on the device. Matches the reference (pytorch_sac's
//! `weight_init`): orthogonal weights with gain 1, zero biases; PyTorch's default (Kaiming-uniform weight,
//! uniform bias in ±1/√fan_in) for the reward models.

use rand::Rng as _;
use rand_distr::{Distribution, StandardNormal};

use qpa_core::rng::Rng;

/// A `[fan_in, fan_out]` matrix (row-major) with orthonormal rows or columns, whichever are fewer.
/// Gram–Schmidt on a Gaussian matrix, with the sign fix that makes the result uniform (Haar).
pub fn orthogonal(fan_in: usize, fan_out: usize, rng: &mut Rng) -> Vec<f32> {
    // Orthonormalise the `k` longer vectors of length `n`: k = min, n = max (vector i at q[i n..(i + 1) n]).
    let (k, n) = (fan_in.min(fan_out), fan_in.max(fan_out));
    let mut q: Vec<f64> = (0..k * n).map(|_| StandardNormal.sample(rng)).collect();
    for i in 0..k {
        let (done, rest) = q.split_at_mut(i * n);
        let qi = &mut rest[..n];
        for qj in done.chunks_exact(n) {
            let dot: f64 = qi.iter().zip(qj).map(|(a, b)| a * b).sum();
            for (a, b) in qi.iter_mut().zip(qj) {
                *a -= dot * b;
            }
        }
        let norm: f64 = qi.iter().map(|v| v * v).sum::<f64>().sqrt();
        for a in qi.iter_mut() {
            *a /= norm;
        }
    }
    let mut w = vec![0f32; fan_in * fan_out];
    for r in 0..fan_in {
        for c in 0..fan_out {
            // Fewer inputs than outputs: rows are orthonormal vectors; otherwise columns are.
            w[r * fan_out + c] = if fan_in <= fan_out { q[r * n + c] } else { q[c * n + r] } as f32;
        }
    }
    w
}

/// `f` of every run's generator, in run order, spread over the machine's cores (each thread takes a
/// contiguous share of the runs). Every generator is advanced exactly as a sequential loop would, so the
/// values do not depend on the thread count.
pub fn per_run<T: Send>(rngs: &mut [Rng], f: impl Fn(&mut Rng) -> T + Sync) -> Vec<T> {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(rngs.len()).max(1);
    per_run_on(threads, rngs, f)
}

fn per_run_on<T: Send>(threads: usize, rngs: &mut [Rng], f: impl Fn(&mut Rng) -> T + Sync) -> Vec<T> {
    if threads <= 1 {
        return rngs.iter_mut().map(f).collect();
    }
    let share = rngs.len().div_ceil(threads);
    let f = &f;
    std::thread::scope(|s| {
        let handles: Vec<_> = rngs.chunks_mut(share).map(|c| s.spawn(move || c.iter_mut().map(f).collect::<Vec<T>>())).collect();
        handles.into_iter().flat_map(|h| h.join().expect("an initialisation thread panicked")).collect()
    })
}

/// PyTorch `nn.Linear` default: weight and bias uniform in ±1/√fan_in. Returns (weight `[in, out]`, bias).
pub fn torch_default(fan_in: usize, fan_out: usize, rng: &mut Rng) -> (Vec<f32>, Vec<f32>) {
    let bound = 1.0 / (fan_in as f32).sqrt();
    let w = (0..fan_in * fan_out).map(|_| rng.random_range(-bound..bound)).collect();
    let b = (0..fan_out).map(|_| rng.random_range(-bound..bound)).collect();
    (w, b)
}

#[cfg(test)]
mod tests {
    use super::*;
    use qpa_core::rng::{Stream, stream};

    fn gram(w: &[f32], fan_in: usize, fan_out: usize, by_rows: bool) -> Vec<f64> {
        let k = if by_rows { fan_in } else { fan_out };
        let mut g = vec![0f64; k * k];
        for i in 0..k {
            for j in 0..k {
                g[i * k + j] = if by_rows {
                    (0..fan_out).map(|c| w[i * fan_out + c] as f64 * w[j * fan_out + c] as f64).sum()
                } else {
                    (0..fan_in).map(|r| w[r * fan_out + i] as f64 * w[r * fan_out + j] as f64).sum()
                };
            }
        }
        g
    }

    #[test]
    fn runs_initialised_on_several_threads_get_the_values_and_generator_states_of_one_thread() {
        let seeds = [3u64, 9, 4, 1, 7];
        let fresh = || seeds.iter().map(|&s| stream(s, Stream::Init, 0)).collect::<Vec<_>>();
        let mut one = fresh();
        let want = per_run_on(1, &mut one, |r| orthogonal(6, 10, r));
        for threads in [2, 3, 5, 8] {
            let mut many = fresh();
            assert_eq!(per_run_on(threads, &mut many, |r| orthogonal(6, 10, r)), want, "{threads} threads");
            // the generators went on exactly as far: the next layer draws the same
            let next = |rs: &mut Vec<Rng>| rs.iter_mut().map(|r| r.random::<u64>()).collect::<Vec<_>>();
            assert_eq!(next(&mut many), next(&mut one.clone()), "{threads} threads");
        }
        // and the runs differ from each other (each its own generator, in run order)
        assert_ne!(want[0], want[1]);
    }

    #[test]
    fn orthogonal_columns_are_orthonormal_when_tall() {
        let w = orthogonal(12, 5, &mut stream(0, Stream::Init, 0));
        let g = gram(&w, 12, 5, false);
        for i in 0..5 {
            for j in 0..5 {
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((g[i * 5 + j] - want).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn orthogonal_rows_are_orthonormal_when_wide() {
        let w = orthogonal(3, 8, &mut stream(1, Stream::Init, 0));
        let g = gram(&w, 3, 8, true);
        for i in 0..3 {
            for j in 0..3 {
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((g[i * 3 + j] - want).abs() < 1e-5);
            }
        }
    }
}
