//! PEBBLE's unsupervised-pretraining reward: a particle estimate of state entropy (Liu & Abbeel 2021,
//! APT), the distance from each sampled observation to its k-th nearest neighbour among all of the run's
//! stored observations. As B-Pref does, the sample itself is among the stored ones, so the (k+1)-th
//! smallest distance is taken, and the reward is the raw distance divided by a running standard deviation
//! (no log, no mean subtraction). Unlike B-Pref's `RunningMeanStd`, the running moments here are the
//! correct parallel-variance update (B-Pref adds `batch_count / tot_count` to the mean instead of
//! `delta * batch_count / tot_count`).

use burn::tensor::{Device, Tensor};

use crate::nets::{tensor3, to_vec};

/// Stored observations compared per chunk.
const CHUNK: usize = 4096;

/// k-th nearest-neighbour distance of each of `obs` (`[R, B, o]`) among `full[r]` (`[N_r, o]`): `[R, B]`.
/// Runs may hold different numbers of observations (a diverged environment's transition never enters its
/// run's buffer); a run's missing rows are padded at an infinite distance.
pub fn knn_distance(obs: &[f32], full: &[&[f32]], runs: usize, b: usize, o: usize, k: usize, device: &Device) -> Vec<f32> {
    assert_eq!(full.len(), runs, "one set of stored observations per run");
    let ns: Vec<usize> = full.iter().map(|f| f.len() / o).collect();
    for (r, &nr) in ns.iter().enumerate() {
        assert!(nr > k, "run {r}: need more than k = {k} stored observations, have {nr}");
    }
    let n = ns.iter().copied().max().unwrap_or(0);
    let q = tensor3(obs.to_vec(), [runs, b, o], device); // [R, B, o]
    let q_sq = q.clone().square().sum_dim(2); // [R, B, 1]
    let mut best: Option<Tensor<3>> = None; // [R, B, k+1] smallest distances so far
    let mut at = 0;
    while at < n {
        let c = CHUNK.min(n - at);
        let mut host = Vec::with_capacity(runs * c * o);
        let mut pad = vec![0f32; runs * c]; // +inf where run r has no row `at + j`
        for (r, f) in full.iter().enumerate() {
            let (from, have) = (at.min(ns[r]), ns[r].saturating_sub(at).min(c));
            host.extend_from_slice(&f[from * o..(from + have) * o]);
            host.resize(host.len() + (c - have) * o, 0.0);
            pad[r * c + have..(r + 1) * c].fill(f32::INFINITY);
        }
        let x = tensor3(host, [runs, c, o], device); // [R, c, o]
        let x_sq = x.clone().square().sum_dim(2).swap_dims(1, 2); // [R, 1, c]
        // |q - x|² = |q|² + |x|² - 2 q·x, clamped at 0 against rounding
        let mut d2 = (q_sq.clone() + x_sq - crate::nets::matmul_at(q.clone(), x.swap_dims(1, 2), crate::nets::MatmulPrecision::F32) * 2.0)
            .clamp_min(0.0); // [R, B, c]
        if pad.iter().any(|p| p.is_infinite()) {
            d2 = d2 + tensor3(pad, [runs, 1, c], device);
        }
        let cand = match best.take() {
            Some(prev) => Tensor::cat(vec![prev, d2], 2),
            None => d2,
        };
        let keep = (k + 1).min(cand.dims()[2]);
        best = Some(cand.neg().topk(keep, 2).neg()); // ascending
        at += c;
    }
    let best = best.expect("n > 0");
    to_vec(best.narrow(2, k, 1).sqrt())
}

/// Running standard deviation of a stream of values, one per run (parallel-variance update).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RunningStd {
    mean: Vec<f64>,
    var: Vec<f64>,
    count: Vec<f64>,
}

impl RunningStd {
    pub fn new(runs: usize) -> Self {
        // B-Pref starts its moments with a pseudo-count of 1e-4.
        RunningStd { mean: vec![0.0; runs], var: vec![1.0; runs], count: vec![1e-4; runs] }
    }

    /// Add run `r`'s batch of values.
    pub fn update(&mut self, r: usize, values: &[f32]) {
        let n = values.len() as f64;
        let mean = values.iter().map(|&v| v as f64).sum::<f64>() / n;
        let var = values.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
        let delta = mean - self.mean[r];
        let tot = self.count[r] + n;
        let m2 = self.var[r] * self.count[r] + var * n + delta * delta * self.count[r] * n / tot;
        self.mean[r] += delta * n / tot;
        self.var[r] = m2 / tot;
        self.count[r] = tot;
    }

    pub fn std(&self, r: usize) -> f64 {
        self.var[r].sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn knn_distance_matches_brute_force() {
        let d = Device::flex();
        // one run, 1-D points 0, 1, 3, 7, 8; queries are stored points 3 and 8, k = 2
        let full = [0.0f32, 1.0, 3.0, 7.0, 8.0];
        let got = knn_distance(&[3.0, 8.0], &[&full], 1, 2, 1, 2, &d);
        // from 3: distances 0, 2, 3, 4, 5 -> third smallest 3; from 8: 0, 1, 5, 7, 8 -> 5
        assert!((got[0] - 3.0).abs() < 1e-5 && (got[1] - 5.0).abs() < 1e-5, "{got:?}");
    }

    /// Two runs of 2-D points (`na` and `nb` of them), 3 queries each taken from `a` and from `b[10..16]`,
    /// k = 5: `knn_distance` against a float64 brute force.
    fn check_two_runs_against_brute_force(na: usize, nb: usize) {
        let d = Device::flex();
        let a: Vec<f32> = (0..na * 2).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..nb * 2).map(|i| (i as f32 * 0.11).cos() * 3.0).collect();
        let q: Vec<f32> = [&a[..6], &b[10..16]].concat();
        let got = knn_distance(&q, &[&a, &b], 2, 3, 2, 5, &d);
        for (r, (full, n)) in [(&a, na), (&b, nb)].into_iter().enumerate() {
            for i in 0..3 {
                let (qx, qy) = (q[r * 6 + 2 * i], q[r * 6 + 2 * i + 1]);
                let mut ds: Vec<f64> =
                    (0..n).map(|j| (((full[2 * j] - qx) as f64).powi(2) + ((full[2 * j + 1] - qy) as f64).powi(2)).sqrt()).collect();
                ds.sort_by(f64::total_cmp);
                assert!((got[r * 3 + i] as f64 - ds[5]).abs() < 1e-3, "run {r} query {i}: {} vs {}", got[r * 3 + i], ds[5]);
            }
        }
    }

    #[test]
    fn knn_distance_runs_are_independent_and_chunks_do_not_matter() {
        check_two_runs_against_brute_force(CHUNK + 37, CHUNK + 37);
    }

    #[test]
    fn knn_distance_takes_runs_holding_different_numbers_of_observations() {
        // run 0 crosses a chunk boundary, run 1 ends inside the first chunk (its second chunk is all padding)
        check_two_runs_against_brute_force(CHUNK + 37, 97);
    }

    #[test]
    fn running_std_matches_the_std_of_everything_seen() {
        let mut s = RunningStd::new(1);
        let all: Vec<f32> = (0..300).map(|i| ((i * 7919) % 101) as f32 / 10.0).collect();
        for chunk in all.chunks(64) {
            s.update(0, chunk);
        }
        let mean = all.iter().map(|&v| v as f64).sum::<f64>() / 300.0;
        let std = (all.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / 300.0).sqrt();
        assert!((s.std(0) - std).abs() < 1e-3, "{} vs {std}", s.std(0));
    }
}
