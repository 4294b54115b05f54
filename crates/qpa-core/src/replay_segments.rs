//! Segments cut from a run's replay buffer, each inside one episode, and how well a reward ranks segment
//! pairs against their true returns: the learned reward's diagnostic (`reward.diagnostic_pairs`).
//!
//! The replay buffer keeps every transition with its run-local episode id, so episodes are found there even
//! when several environments interleave their steps or the ring has wrapped. Unlike the query buffer, the
//! replay holds the whole history, so the same measurement applies to every arm whatever its
//! `query.buffer_episodes`.

use std::collections::BTreeMap;

use rand::Rng as _;

use crate::replay::ReplayBuffer;
use crate::rng::Rng;

/// A run's stored episodes, oldest first, each as its slots in step order.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayEpisodes {
    episodes: Vec<Vec<usize>>,
}

impl ReplayEpisodes {
    /// Group `run`'s stored transitions by episode id (ids grow with the episode's start).
    pub fn new(replay: &ReplayBuffer, run: usize) -> Self {
        let mut by_id: BTreeMap<u64, Vec<usize>> = BTreeMap::new();
        for slot in replay.slots_oldest_first(run) {
            by_id.entry(replay.episode_of(run, slot)).or_default().push(slot);
        }
        ReplayEpisodes { episodes: by_id.into_values().collect() }
    }

    pub fn len(&self) -> usize {
        self.episodes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.episodes.is_empty()
    }

    /// `n` segments of `len` steps as slots `[n, len]`: an episode uniformly among the last `window` that
    /// hold at least `len` steps (all of them when `None`), then a start uniformly among those that fit.
    /// `None` when no episode is long enough.
    pub fn sample(&self, n: usize, len: usize, window: Option<usize>, rng: &mut Rng) -> Option<Vec<usize>> {
        let eligible: Vec<&Vec<usize>> = self.episodes.iter().filter(|e| e.len() >= len).collect();
        let first = window.map_or(0, |w| eligible.len().saturating_sub(w));
        let eligible = &eligible[first..];
        if eligible.is_empty() {
            return None;
        }
        let mut out = Vec::with_capacity(n * len);
        for _ in 0..n {
            let e = eligible[rng.random_range(0..eligible.len())];
            let start = rng.random_range(0..=e.len() - len);
            out.extend_from_slice(&e[start..start + len]);
        }
        Some(out)
    }
}

/// How often a reward orders segment pairs as the true return does: `predicted` and `truth` are the
/// pairs' summed returns `[n, 2]` (σ0, σ1). A pair counts as right when both differences have the same
/// sign; pairs whose true returns tie are left out. Returns (accuracy, pairs counted), `None` when every
/// pair ties.
pub fn ranking_accuracy(predicted: &[f64], truth: &[f64]) -> Option<(f64, usize)> {
    assert_eq!(predicted.len(), truth.len());
    assert!(truth.len().is_multiple_of(2), "pairs are [n, 2]");
    let (mut right, mut counted) = (0usize, 0usize);
    for (p, t) in predicted.chunks(2).zip(truth.chunks(2)) {
        let dt = t[1] - t[0];
        if dt == 0.0 {
            continue;
        }
        counted += 1;
        right += ((p[1] - p[0]) * dt > 0.0) as usize;
    }
    (counted > 0).then(|| (right as f64 / counted as f64, counted))
}

/// Mean over pairs of |R(σ0) − R(σ1)|, the segments' true returns: `r0`, `r1` are rewards `[n, h]`.
pub fn mean_return_gap(r0: &[f32], r1: &[f32], h: usize) -> f64 {
    assert!(h > 0 && r0.len() == r1.len() && r0.len().is_multiple_of(h) && !r0.is_empty());
    let sum = |r: &[f32]| r.iter().map(|&x| x as f64).sum::<f64>();
    let n = r0.len() / h;
    (0..n).map(|i| (sum(&r0[i * h..(i + 1) * h]) - sum(&r1[i * h..(i + 1) * h])).abs()).sum::<f64>() / n as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{Stream, stream};

    /// Two environments of one run interleaving episodes of 4 steps in a ring of 10 slots: env 0 runs
    /// episodes 0, 2, 4, env 1 runs 1, 3, 5; each transition's true reward is 10 · episode + step.
    fn interleaved() -> ReplayBuffer {
        let mut b = ReplayBuffer::new(1, 10, 1, 1);
        for t in 0..12u64 {
            for env in 0..2u64 {
                let ep = 2 * (t / 4) + env;
                let r = (10 * ep + t % 4) as f32;
                b.push(0, &[r], &[0.0], 0.0, r, &[0.0], false, ep);
            }
        }
        b
    }

    #[test]
    fn replay_episodes_follow_each_episode_in_step_order_across_the_wrap() {
        let b = interleaved(); // 24 pushes into 10 slots: the last 10 are steps 7.. of episodes 4 and 5
        let eps = ReplayEpisodes::new(&b, 0);
        let truth = |e: &Vec<usize>| e.iter().map(|&s| b.true_reward(0, s)).collect::<Vec<_>>();
        assert_eq!(
            eps.episodes.iter().map(truth).collect::<Vec<_>>(),
            vec![
                vec![23.0],                   // episode 2's last step (env 0, step 3)
                vec![33.0],                   // episode 3's last step
                vec![40.0, 41.0, 42.0, 43.0], // episode 4 whole
                vec![50.0, 51.0, 52.0, 53.0], // episode 5 whole
            ]
        );
    }

    #[test]
    fn replay_segments_stay_inside_one_episode_and_the_window_takes_the_latest() {
        let b = interleaved();
        let eps = ReplayEpisodes::new(&b, 0);
        let mut rng = stream(0, Stream::Feedback, 0);
        let segs = eps.sample(500, 3, None, &mut rng).unwrap();
        let mut seen = std::collections::BTreeSet::new();
        for s in segs.chunks(3) {
            let r: Vec<f32> = s.iter().map(|&i| b.true_reward(0, i)).collect();
            assert!(r[1] == r[0] + 1.0 && r[2] == r[1] + 1.0, "consecutive steps of one episode: {r:?}");
            seen.insert(r[0] as u64);
        }
        // the 1-step remnants are never drawn; both starts of both whole episodes are
        assert_eq!(seen, [40, 41, 50, 51].into_iter().collect());
        let latest = eps.sample(200, 3, Some(1), &mut rng).unwrap();
        assert!(latest.iter().all(|&i| b.episode_of(0, i) == 5));
        assert!(eps.sample(1, 5, None, &mut rng).is_none(), "no episode holds 5 steps");
    }

    #[test]
    fn ranking_accuracy_counts_agreeing_signs_and_leaves_true_ties_out() {
        // pairs: right (1 < 2, 0 < 5), wrong (3 > 1 vs 0 < 1), tie in truth (left out), right (σ0 better)
        let pred = [1.0, 2.0, 3.0, 1.0, 0.0, 9.0, 4.0, -4.0];
        let truth = [0.0, 5.0, 0.0, 1.0, 2.0, 2.0, -1.0, -3.0];
        assert_eq!(ranking_accuracy(&pred, &truth), Some((2.0 / 3.0, 3)));
        assert_eq!(ranking_accuracy(&[1.0, 2.0], &[3.0, 3.0]), None);
    }

    #[test]
    fn mean_return_gap_averages_the_absolute_return_differences_of_the_pairs() {
        // pair 0: 1 + 2 vs 0 + 0 -> 3; pair 1: -1 - 1 vs 2 + 0 -> 4; mean 3.5
        assert_eq!(mean_return_gap(&[1.0, 2.0, -1.0, -1.0], &[0.0, 0.0, 2.0, 0.0], 2), 3.5);
    }
}
