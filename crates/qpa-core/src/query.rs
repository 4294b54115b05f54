//! Query selection: which candidate segment pairs a session asks about.
//!
//! Candidates are drawn uniformly from the query buffer (see `segments.rs`); the scoring schemes rank them
//! by the reward ensemble's predictions, given here as probabilities `P_m[σ1 ≻ σ0]` `[members, n]`
//! computed elsewhere (the learn crate). k-center picks spread-out candidates in the space of their
//! segments' observations (B-Pref's `kcenter_sampling` drops the actions: `sa[:, :, :ds]`), away from what
//! is already labelled (greedy 2-approximation of Sener & Savarese).

use rand::Rng as _;

use crate::rng::Rng;

/// Indices of the `k` largest scores, largest first; ties keep the lower index first.
pub fn top_k(scores: &[f32], k: usize) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..scores.len()).collect();
    idx.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    idx.truncate(k);
    idx
}

/// Ensemble disagreement: std over members (population, as numpy's default) of P[σ1 ≻ σ0], `[n]`.
pub fn disagreement(probs: &[f32], members: usize) -> Vec<f32> {
    let n = probs.len() / members;
    (0..n)
        .map(|i| {
            let mean = (0..members).map(|m| probs[m * n + i] as f64).sum::<f64>() / members as f64;
            let var = (0..members).map(|m| (probs[m * n + i] as f64 - mean).powi(2)).sum::<f64>() / members as f64;
            var.sqrt() as f32
        })
        .collect()
}

/// Mean over members of the entropy of the predicted preference, `[n]` (B-Pref's `p_hat_entropy`).
pub fn entropy(probs: &[f32], members: usize) -> Vec<f32> {
    let n = probs.len() / members;
    let h = |p: f64| {
        let p = p.clamp(1e-12, 1.0 - 1e-12);
        -(p * p.ln() + (1.0 - p) * (1.0 - p).ln())
    };
    (0..n).map(|i| ((0..members).map(|m| h(probs[m * n + i] as f64)).sum::<f64>() / members as f64) as f32).collect()
}

fn row(data: &[f32], f: usize, i: usize) -> &[f32] {
    &data[i * f..(i + 1) * f]
}

/// The observations of segment steps stored as `[.., obs_dim + act_dim]` rows: `[.., obs_dim]` (k-center's
/// features).
pub fn state_features(sa: &[f32], obs_dim: usize, act_dim: usize) -> Vec<f32> {
    sa.chunks_exact(obs_dim + act_dim).flat_map(|step| step[..obs_dim].iter().copied()).collect()
}

/// Greedy k-center: pick `k` of the `n` candidate feature rows (`[n, f]`) one by one, each time the one
/// farthest from everything labelled (`[m, f]`) or already picked. With nothing labelled the first pick is
/// uniform, as in the reference.
pub fn kcenter_greedy(candidates: &[f32], labelled: &[f32], f: usize, k: usize, rng: &mut Rng) -> Vec<usize> {
    let n = candidates.len() / f;
    let m = labelled.len() / f;
    let k = k.min(n);
    let dist = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum::<f64>().sqrt();
    let mut min_d: Vec<f64> =
        (0..n).map(|i| (0..m).map(|j| dist(row(candidates, f, i), row(labelled, f, j))).fold(f64::INFINITY, f64::min)).collect();
    let mut picked = Vec::with_capacity(k);
    for step in 0..k {
        let next = if step == 0 && m == 0 {
            rng.random_range(0..n)
        } else {
            (0..n).filter(|i| !picked.contains(i)).max_by(|&a, &b| min_d[a].total_cmp(&min_d[b]).then(b.cmp(&a))).unwrap()
        };
        picked.push(next);
        for i in 0..n {
            min_d[i] = min_d[i].min(dist(row(candidates, f, i), row(candidates, f, next)));
        }
    }
    picked
}

/// Feedback accounting of one run (B-Pref's `total_feedback` / `labeled_feedback`): a session asks
/// `per_session` queries, fewer at the end so that `total` never exceeds `max`. Skipped queries count
/// towards the budget (they were asked) but not as labelled.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct Budget {
    pub max: u64,
    pub per_session: u64,
    /// Queries asked so far.
    pub total: u64,
    /// Queries answered (not skipped).
    pub labeled: u64,
    /// Answers that differ from the perfectly rational teacher's.
    pub noisy: u64,
    pub sessions: u64,
}

impl Budget {
    pub fn new(max: u64, per_session: u64) -> Self {
        Budget { max, per_session, ..Default::default() }
    }

    /// Queries the next session may ask (0 once spent).
    pub fn next_session(&self) -> u64 {
        self.per_session.min(self.max - self.total)
    }

    pub fn spent(&self) -> bool {
        self.total >= self.max
    }

    /// Account a session that asked `asked` queries, `answered` of them answered, `noisy` of those noisy.
    pub fn record(&mut self, asked: u64, answered: u64, noisy: u64) {
        assert!(self.total + asked <= self.max, "a session may not overspend the budget");
        assert!(answered <= asked && noisy <= answered);
        self.total += asked;
        self.labeled += answered;
        self.noisy += noisy;
        self.sessions += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{Stream, stream};

    #[test]
    fn top_k_takes_the_largest_first() {
        assert_eq!(top_k(&[0.1, 0.9, 0.5, 0.9], 3), vec![1, 3, 2]);
    }

    #[test]
    fn disagreement_is_the_population_std_over_members() {
        // Candidate 0: members agree (0.5, 0.5) -> 0; candidate 1: (0.2, 0.8) -> std 0.3.
        let p = [0.5, 0.2, 0.5, 0.8]; // [members = 2, n = 2]
        let d = disagreement(&p, 2);
        assert!(d[0].abs() < 1e-7 && (d[1] - 0.3).abs() < 1e-6);
    }

    #[test]
    fn entropy_is_largest_for_undecided_predictions() {
        let e = entropy(&[0.5, 0.99], 1);
        assert!((e[0] - std::f32::consts::LN_2).abs() < 1e-6);
        assert!(e[1] < 0.1);
    }

    #[test]
    fn kcenter_picks_far_apart_points_away_from_labelled_ones() {
        // Candidates on a line at 0, 1, 2, 10, 11; labelled point at 0.
        let c = [0.0, 1.0, 2.0, 10.0, 11.0];
        let picks = kcenter_greedy(&c, &[0.0], 1, 2, &mut stream(0, Stream::Feedback, 0));
        // farthest from {0}: 11; then farthest from {0, 11}: 2 (distance 2) beats 10 (distance 1) and 1.
        assert_eq!(picks, vec![4, 2]);
    }

    #[test]
    fn kcenter_features_are_the_observations_alone() {
        // two steps of (obs 2, act 1)
        assert_eq!(state_features(&[1.0, 2.0, 9.0, 3.0, 4.0, 8.0], 2, 1), vec![1.0, 2.0, 3.0, 4.0]);
        // candidates whose observations are 0, 5, 6 but whose actions would make the first the farthest:
        // the picks follow the observations
        let sa = [0.0, 100.0, 5.0, 0.0, 6.0, 0.0];
        let picks = kcenter_greedy(&state_features(&sa, 1, 1), &[0.0], 1, 2, &mut stream(0, Stream::Feedback, 0));
        assert_eq!(picks, vec![2, 1]);
    }

    #[test]
    fn budget_never_exceeds_its_maximum_and_skips_do_not_count_as_labelled() {
        let mut b = Budget::new(25, 10);
        let mut sizes = vec![];
        while !b.spent() {
            let n = b.next_session();
            sizes.push(n);
            b.record(n, n - 1, 0); // one skipped per session
        }
        assert_eq!(sizes, vec![10, 10, 5]);
        assert_eq!((b.total, b.labeled, b.sessions), (25, 22, 3));
        assert_eq!(b.next_session(), 0);
    }

    #[test]
    #[should_panic(expected = "overspend")]
    fn recording_past_the_budget_is_a_broken_invariant() {
        let mut b = Budget::new(5, 10);
        b.record(6, 6, 0);
    }
}
