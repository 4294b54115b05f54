//! The 2D navigation task of the seed paper (Section 4, Appendix C.1).
//!
//! State (x, y) in [-10, 10]^2, start (1, 1), goal (10, 10), action (Δx, Δy) in [-1, 1]^2. The paper gives
//! the reward as r(s, a) = -‖(x, y) − goal‖; we charge it on the state the action leads to, so the action
//! taken is what the reward judges. Choices the paper leaves open, made here:
//! - the observation is (x, y) / 10, so inputs are in [-1, 1];
//! - an episode lasts `episode_len` steps (the presets use 30: the goal is 9 diagonal moves away, which leaves
//!   room to arrive and stay) and ends only by time limit;
//! - moves past the border are clipped to it.

use crate::{BatchEnv, EnvError, EnvSpec, Result, StepResult};

pub const START: [f32; 2] = [1.0, 1.0];
pub const GOAL: [f32; 2] = [10.0, 10.0];
pub const BOUND: f32 = 10.0;

/// `n` independent navigation episodes.
#[derive(Debug, Clone)]
pub struct Nav2d {
    spec: EnvSpec,
    pos: Vec<[f32; 2]>,
    t: Vec<usize>,
}

impl Nav2d {
    pub fn new(n: usize, episode_len: usize) -> Self {
        Nav2d {
            spec: EnvSpec { name: "nav2d".into(), obs_dim: 2, act_dim: 2, episode_len, info_names: vec!["distance".into()] },
            pos: vec![START; n],
            t: vec![0; n],
        }
    }

    /// Distance of a position to the goal.
    pub fn distance(p: [f32; 2]) -> f32 {
        ((p[0] - GOAL[0]).powi(2) + (p[1] - GOAL[1]).powi(2)).sqrt()
    }

    /// Where action `a` (clipped to [-1, 1]²) moves position `p` (clipped to the border).
    pub fn next_position(p: [f32; 2], a: [f32; 2]) -> [f32; 2] {
        let a = [a[0].clamp(-1.0, 1.0), a[1].clamp(-1.0, 1.0)];
        [(p[0] + a[0]).clamp(-BOUND, BOUND), (p[1] + a[1]).clamp(-BOUND, BOUND)]
    }

    fn observe(p: [f32; 2]) -> [f32; 2] {
        [p[0] / BOUND, p[1] / BOUND]
    }
}

impl BatchEnv for Nav2d {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn num_envs(&self) -> usize {
        self.pos.len()
    }

    fn reset(&mut self) -> Vec<f32> {
        self.pos.iter_mut().for_each(|p| *p = START);
        self.t.iter_mut().for_each(|t| *t = 0);
        self.pos.iter().flat_map(|&p| Self::observe(p)).collect()
    }

    fn save_state(&mut self) -> Result<Vec<u8>> {
        let mut out = Vec::with_capacity(self.pos.len() * 16);
        for (p, t) in self.pos.iter().zip(&self.t) {
            out.extend(p[0].to_le_bytes());
            out.extend(p[1].to_le_bytes());
            out.extend((*t as u64).to_le_bytes());
        }
        Ok(out)
    }

    fn save_state_of(&mut self, envs: std::ops::Range<usize>) -> Result<Vec<u8>> {
        let all = self.save_state()?;
        all.get(envs.start * 16..envs.end * 16)
            .map(<[u8]>::to_vec)
            .ok_or_else(|| EnvError::BadState(format!("environments {envs:?} of {}", self.pos.len())))
    }

    fn load_state(&mut self, state: &[u8]) -> Result<()> {
        if state.len() != self.pos.len() * 16 {
            return Err(EnvError::BadState(format!("{} bytes for {} nav2d environments (16 each)", state.len(), self.pos.len())));
        }
        for (i, c) in state.chunks_exact(16).enumerate() {
            let f = |k: usize| f32::from_le_bytes(c[k..k + 4].try_into().expect("4 bytes"));
            self.pos[i] = [f(0), f(4)];
            self.t[i] = u64::from_le_bytes(c[8..16].try_into().expect("8 bytes")) as usize;
        }
        Ok(())
    }

    fn step(&mut self, actions: &[f32]) -> Result<StepResult> {
        let n = self.pos.len();
        if actions.len() != n * 2 {
            return Err(EnvError::ActionShape { got: actions.len(), expected: n * 2, envs: n, act_dim: 2 });
        }
        let mut out = StepResult {
            next_obs: Vec::with_capacity(n * 2),
            obs: Vec::with_capacity(n * 2),
            reward: Vec::with_capacity(n),
            terminated: vec![false; n],
            truncated: Vec::with_capacity(n),
            info: Vec::with_capacity(n),
            nan_reset: vec![],
        };
        for i in 0..n {
            let p = &mut self.pos[i];
            *p = Self::next_position(*p, [actions[2 * i], actions[2 * i + 1]]);
            let d = Self::distance(*p);
            out.reward.push(-d);
            out.info.push(d);
            out.next_obs.extend(Self::observe(*p));
            self.t[i] += 1;
            let done = self.t[i] >= self.spec.episode_len;
            out.truncated.push(done);
            if done {
                *p = START;
                self.t[i] = 0;
            }
            out.obs.extend(Self::observe(*p));
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn straight_line_reaches_the_goal_in_nine_steps() {
        let mut env = Nav2d::new(1, 30);
        env.reset();
        let mut last = f32::NAN;
        for _ in 0..9 {
            let r = env.step(&[1.0, 1.0]).unwrap();
            last = r.info[0];
        }
        assert_eq!(last, 0.0);
    }

    #[test]
    fn reward_is_minus_distance_of_the_reached_state() {
        let mut env = Nav2d::new(1, 30);
        env.reset();
        let r = env.step(&[1.0, 0.0]).unwrap();
        // (1, 1) + (1, 0) = (2, 1): distance sqrt(64 + 81)
        assert!((r.reward[0] + 145f32.sqrt()).abs() < 1e-6);
        assert_eq!(r.next_obs, vec![0.2, 0.1]);
    }

    #[test]
    fn actions_and_positions_are_clipped() {
        let mut env = Nav2d::new(1, 100);
        env.reset();
        for _ in 0..20 {
            env.step(&[-5.0, 3.0]).unwrap();
        }
        let r = env.step(&[0.0, 0.0]).unwrap();
        assert_eq!(r.next_obs, vec![-1.0, 1.0]);
    }

    #[test]
    fn time_limit_truncates_and_resets_but_keeps_the_true_successor() {
        let mut env = Nav2d::new(2, 3);
        env.reset();
        env.step(&[1.0; 4]).unwrap();
        env.step(&[1.0; 4]).unwrap();
        let r = env.step(&[1.0; 4]).unwrap();
        assert_eq!(r.truncated, vec![true, true]);
        assert_eq!(r.terminated, vec![false, false]);
        assert_eq!(r.next_obs, vec![0.4; 4]);
        assert_eq!(r.obs, vec![0.1; 4]);
    }

    #[test]
    fn wrong_action_shape_is_an_error() {
        let mut env = Nav2d::new(2, 3);
        env.reset();
        assert!(env.step(&[0.0; 3]).is_err());
    }
}
