//! Evaluation: every run's deterministic episodes in parallel, on the group's evaluation environments.
//! An episode whose physics diverged is left out of its run's means; the results go to `eval.csv`
//! through [`crate::runs::RunLogs::evaluation`].

use crate::bail;
use crate::error::Result;

use qpa_env::{BatchEnv, EnvSpec, StepResult};

use crate::runs::zero_non_finite_actions;

/// One run's evaluation: the mean return and the mean final info values over its episodes that ended,
/// and how many of its episodes diverged (non-finite physics, reset by the environment mid-episode).
/// Where every episode diverged, `mean_return` is the mean of the returns up to the divergence and
/// `mean_info` is NaN (no episode reached a final step).
#[derive(Debug, Clone, PartialEq)]
pub struct Evaluation {
    pub mean_return: f64,
    pub mean_info: Vec<f64>,
    pub episodes: usize,
    pub diverged: usize,
}

/// Run every run's evaluation episodes in parallel with the deterministic actions `policy` gives for
/// `[R, n, obs]` observations. An episode whose physics went non-finite ends there (the environment reset
/// it, so it would otherwise run past the time limit) and is left out of its run's means, as the
/// simulator's failure and not the policy's return; only where every episode of a run diverged does the
/// return fall back to the returns up to the divergence (the final info is then NaN).
pub fn evaluate(
    env: &mut dyn BatchEnv,
    spec: &EnvSpec,
    n: usize,
    runs: usize,
    policy: impl FnMut(Vec<f32>) -> Vec<f32>,
) -> Result<Vec<Evaluation>> {
    evaluate_observed(env, spec, n, runs, policy, |_| {})
}

/// One step of an evaluation, as [`evaluate_observed`] shows it.
pub struct EvalStep<'a> {
    /// `[R·n, obs_dim]` the observations acted on.
    pub obs: &'a [f32],
    /// `[R·n, act_dim]` the actions taken (non-finite ones as zeros).
    pub actions: &'a [f32],
    pub result: &'a StepResult,
    /// `[R·n]` whether each environment's step belongs to its evaluation episode (it had not ended before,
    /// and its physics did not diverge in this step).
    pub counted: &'a [bool],
    /// The physics state each step led to, `[R·n, state_dim]`, and `state_dim` ([`BatchEnv::states`]).
    pub states: Option<(&'a [f32], usize)>,
}

/// [`evaluate`], showing `observe` every step (`qpa eval` records the episodes to rank segment pairs of them).
pub fn evaluate_observed(
    env: &mut dyn BatchEnv,
    spec: &EnvSpec,
    n: usize,
    runs: usize,
    mut policy: impl FnMut(Vec<f32>) -> Vec<f32>,
    mut observe: impl FnMut(&EvalStep),
) -> Result<Vec<Evaluation>> {
    let k = spec.info_names.len();
    let mut obs = env.reset();
    let mut ret = vec![0f64; runs * n];
    let mut info = vec![0f64; runs * n * k];
    let mut done = vec![false; runs * n];
    let mut diverged = vec![false; runs * n];
    let mut guard = 0;
    while !done.iter().all(|d| *d) {
        let mut actions = policy(obs.clone());
        // a stopped (diverged) run's NaN actions would make the physics raise
        let per_run = actions.len() / runs.max(1);
        zero_non_finite_actions(&mut actions, per_run);
        let res = env.step(&actions)?;
        let counted: Vec<bool> = (0..runs * n).map(|i| !done[i] && !res.diverged(i)).collect();
        observe(&EvalStep { obs: &obs, actions: &actions, result: &res, counted: &counted, states: env.states() });
        for i in 0..runs * n {
            if done[i] {
                continue;
            }
            if res.diverged(i) {
                (done[i], diverged[i]) = (true, true);
                continue;
            }
            ret[i] += res.reward[i] as f64;
            if res.terminated[i] || res.truncated[i] {
                done[i] = true;
                for j in 0..k {
                    info[i * k + j] = res.info[i * k + j] as f64;
                }
            }
        }
        obs = res.obs;
        guard += 1;
        if guard > spec.episode_len + 1 {
            bail!("evaluation ran past the episode length ({}) without every episode ending", spec.episode_len);
        }
    }
    Ok((0..runs)
        .map(|r| {
            let eps = r * n..(r + 1) * n;
            let ended: Vec<usize> = eps.clone().filter(|&i| !diverged[i]).collect();
            let mean = |of: &[usize], f: &dyn Fn(usize) -> f64| of.iter().map(|&i| f(i)).sum::<f64>() / of.len() as f64;
            let returned = if ended.is_empty() { eps.collect() } else { ended.clone() };
            Evaluation {
                mean_return: mean(&returned, &|i| ret[i]),
                // an empty `ended` gives 0 / 0 = NaN: no final info exists
                mean_info: (0..k).map(|j| mean(&ended, &|i| info[i * k + j])).collect(),
                episodes: n,
                diverged: n - ended.len(),
            }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use qpa_core::query::Budget;

    use super::*;
    use crate::runs::{RunLogs, RunRecords};

    /// Reward 1 a step, a 5-step time limit, one info value (the step of the episode); the environments in
    /// `diverge_at` (env, step) go non-finite at that step of their episode and are reset by the environment
    /// (their clock starts again), as jax_env does.
    struct Diverging {
        spec: EnvSpec,
        t: Vec<usize>,
        diverge_at: Vec<(usize, usize)>,
    }

    impl BatchEnv for Diverging {
        fn spec(&self) -> &EnvSpec {
            &self.spec
        }
        fn num_envs(&self) -> usize {
            self.t.len()
        }
        fn reset(&mut self) -> Vec<f32> {
            self.t.iter_mut().for_each(|t| *t = 0);
            vec![0.0; self.t.len()]
        }
        fn step(&mut self, actions: &[f32]) -> qpa_env::Result<StepResult> {
            // as dm_control's physics: a non-finite control raises
            if let Some(i) = actions.iter().position(|x| !x.is_finite()) {
                return Err(qpa_env::EnvError::Python(format!("PhysicsError: non-finite control of env {i}")));
            }
            let n = self.t.len();
            let mut res = StepResult {
                next_obs: vec![0.0; n],
                obs: vec![0.0; n],
                reward: vec![1.0; n],
                terminated: vec![false; n],
                truncated: vec![false; n],
                info: vec![0.0; n],
                nan_reset: vec![false; n],
            };
            for i in 0..n {
                self.t[i] += 1;
                res.info[i] = self.t[i] as f32;
                if self.diverge_at.contains(&(i, self.t[i])) {
                    (res.nan_reset[i], res.reward[i], res.info[i], self.t[i]) = (true, f32::NAN, f32::NAN, 0);
                } else if self.t[i] == self.spec.episode_len {
                    (res.truncated[i], self.t[i]) = (true, 0);
                }
            }
            Ok(res)
        }
    }

    #[test]
    fn an_evaluation_episode_whose_physics_diverged_ends_there_and_is_left_out_of_the_means() {
        let spec = EnvSpec { name: "diverging".into(), obs_dim: 1, act_dim: 1, episode_len: 5, info_names: vec!["t".into()] };
        // run 0: its first episode diverges at step 3; run 1: both of its episodes diverge (steps 2 and 4)
        let mut env = Diverging { spec: spec.clone(), t: vec![0; 4], diverge_at: vec![(0, 3), (2, 2), (3, 4)] };
        let out = evaluate(&mut env, &spec, 2, 2, |o| vec![0.0; o.len()]).unwrap();
        assert_eq!(out[0], Evaluation { mean_return: 5.0, mean_info: vec![5.0], episodes: 2, diverged: 1 });
        // every episode diverged: the return is the mean of the returns before the divergence, (1 + 3) / 2,
        // and there is no final info
        assert_eq!((out[1].mean_return, out[1].episodes, out[1].diverged), (2.0, 2, 2));
        assert!(out[1].mean_info[0].is_nan());

        // eval.csv: the count of diverged episodes, an empty final info where none ended; env/nan_resets
        let tmp = tempfile::tempdir().unwrap();
        let dirs: Vec<PathBuf> = (0..2).map(|r| tmp.path().join(format!("run{r}"))).collect();
        dirs.iter().for_each(|d| std::fs::create_dir(d).unwrap());
        let mut logs = RunLogs::open(&dirs, &[0, 0], &spec.eval_columns(), None).unwrap();
        let mut records = RunRecords::new(2);
        records.nan_resets[0] = 4; // from training
        logs.evaluation(&mut records, out, 100, &[7, 8], &[Budget::new(10, 5); 2], &spec).unwrap();
        let rows: Vec<String> = dirs.iter().map(|d| std::fs::read_to_string(d.join("eval.csv")).unwrap()).collect();
        assert_eq!(
            rows[0],
            "episode,step,episode_reward,true_episode_reward,total_feedback,labeled_feedback,diverged_episodes,final_t\n7,100,5,5,0,0,1,5\n"
        );
        assert_eq!(rows[1].lines().nth(1), Some("8,100,2,2,0,0,2,"));
        assert_eq!(records.nan_resets, vec![5, 2]);
        assert_eq!(records.evals[1][0].true_return, 2.0);
    }

    #[test]
    fn a_diverged_runs_nan_actions_step_the_physics_as_zeros_and_stop_that_run_alone() {
        let tmp = tempfile::tempdir().unwrap();
        let dirs: Vec<PathBuf> = (0..3).map(|r| tmp.path().join(format!("run{r}"))).collect();
        dirs.iter().for_each(|d| std::fs::create_dir(d).unwrap());
        let logs = RunLogs::open(&dirs, &[0, 1, 2], &[], None).unwrap();
        let mut records = RunRecords::new(3);
        // 2 values a run; run 1's actor diverged, run 2 had stopped before
        records.errors[2] = Some("stopped earlier".into());
        let mut actions = vec![0.5, -0.25, f32::NAN, 0.75, f32::INFINITY, f32::NAN];
        logs.contain_non_finite_actions(&mut records, &mut actions, 2, 1234).unwrap();
        assert_eq!(actions, vec![0.5, -0.25, 0.0, 0.75, 0.0, 0.0]);
        assert!(records.errors[0].is_none());
        let why = records.errors[1].clone().unwrap();
        assert!(why.contains("non-finite action at step 1234") && why.contains("seed 1"), "{why}");
        assert_eq!(std::fs::read_to_string(dirs[1].join("error.txt")).unwrap(), format!("{why}\n"));
        assert_eq!(records.errors[2].as_deref(), Some("stopped earlier"));
        assert!(!dirs[2].join("error.txt").exists());

        // an evaluation of the batch goes on where one run's policy gives NaN (the physics raises on NaN)
        let spec = EnvSpec { name: "diverging".into(), obs_dim: 1, act_dim: 1, episode_len: 5, info_names: vec!["t".into()] };
        let mut env = Diverging { spec: spec.clone(), t: vec![0; 4], diverge_at: vec![] };
        let out = evaluate(&mut env, &spec, 2, 2, |o| vec![0.1, 0.2, f32::NAN, f32::NAN][..o.len()].to_vec()).unwrap();
        assert_eq!((out[0].mean_return, out[1].mean_return), (5.0, 5.0));
    }
}
