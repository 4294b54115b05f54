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
    // Orthonormalise the `k` longer vectors of length `n`: k = min, n = max.
    let (k, n) = (fan_in.min(fan_out), fan_in.max(fan_out));
    let mut q: Vec<Vec<f64>> = (0..k)
        .map(|_| (0..n).map(|_| StandardNormal.sample(rng)).collect())
        .collect();
    for i in 0..k {
        for j in 0..i {
            let dot: f64 = (0..n).map(|t| q[i][t] * q[j][t]).sum();
            for t in 0..n {
                q[i][t] -= dot * q[j][t];
            }
        }
        let norm: f64 = q[i].iter().map(|v| v * v).sum::<f64>().sqrt();
        for t in 0..n {
            q[i][t] /= norm;
        }
    }
    let mut w = vec![0f32; fan_in * fan_out];
    for r in 0..fan_in {
        for c in 0..fan_out {
            // Fewer inputs than outputs: rows are orthonormal vectors; otherwise columns are.
            w[r * fan_out + c] = if fan_in <= fan_out { q[r][c] } else { q[c][r] } as f32;
        }
    }
    w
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
