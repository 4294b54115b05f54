//! Replay buffers of many runs in contiguous arrays `[runs, capacity, dim]`, one ring per run.
//!
//! Each transition also keeps its ground-truth reward beside the reward the agent trains on, so a learned
//! reward can relabel the buffer without losing the truth, and the run-local index of the episode it
//! belongs to, so the last N episodes (QPA's policy-aligned buffer) can be found; RUNE's buffers also keep
//! an exploration bonus per transition (the ensemble's std), weighted at sampling time by the caller.
//! Sampling takes the run's own RNG and draws with replacement, as the reference (pytorch_sac) does.
//! How a buffer is written to a checkpoint and read back lives apart, in `replay/stored.rs`.

use rand::Rng as _;

use crate::rng::Rng;

mod stored;

/// Rows a minibatch has at least where [`ReplayBuffer::gather`] fills the runs on several threads.
const PARALLEL_GATHER_ROWS: usize = 4096;

/// One run's share of a minibatch being filled: obs, next_obs, act, reward, not_done and (where the buffer
/// keeps bonuses) bonus.
type RunRows<'a> = (&'a mut [f32], &'a mut [f32], &'a mut [f32], &'a mut [f32], &'a mut [f32], Option<&'a mut [f32]>);

/// A minibatch for all runs, flattened as `[runs, batch, dim]` row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    pub runs: usize,
    pub batch: usize,
    /// `[runs, batch, obs_dim]`
    pub obs: Vec<f32>,
    /// `[runs, batch, act_dim]`
    pub act: Vec<f32>,
    /// `[runs, batch]`
    pub reward: Vec<f32>,
    /// `[runs, batch, obs_dim]`
    pub next_obs: Vec<f32>,
    /// `[runs, batch]`: 0 where the episode terminated (no bootstrap), 1 otherwise (time limits bootstrap).
    pub not_done: Vec<f32>,
    /// `[runs, batch]` bonus of each row where the buffer keeps one (RUNE), else empty.
    pub bonus: Vec<f32>,
}

/// Ring buffers for `runs` runs of `capacity` transitions each.
///
/// Serializable (checkpoints) as its stored transitions only (`replay/stored.rs`).
#[derive(Debug, Clone)]
pub struct ReplayBuffer {
    runs: usize,
    capacity: usize,
    obs_dim: usize,
    act_dim: usize,
    obs: Vec<f32>,
    act: Vec<f32>,
    reward: Vec<f32>,
    true_reward: Vec<f32>,
    next_obs: Vec<f32>,
    not_done: Vec<f32>,
    episode: Vec<u64>,
    /// `[runs, capacity]` once [`ReplayBuffer::enable_bonus`] was called, else empty.
    bonus: Vec<f32>,
    len: Vec<usize>,
    head: Vec<usize>,
}

impl ReplayBuffer {
    pub fn new(runs: usize, capacity: usize, obs_dim: usize, act_dim: usize) -> Self {
        assert!(runs > 0 && capacity > 0, "replay buffer needs runs and capacity");
        ReplayBuffer {
            runs,
            capacity,
            obs_dim,
            act_dim,
            obs: vec![0.0; runs * capacity * obs_dim],
            act: vec![0.0; runs * capacity * act_dim],
            reward: vec![0.0; runs * capacity],
            true_reward: vec![0.0; runs * capacity],
            next_obs: vec![0.0; runs * capacity * obs_dim],
            not_done: vec![0.0; runs * capacity],
            episode: vec![0; runs * capacity],
            bonus: vec![],
            len: vec![0; runs],
            head: vec![0; runs],
        }
    }

    pub fn runs(&self) -> usize {
        self.runs
    }

    /// Keep a bonus per transition (0 until set), returned in every batch's `bonus`.
    pub fn enable_bonus(&mut self) {
        self.bonus = vec![0.0; self.runs * self.capacity];
    }

    /// Set the bonus of the transition pushed to `run` last.
    pub fn set_last_bonus(&mut self, run: usize, bonus: f32) {
        assert!(!self.bonus.is_empty(), "this buffer keeps no bonus");
        assert!(self.len[run] > 0, "run {run} has no transition");
        let slot = run * self.capacity + (self.head[run] + self.capacity - 1) % self.capacity;
        self.bonus[slot] = bonus;
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Transitions stored for `run`.
    pub fn len(&self, run: usize) -> usize {
        self.len[run]
    }

    pub fn is_empty(&self, run: usize) -> bool {
        self.len[run] == 0
    }

    /// Store one transition of `run`. `reward` is what the agent trains on; `true_reward` the task's own.
    pub fn push(
        &mut self,
        run: usize,
        obs: &[f32],
        act: &[f32],
        reward: f32,
        true_reward: f32,
        next_obs: &[f32],
        terminated: bool,
        episode: u64,
    ) {
        debug_assert_eq!(obs.len(), self.obs_dim);
        debug_assert_eq!(act.len(), self.act_dim);
        let slot = run * self.capacity + self.head[run];
        let (o, a) = (self.obs_dim, self.act_dim);
        self.obs[slot * o..(slot + 1) * o].copy_from_slice(obs);
        self.next_obs[slot * o..(slot + 1) * o].copy_from_slice(next_obs);
        self.act[slot * a..(slot + 1) * a].copy_from_slice(act);
        self.reward[slot] = reward;
        self.true_reward[slot] = true_reward;
        self.not_done[slot] = if terminated { 0.0 } else { 1.0 };
        self.episode[slot] = episode;
        self.head[run] = (self.head[run] + 1) % self.capacity;
        self.len[run] = (self.len[run] + 1).min(self.capacity);
    }

    /// `n` uniform indices (with replacement) into `run`'s stored transitions.
    pub fn uniform_indices(&self, run: usize, n: usize, rng: &mut Rng) -> Vec<usize> {
        let len = self.len[run];
        assert!(len > 0, "sampling from an empty replay buffer (run {run})");
        (0..n).map(|_| rng.random_range(0..len)).collect()
    }

    /// `n` uniform indices (with replacement) among the last `window` transitions pushed to `run` (QPA's
    /// policy-aligned transitions, `qpa-train`'s hybrid replay; like the reference, the current unfinished
    /// episode is included).
    pub fn recent_indices(&self, run: usize, window: usize, n: usize, rng: &mut Rng) -> Vec<usize> {
        let window = window.min(self.len[run]);
        assert!(window > 0, "no recent transitions in run {run}");
        let cap = self.capacity;
        (0..n).map(|_| (self.head[run] + cap - 1 - rng.random_range(0..window)) % cap).collect()
    }

    /// `run`'s stored observations `[len, obs_dim]` in slot order (the kNN entropy's reference set).
    pub fn observations(&self, run: usize) -> &[f32] {
        let base = run * self.capacity * self.obs_dim;
        &self.obs[base..base + self.len[run] * self.obs_dim]
    }

    /// Gather a batch: `indices[r]` are slot indices of run `r`, all of the same length.
    pub fn gather(&self, indices: &[Vec<usize>]) -> Batch {
        assert_eq!(indices.len(), self.runs);
        let batch = indices[0].len();
        let (o, a) = (self.obs_dim, self.act_dim);
        let bonus = !self.bonus.is_empty();
        let n = self.runs * batch;
        let mut out = Batch {
            runs: self.runs,
            batch,
            obs: vec![0.0; n * o],
            act: vec![0.0; n * a],
            reward: vec![0.0; n],
            next_obs: vec![0.0; n * o],
            not_done: vec![0.0; n],
            bonus: vec![0.0; if bonus { n } else { 0 }],
        };
        for (r, idx) in indices.iter().enumerate() {
            assert_eq!(idx.len(), batch, "every run draws the same batch size");
            if let Some(&i) = idx.iter().find(|&&i| i >= self.len[r]) {
                panic!("index {i} beyond run {r}'s {} transitions", self.len[r]);
            }
        }
        if n == 0 {
            return out;
        }
        // one run's rows: its share of every output, filled from its own indices
        let fill = |r: usize, (obs, next_obs, act, reward, not_done, mut bonus_out): RunRows| {
            for (j, &i) in indices[r].iter().enumerate() {
                let slot = r * self.capacity + i;
                obs[j * o..(j + 1) * o].copy_from_slice(&self.obs[slot * o..(slot + 1) * o]);
                next_obs[j * o..(j + 1) * o].copy_from_slice(&self.next_obs[slot * o..(slot + 1) * o]);
                act[j * a..(j + 1) * a].copy_from_slice(&self.act[slot * a..(slot + 1) * a]);
                reward[j] = self.reward[slot];
                not_done[j] = self.not_done[slot];
                if let Some(b) = bonus_out.as_deref_mut() {
                    b[j] = self.bonus[slot];
                }
            }
        };
        let bonus_rows: Vec<Option<&mut [f32]>> =
            if bonus { out.bonus.chunks_mut(batch).map(Some).collect() } else { (0..self.runs).map(|_| None).collect() };
        let rows: Vec<RunRows> = out
            .obs
            .chunks_mut(batch * o)
            .zip(out.next_obs.chunks_mut(batch * o))
            .zip(out.act.chunks_mut(batch * a))
            .zip(out.reward.chunks_mut(batch))
            .zip(out.not_done.chunks_mut(batch))
            .zip(bonus_rows)
            .map(|(((((obs, next_obs), act), reward), not_done), bonus)| (obs, next_obs, act, reward, not_done, bonus))
            .collect();
        // (a paper-size minibatch of 15 runs is 15,360 rows of scattered reads from buffers of up to 10^6
        // transitions a run: one thread a run where there are several runs and rows enough to share out)
        if self.runs > 1 && n >= PARALLEL_GATHER_ROWS {
            use rayon::prelude::*;
            rows.into_par_iter().enumerate().for_each(|(r, rows)| fill(r, rows));
        } else {
            rows.into_iter().enumerate().for_each(|(r, rows)| fill(r, rows));
        }
        out
    }

    /// Uniform minibatch of `batch` transitions per run, each run with its own generator.
    pub fn sample(&self, batch: usize, rngs: &mut [Rng]) -> Batch {
        let indices: Vec<Vec<usize>> = (0..self.runs).map(|r| self.uniform_indices(r, batch, &mut rngs[r])).collect();
        self.gather(&indices)
    }

    /// Ground-truth reward of `run` at slot `i`.
    pub fn true_reward(&self, run: usize, i: usize) -> f32 {
        self.true_reward[run * self.capacity + i]
    }

    /// `run`'s stored slots, oldest transition first (the ring's push order).
    pub fn slots_oldest_first(&self, run: usize) -> impl Iterator<Item = usize> + '_ {
        let (cap, len, head) = (self.capacity, self.len[run], self.head[run]);
        (0..len).map(move |p| (head + cap - len + p) % cap)
    }

    /// Episode index of `run`'s transition at slot `i`.
    pub fn episode_of(&self, run: usize, i: usize) -> u64 {
        self.episode[run * self.capacity + i]
    }

    /// `run`'s stored (obs, act) rows `[len, obs_dim + act_dim]`, in slot order, for relabelling.
    pub fn obs_act(&self, run: usize) -> Vec<f32> {
        let (o, a) = (self.obs_dim, self.act_dim);
        let mut out = Vec::with_capacity(self.len[run] * (o + a));
        for i in 0..self.len[run] {
            let slot = run * self.capacity + i;
            out.extend_from_slice(&self.obs[slot * o..(slot + 1) * o]);
            out.extend_from_slice(&self.act[slot * a..(slot + 1) * a]);
        }
        out
    }

    /// Overwrite `run`'s training rewards (slot order, `len(run)` values), e.g. after a reward update.
    pub fn relabel(&mut self, run: usize, rewards: &[f32]) {
        assert_eq!(rewards.len(), self.len[run], "relabel needs one reward per stored transition");
        let base = run * self.capacity;
        self.reward[base..base + rewards.len()].copy_from_slice(rewards);
    }

    /// Overwrite `run`'s bonuses (slot order, `len(run)` values).
    pub fn relabel_bonus(&mut self, run: usize, bonus: &[f32]) {
        assert!(!self.bonus.is_empty(), "this buffer keeps no bonus");
        assert_eq!(bonus.len(), self.len[run], "relabel needs one bonus per stored transition");
        let base = run * self.capacity;
        self.bonus[base..base + bonus.len()].copy_from_slice(bonus);
    }
}

impl Batch {
    /// RUNE's reward at sampling time: each row's reward plus `beta` times its bonus.
    pub fn add_bonus(&mut self, beta: f32) {
        assert_eq!(self.bonus.len(), self.reward.len(), "the batch carries no bonus");
        self.reward.iter_mut().zip(&self.bonus).for_each(|(r, b)| *r += beta * b);
    }
}

/// A buffer of `runs` runs and capacity `cap` with `n` pushes each: every value of run r's step t is
/// `r * 1000 + t` (observation `[v, -v]`, action `[v]`, next observation `[v + 1, 0]`), done every 7th step,
/// episode `t / 3`. The buffers' tests start from it.
#[cfg(test)]
pub(crate) fn filled(runs: usize, cap: usize, n: usize) -> ReplayBuffer {
    let mut b = ReplayBuffer::new(runs, cap, 2, 1);
    for r in 0..runs {
        for t in 0..n {
            let v = (r * 1000 + t) as f32;
            b.push(r, &[v, -v], &[v], v, 2.0 * v, &[v + 1.0, 0.0], t % 7 == 6, (t / 3) as u64);
        }
    }
    b
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{Stream, stream};

    #[test]
    fn ring_overwrites_oldest_and_caps_length() {
        let b = filled(1, 5, 8);
        assert_eq!(b.len(0), 5);
        // slots 0..3 hold t = 5, 6, 7; slots 3, 4 hold t = 3, 4
        assert_eq!(b.true_reward(0, 0), 10.0);
        assert_eq!(b.true_reward(0, 3), 6.0);
    }

    #[test]
    fn a_bonus_travels_with_its_transition_and_is_weighted_when_sampled() {
        let mut b = filled(1, 8, 5);
        assert!(b.gather(&[vec![0]]).bonus.is_empty(), "no bonus unless enabled");
        b.enable_bonus();
        b.relabel_bonus(0, &[0.0, 1.0, 2.0, 3.0, 4.0]);
        b.push(0, &[9.0, 9.0], &[0.5], 2.0, 2.0, &[9.0, 9.0], false, 1);
        b.set_last_bonus(0, 10.0);
        let mut batch = b.gather(&[vec![5, 2]]);
        assert_eq!(batch.bonus, vec![10.0, 2.0]);
        let plain = batch.reward.clone();
        batch.add_bonus(0.5);
        assert_eq!(batch.reward, vec![plain[0] + 5.0, plain[1] + 1.0]);
    }

    #[test]
    fn a_minibatch_filled_on_several_threads_holds_each_runs_rows_in_draw_order() {
        // 3 runs x 2,048 rows: past the rows where the runs are filled in parallel
        let b = filled(3, 64, 50);
        let mut rngs: Vec<Rng> = (0..3).map(|s| stream(s, Stream::Replay, 0)).collect();
        let batch = b.sample(2048, &mut rngs);
        assert!(3 * 2048 >= PARALLEL_GATHER_ROWS);
        let mut again: Vec<Rng> = (0..3).map(|s| stream(s, Stream::Replay, 0)).collect();
        for r in 0..3 {
            let idx = b.uniform_indices(r, 2048, &mut again[r]);
            for (j, &i) in idx.iter().enumerate() {
                let row = r * 2048 + j;
                let slot = r * b.capacity + i;
                assert_eq!(batch.obs[row * 2..row * 2 + 2], b.obs[slot * 2..slot * 2 + 2]);
                assert_eq!(batch.next_obs[row * 2..row * 2 + 2], b.next_obs[slot * 2..slot * 2 + 2]);
                assert_eq!(batch.act[row], b.act[slot]);
                assert_eq!((batch.reward[row], batch.not_done[row]), (b.reward[slot], b.not_done[slot]));
            }
        }
        assert!(batch.bonus.is_empty());
    }

    #[test]
    fn gathered_rows_match_what_was_pushed() {
        let b = filled(2, 16, 10);
        let batch = b.gather(&[vec![6, 0], vec![2, 2]]);
        assert_eq!(batch.obs, vec![6.0, -6.0, 0.0, -0.0, 1002.0, -1002.0, 1002.0, -1002.0]);
        assert_eq!(batch.not_done, vec![0.0, 1.0, 1.0, 1.0]);
        assert_eq!(batch.next_obs[0], 7.0);
    }

    #[test]
    fn each_run_samples_only_its_own_transitions() {
        let b = filled(3, 64, 20);
        let mut rngs: Vec<_> = (0..3).map(|r| stream(r, Stream::Replay, 0)).collect();
        let batch = b.sample(50, &mut rngs);
        for r in 0..3 {
            for i in 0..50 {
                let v = batch.reward[r * 50 + i];
                assert!(v >= (r * 1000) as f32 && v < (r * 1000 + 20) as f32);
            }
        }
    }

    #[test]
    fn recent_indices_come_from_the_last_pushed_transitions_across_the_wrap() {
        let b = filled(1, 16, 20); // t = 0..20 in a ring of 16: head at slot 4
        let mut rng = stream(0, Stream::Replay, 0);
        let idx = b.recent_indices(0, 6, 500, &mut rng);
        let ts: std::collections::BTreeSet<u64> = idx.iter().map(|&i| b.true_reward(0, i) as u64 / 2).collect();
        assert_eq!(ts, (14..20).collect());
    }

    #[test]
    fn relabel_keeps_the_true_reward() {
        let mut b = filled(1, 8, 4);
        b.relabel(0, &[9.0, 9.0, 9.0, 9.0]);
        let batch = b.gather(&[vec![1]]);
        assert_eq!(batch.reward, vec![9.0]);
        assert_eq!(b.true_reward(0, 1), 2.0);
    }
}
