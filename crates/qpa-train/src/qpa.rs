//! QPA (Query-Policy Alignment, Hu et al., ICLR 2024) in one place: the three parts it adds to PEBBLE, each
//! behind its own switch in the config and none tied to `run.method` (the QPA presets,
//! `configs/*_qpa.toml`, turn all three on and train one reward model):
//!
//! - policy-aligned query selection, `query.method = "policy_aligned"`: a session's pairs come from the
//!   run's last `qpa.policy_aligned_episodes` episodes, what its policy does now
//!   ([`policy_aligned_queries`]);
//! - hybrid experience replay, `qpa.hybrid_ratio > 0`: a share of every SAC minibatch comes from the same
//!   recent episodes' transitions while the run still asks for feedback ([`hybrid_experience_replay`]);
//! - snippet augmentation, `reward.snippets > 0`: the reward model trains on each labelled pair as
//!   shorter aligned snippets of it ([`snippets`]).
//!
//! Each function takes its runs' generators explicitly and does no I/O; the feedback side and the SAC loop
//! call them.

use qpa_core::config::{QpaConfig, RewardConfig};
use qpa_core::replay::{Batch, ReplayBuffer};
use qpa_core::rng::Rng;
use qpa_core::segments::{EpisodeFifo, SegRef};
use qpa_learn::reward::WindowSpec;

/// Policy-aligned query selection for one run: `n` pairs (σ0 segments, σ1 segments) of `len` steps from
/// its query buffer `fifo`, each segment from one of its last `episodes` finished episodes, but for
/// `⌊n · explore_fraction⌋` pairs drawn from the whole buffer (`qpa.explore_fraction`). `None` where the
/// buffer holds no episode long enough.
pub fn policy_aligned_queries(
    fifo: &EpisodeFifo,
    n: usize,
    len: usize,
    episodes: usize,
    explore_fraction: f64,
    rng: &mut Rng,
) -> Option<(Vec<SegRef>, Vec<SegRef>)> {
    let pair = |n: usize, window: Option<usize>, rng: &mut Rng| -> Option<(Vec<SegRef>, Vec<SegRef>)> {
        Some((fifo.sample(n, len, window, rng)?, fifo.sample(n, len, window, rng)?))
    };
    let explore = (n as f64 * explore_fraction) as usize;
    match (pair(explore, None, rng), pair(n - explore, Some(episodes), rng)) {
        (Some((mut a0, mut a1)), Some((b0, b1))) => {
            a0.extend(b0);
            a1.extend(b1);
            Some((a0, a1))
        }
        _ => None,
    }
}

/// Hybrid experience replay (the reference's `update_onpolicy_sample`): a SAC minibatch of `batch` rows
/// per run, `⌊batch · ω⌋` of them (ω = `qpa.hybrid_ratio`) drawn uniformly from the run's policy-aligned
/// transitions and the rest uniformly from its whole replay buffer, each run from its own generator.
/// The policy-aligned transitions are the last `N · episode_len` pushed, N = `qpa.policy_aligned_episodes`
/// episodes or the `recent[r]` the run has finished so far if fewer, but at least one episode's worth; like
/// the reference, the episode under way counts among them. A run with `recent[r] = None` (its feedback
/// budget spent: no query is left to align the policy with) samples uniformly, as does every run at ω = 0,
/// draw for draw as [`ReplayBuffer::sample`].
pub fn hybrid_experience_replay(
    replay: &ReplayBuffer,
    batch: usize,
    qpa: &QpaConfig,
    episode_len: usize,
    recent: &[Option<usize>],
    rngs: &mut [Rng],
) -> Batch {
    let indices: Vec<Vec<usize>> = (0..replay.runs())
        .map(|r| {
            let window = recent[r].map(|k| k.min(qpa.policy_aligned_episodes).max(1) * episode_len);
            let aligned = window.map_or(0, |_| (batch as f64 * qpa.hybrid_ratio) as usize);
            let mut idx = replay.uniform_indices(r, batch - aligned, &mut rngs[r]);
            if let Some(w) = window.filter(|_| aligned > 0) {
                idx.extend(replay.recent_indices(r, w, aligned, &mut rngs[r]));
            }
            idx
        })
        .collect();
    replay.gather(&indices)
}

/// Snippet augmentation: each labelled pair trains the reward model as `reward.snippets` (τ) pairs of
/// snippets, both of one length drawn from `[reward.snippet_min, reward.snippet_max]` and each at its own
/// random start in its segment ([`qpa_core::segments::paired_windows`]), drawn afresh for every minibatch
/// and ensemble member by the reward model's training (`qpa_learn::reward`, which SURF's temporal crops
/// share); the pair's label stands for every snippet pair. `None` where it is off (`reward.snippets = 0`).
pub fn snippets(reward: &RewardConfig) -> Option<WindowSpec> {
    (reward.snippets > 0).then_some(WindowSpec { rounds: reward.snippets, min_len: reward.snippet_min, max_len: reward.snippet_max })
}

#[cfg(test)]
mod tests {
    use super::*;
    use qpa_core::rng::{Stream, stream};

    /// `n` transitions in each of `runs` runs, reward = run · 1000 + t.
    fn filled(runs: usize, n: usize) -> ReplayBuffer {
        let mut b = ReplayBuffer::new(runs, n, 2, 1);
        for r in 0..runs {
            for t in 0..n {
                let v = (r * 1000 + t) as f32;
                b.push(r, &[v, -v], &[v], v, v, &[v + 1.0, 0.0], false, (t / 10) as u64);
            }
        }
        b
    }

    fn qpa(ratio: f64) -> QpaConfig {
        QpaConfig { policy_aligned_episodes: 2, hybrid_ratio: ratio, explore_fraction: 0.0 }
    }

    #[test]
    fn hybrid_replay_draws_its_share_from_the_last_episodes_while_the_budget_lasts() {
        let b = filled(3, 1000);
        let mut rngs: Vec<_> = (0..3).map(|r| stream(r, Stream::Replay, 0)).collect();
        // run 0: 7 episodes finished, N = 2 of 5 steps: the last 10 transitions; run 1: budget spent;
        // run 2: none finished yet, one episode's 5 transitions
        let batch = hybrid_experience_replay(&b, 200, &qpa(0.5), 5, &[Some(7), None, Some(0)], &mut rngs);
        let recent = |r: usize, w: usize| (0..200).filter(|&i| (batch.reward[r * 200 + i] as usize % 1000) >= 1000 - w).count();
        assert!(recent(0, 10) >= 100, "half of run 0's batch is policy-aligned, got {}", recent(0, 10));
        assert!(recent(1, 10) < 10, "run 1 samples uniformly, got {}", recent(1, 10));
        assert!(recent(2, 5) >= 100, "run 2's window is one episode, got {}", recent(2, 5));
    }

    #[test]
    fn hybrid_replay_at_ratio_zero_is_the_uniform_sample_draw_for_draw() {
        let b = filled(2, 100);
        let mut r1: Vec<_> = (0..2).map(|r| stream(r, Stream::Replay, 0)).collect();
        let mut r2 = r1.clone();
        let hybrid = hybrid_experience_replay(&b, 32, &qpa(0.0), 5, &[Some(3), Some(3)], &mut r1);
        assert_eq!(hybrid, b.sample(32, &mut r2));
        assert_eq!(r1, r2, "the same draws");
    }

    #[test]
    fn snippets_are_off_at_zero_and_follow_the_reward_keys() {
        let mut c = RewardConfig::default();
        assert_eq!(snippets(&c), None);
        (c.snippets, c.snippet_min, c.snippet_max) = (20, 35, 45);
        assert_eq!(snippets(&c), Some(WindowSpec { rounds: 20, min_len: 35, max_len: 45 }));
    }
}
