//! The query buffer: a per-run FIFO of finished episodes (B-Pref's reward-model inputs, PEBBLE's 100
//! episodes or QPA's policy-aligned N), and segments cut from it.
//!
//! Episodes are `[len, obs_dim + act_dim]` rows with their ground-truth rewards, and optionally each step's
//! physics state (what a human teacher's page renders; empty otherwise). A segment is referred to
//! by (episode, start) into the FIFO as it stood when the segment was drawn; gathering copies the rows out,
//! so later FIFO pushes never change a selected query. Only finished episodes are stored (B-Pref also
//! excludes the unfinished last one from sampling).

use std::collections::VecDeque;

use rand::Rng as _;

use crate::rng::Rng;

/// One finished episode of one run.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Episode {
    /// `[len, dim]`: observation then action of every step.
    pub sa: Vec<f32>,
    /// `[len]` ground-truth rewards.
    pub reward: Vec<f32>,
    /// The run-local episode index.
    pub id: u64,
    /// `[len, state_dim]`: the physics state each step's action led to (qpos then qvel), or empty when
    /// not recorded.
    pub state: Vec<f32>,
}

impl Episode {
    pub fn len(&self) -> usize {
        self.reward.len()
    }

    pub fn is_empty(&self) -> bool {
        self.reward.is_empty()
    }

    /// Physics-state values per step (0 when none were recorded).
    pub fn state_dim(&self) -> usize {
        if self.reward.is_empty() { 0 } else { self.state.len() / self.reward.len() }
    }
}

/// A segment: `len` steps of FIFO episode `episode` from step `start`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SegRef {
    pub episode: usize,
    pub start: usize,
}

/// Segments copied out of the FIFO: `sa` `[n, len, dim]`, `reward` `[n, len]`, `episode_ids` `[n]`, and
/// `state` `[n, len, state_dim]` where the episodes kept their physics states (else empty, `state_dim` 0).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Segments {
    pub n: usize,
    pub len: usize,
    pub dim: usize,
    pub sa: Vec<f32>,
    pub reward: Vec<f32>,
    pub episode_ids: Vec<u64>,
    pub state: Vec<f32>,
    pub state_dim: usize,
}

/// Finished episodes of one run, oldest first, at most `capacity` of them.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct EpisodeFifo {
    dim: usize,
    capacity: usize,
    episodes: VecDeque<Episode>,
}

impl EpisodeFifo {
    pub fn new(capacity: usize, dim: usize) -> Self {
        assert!(capacity > 0);
        EpisodeFifo { dim, capacity, episodes: VecDeque::with_capacity(capacity) }
    }

    pub fn push(&mut self, episode: Episode) {
        debug_assert_eq!(episode.sa.len(), episode.len() * self.dim);
        if self.episodes.len() == self.capacity {
            self.episodes.pop_front();
        }
        self.episodes.push_back(episode);
    }

    pub fn len(&self) -> usize {
        self.episodes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.episodes.is_empty()
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    pub fn episode(&self, i: usize) -> &Episode {
        &self.episodes[i]
    }

    /// Draw `n` segments of `len` steps uniformly: an episode uniformly among the last `window` finished
    /// ones (all when `None`), then a start uniformly among those that fit. Episodes shorter than `len`
    /// are never drawn. `None` if no stored episode is long enough.
    pub fn sample(&self, n: usize, len: usize, window: Option<usize>, rng: &mut Rng) -> Option<Vec<SegRef>> {
        let first = window.map_or(0, |w| self.episodes.len().saturating_sub(w));
        let eligible: Vec<usize> = (first..self.episodes.len()).filter(|&i| self.episodes[i].len() >= len).collect();
        if eligible.is_empty() {
            return None;
        }
        Some(
            (0..n)
                .map(|_| {
                    let episode = eligible[rng.random_range(0..eligible.len())];
                    let start = rng.random_range(0..=self.episodes[episode].len() - len);
                    SegRef { episode, start }
                })
                .collect(),
        )
    }

    /// Copy the segments out.
    pub fn gather(&self, refs: &[SegRef], len: usize) -> Segments {
        let d = self.dim;
        let mut out = Segments { n: refs.len(), len, dim: d, ..Default::default() };
        out.sa.reserve(refs.len() * len * d);
        out.state_dim = refs.first().map_or(0, |r| self.episodes[r.episode].state_dim());
        for r in refs {
            let e = &self.episodes[r.episode];
            assert!(r.start + len <= e.len(), "segment past the end of its episode");
            out.sa.extend_from_slice(&e.sa[r.start * d..(r.start + len) * d]);
            let k = out.state_dim;
            if k > 0 && e.state_dim() == k {
                out.state.extend_from_slice(&e.state[r.start * k..(r.start + len) * k]);
            }
            out.reward.extend_from_slice(&e.reward[r.start..r.start + len]);
            out.episode_ids.push(e.id);
        }
        if out.state.len() != out.n * len * out.state_dim {
            // some episode kept no states: none of these segments can be rendered from them
            out.state.clear();
            out.state_dim = 0;
        }
        out
    }
}

/// Collects each environment's steps until its episode ends.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct EpisodeRecorder {
    dim: usize,
    open: Vec<Episode>,
}

impl EpisodeRecorder {
    /// One open episode per environment, with the ids it starts with.
    pub fn new(envs: usize, dim: usize, first_ids: &[u64]) -> Self {
        assert_eq!(first_ids.len(), envs);
        EpisodeRecorder { dim, open: first_ids.iter().map(|&id| Episode { sa: vec![], reward: vec![], id, state: vec![] }).collect() }
    }

    /// Record one step of env `i` (with the physics state it led to, or `&[]`); when `done`, return the
    /// finished episode and open `next_id`.
    pub fn step(&mut self, i: usize, obs: &[f32], act: &[f32], reward: f32, done: bool, next_id: u64, state: &[f32]) -> Option<Episode> {
        let e = &mut self.open[i];
        e.sa.extend_from_slice(obs);
        e.sa.extend_from_slice(act);
        e.state.extend_from_slice(state);
        debug_assert_eq!(e.sa.len(), (e.reward.len() + 1) * self.dim);
        e.reward.push(reward);
        done.then(|| std::mem::replace(e, Episode { sa: vec![], reward: vec![], id: next_id, state: vec![] }))
    }
}

impl EpisodeRecorder {
    /// Throw away env `i`'s open episode and open `next_id`.
    pub fn discard(&mut self, i: usize, next_id: u64) {
        self.open[i] = Episode { sa: vec![], reward: vec![], id: next_id, state: vec![] };
    }
}

/// A temporal window inside a stored segment: the steps `start .. start + len` count.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    pub start: usize,
    pub len: usize,
}

impl Window {
    pub fn full(len: usize) -> Self {
        Window { start: 0, len }
    }

    /// Write the window as a 0/1 mask of `stored` steps.
    pub fn mask_into(&self, stored: usize, out: &mut Vec<f32>) {
        out.extend((0..stored).map(|t| if t >= self.start && t < self.start + self.len { 1.0 } else { 0.0 }));
    }

    /// Write the window as its bounds `[start, end)`, the form a device turns into the mask of
    /// [`Window::mask_into`] (two numbers instead of one per stored step).
    pub fn bounds_into(&self, out: &mut Vec<f32>) {
        out.extend([self.start as f32, (self.start + self.len) as f32]);
    }
}

/// A pair of windows with one shared length in `[min_len, max_len]` and independent starts, inside
/// segments of `stored` steps: QPA's snippets (35–45 of 50) and SURF's temporal crops (45–55 of 60).
pub fn paired_windows(stored: usize, min_len: usize, max_len: usize, rng: &mut Rng) -> (Window, Window) {
    assert!(min_len >= 1 && min_len <= max_len && max_len <= stored, "window lengths must fit the segment");
    let len = rng.random_range(min_len..=max_len);
    let s0 = rng.random_range(0..=stored - len);
    let s1 = rng.random_range(0..=stored - len);
    (Window { start: s0, len }, Window { start: s1, len })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{Stream, stream};

    fn episode(id: u64, len: usize) -> Episode {
        Episode {
            sa: (0..len).flat_map(|t| [id as f32, t as f32]).collect(),
            reward: (0..len).map(|t| t as f32).collect(),
            id,
            state: vec![],
        }
    }

    #[test]
    fn fifo_keeps_the_newest_episodes() {
        let mut f = EpisodeFifo::new(3, 2);
        for id in 0..5 {
            f.push(episode(id, 10));
        }
        let ids: Vec<u64> = (0..f.len()).map(|i| f.episode(i).id).collect();
        assert_eq!(ids, vec![2, 3, 4]);
    }

    #[test]
    fn windowed_sampling_returns_only_the_last_n_episodes() {
        let mut f = EpisodeFifo::new(100, 2);
        for id in 0..50 {
            f.push(episode(id, 20));
        }
        let mut rng = stream(0, Stream::Feedback, 0);
        let refs = f.sample(2000, 5, Some(10), &mut rng).unwrap();
        let segs = f.gather(&refs, 5);
        assert!(segs.episode_ids.iter().all(|&id| (40..50).contains(&id)));
        // and all ten of them are used
        let used: std::collections::BTreeSet<_> = segs.episode_ids.iter().collect();
        assert_eq!(used.len(), 10);
    }

    #[test]
    fn segments_stay_inside_their_episode_and_cover_every_start() {
        let mut f = EpisodeFifo::new(4, 2);
        f.push(episode(7, 12));
        let mut rng = stream(1, Stream::Feedback, 0);
        let refs = f.sample(1000, 5, None, &mut rng).unwrap();
        let starts: std::collections::BTreeSet<_> = refs.iter().map(|r| r.start).collect();
        assert_eq!(starts, (0..=7).collect());
        let segs = f.gather(&refs[..1], 5);
        let s = refs[0].start as f32;
        assert_eq!(segs.reward, vec![s, s + 1.0, s + 2.0, s + 3.0, s + 4.0]);
        assert_eq!(&segs.sa[..2], &[7.0, s]);
    }

    #[test]
    fn sampling_with_no_long_enough_episode_is_none() {
        let mut f = EpisodeFifo::new(4, 2);
        f.push(episode(0, 3));
        assert!(f.sample(1, 5, None, &mut stream(0, Stream::Feedback, 0)).is_none());
    }

    #[test]
    fn recorder_hands_over_finished_episodes() {
        let mut r = EpisodeRecorder::new(2, 2, &[0, 1]);
        assert!(r.step(0, &[1.0], &[2.0], 0.5, false, 2, &[]).is_none());
        let e = r.step(0, &[3.0], &[4.0], 1.5, true, 2, &[]).unwrap();
        assert_eq!(e, Episode { sa: vec![1.0, 2.0, 3.0, 4.0], reward: vec![0.5, 1.5], id: 0, state: vec![] });
        let e = r.step(0, &[5.0], &[6.0], 0.0, true, 3, &[]).unwrap();
        assert_eq!(e.id, 2);
    }

    #[test]
    fn physics_states_travel_with_their_steps_into_segments() {
        let mut r = EpisodeRecorder::new(1, 2, &[0]);
        for t in 0..4 {
            let s = [10.0 * t as f32, 10.0 * t as f32 + 1.0, 10.0 * t as f32 + 2.0];
            if let Some(e) = r.step(0, &[t as f32], &[0.0], 0.0, t == 3, 1, &s) {
                let mut f = EpisodeFifo::new(2, 2);
                f.push(e);
                let segs = f.gather(&[SegRef { episode: 0, start: 1 }], 2);
                assert_eq!(segs.state_dim, 3);
                assert_eq!(segs.state, vec![10.0, 11.0, 12.0, 20.0, 21.0, 22.0]);
                f.push(episode(9, 4)); // an episode without states
                let mixed = f.gather(&[SegRef { episode: 0, start: 0 }, SegRef { episode: 1, start: 0 }], 2);
                assert_eq!((mixed.state_dim, mixed.state.len()), (0, 0), "all or nothing");
                return;
            }
        }
        panic!("the episode ended at t = 3");
    }

    #[test]
    fn paired_windows_share_a_length_in_range_with_independent_starts() {
        let mut rng = stream(2, Stream::Feedback, 0);
        let mut lens = std::collections::BTreeSet::new();
        let mut differ = 0;
        for _ in 0..2000 {
            let (a, b) = paired_windows(50, 35, 45, &mut rng);
            assert_eq!(a.len, b.len);
            assert!((35..=45).contains(&a.len));
            assert!(a.start + a.len <= 50 && b.start + b.len <= 50);
            lens.insert(a.len);
            differ += (a.start != b.start) as usize;
        }
        assert_eq!(lens, (35..=45).collect());
        assert!(differ > 1500, "starts are drawn independently");
    }

    #[test]
    fn window_mask_marks_its_steps() {
        let mut m = vec![];
        Window { start: 1, len: 2 }.mask_into(4, &mut m);
        assert_eq!(m, vec![0.0, 1.0, 1.0, 0.0]);
        let mut b = vec![];
        Window { start: 1, len: 2 }.bounds_into(&mut b);
        assert_eq!(b, vec![1.0, 3.0]);
    }
}
