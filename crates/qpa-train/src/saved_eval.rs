//! `qpa eval`: a saved agent (`saved.rs`) evaluated again, as one run alone. With no evaluation seeds given,
//! its final evaluation is replayed: the run's evaluation environments start from the state they had as that
//! evaluation began, kept with the agent, so a deterministic policy on the CPU gives the returns of the last
//! row of its `eval.csv` exactly. (Each evaluation environment draws its episodes' starts from one stream
//! that runs on across a run's evaluations, so seeds alone give a run's first evaluation, not its last.)
//! With seeds, or another episode count, fresh environments seeded as a run of each seed seeds its own.
//! Deterministic (`tanh(μ)`) or sampled actions; and how well the agent's reward model ranks segment pairs
//! of those episodes by their true returns; the first episode step by step where asked (`qpa eval --video`
//! draws it). No files: the caller writes the results.

use std::path::Path;

use crate::bail;
use crate::error::Result;
use burn::tensor::Device;

use qpa_core::replay::ReplayBuffer;
use qpa_core::rng::{Rng, Stream, stream};
use qpa_env::EnvSpec;

use crate::envs::make_eval_env;
use crate::eval::{EvalStep, Evaluation, evaluate_observed};
use crate::noise::normals;
use crate::reward_diag::pair_ranking;
use crate::saved::SavedAgent;

/// Sub-streams from here on of a seed's action stream are a sampled evaluation's policy noise.
const STOCHASTIC_SUBSTREAM: u64 = 0xe7a1_0000;
/// Sub-streams from here on of a seed's feedback stream draw the pairs the reward model is ranked on.
const RANKING_SUBSTREAM: u64 = 0xe7a1_0000;

/// What `qpa eval` asks of one saved agent.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EvalSpec {
    /// Episodes per evaluation seed; `None`: the run's `run.eval_episodes`.
    pub episodes: Option<usize>,
    /// Evaluation seeds; empty: the final evaluation replayed where the agent keeps its state (else fresh
    /// episodes of the run's own seed).
    pub seeds: Vec<u64>,
    /// Actions sampled from the policy instead of its mean.
    pub stochastic: bool,
    /// Segment pairs of the episodes the reward model is ranked on (0: not ranked).
    pub pairs: usize,
    /// Keep each seed's first episode step by step ([`SavedEvaluation::episode`]).
    pub record_episode: bool,
}

/// One evaluation episode step by step: the successor observation of every step `[T, obs_dim]` and, where
/// the observation is not the state, the physics state it led to `[T, state_dim]` (qpos then qvel).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Episode {
    pub obs_dim: usize,
    pub next_obs: Vec<f32>,
    pub state_dim: usize,
    pub states: Vec<f32>,
}

impl Episode {
    pub fn len(&self) -> usize {
        self.next_obs.len() / self.obs_dim.max(1)
    }

    pub fn is_empty(&self) -> bool {
        self.next_obs.is_empty()
    }
}

/// One evaluation of a saved agent.
#[derive(Debug, Clone, PartialEq)]
pub struct SavedEvaluation {
    /// The seed the episodes' environments were seeded from (the run's own where replayed).
    pub eval_seed: u64,
    /// Whether the episodes are the final evaluation's, from the saved environment state.
    pub replayed: bool,
    pub evaluation: Evaluation,
    /// How well the reward model orders segment pairs of these episodes by their true returns: (accuracy,
    /// pairs counted); `None` without a reward model, or where every pair tied.
    pub reward_ranking: Option<(f64, usize)>,
    /// The first episode, where [`EvalSpec::record_episode`] asks for it.
    pub episode: Option<Episode>,
}

/// Evaluate the agent of `file` as `spec` asks, on `device` (with autodiff, as training's); returns the
/// task's spec (its info columns) and one evaluation per seed.
pub fn evaluate_saved(agent: &SavedAgent, file: &Path, spec: &EvalSpec, device: &Device) -> Result<(EnvSpec, Vec<SavedEvaluation>)> {
    let cfg = &agent.config;
    let sac = agent.sac(file, device)?;
    let reward = agent.reward_model(file, device)?;
    let n = spec.episodes.unwrap_or(cfg.run.eval_episodes);
    if n == 0 {
        bail!("--episodes must be at least 1");
    }
    let replay = spec.seeds.is_empty() && n == cfg.run.eval_episodes && agent.eval_state.is_some();
    let seeds = if spec.seeds.is_empty() { vec![agent.seed] } else { spec.seeds.clone() };
    let mut out = Vec::with_capacity(seeds.len());
    let mut task = None;
    for &s in &seeds {
        let mut env = make_eval_env(cfg, None, &[s], n)?;
        let es = env.spec().clone();
        agent.check_dims(file, &cfg.run.task, es.obs_dim, es.act_dim)?;
        if replay {
            env.load_state(agent.eval_state.as_deref().expect("replay has a state"))?;
        }
        let a = es.act_dim;
        let mut noise: Vec<Rng> = vec![stream(s, Stream::Act, STOCHASTIC_SUBSTREAM)];
        // every counted step of every episode, episode i as run-local episode i (capacity: n whole episodes)
        let mut episodes = ReplayBuffer::new(1, n * (es.episode_len + 1), es.obs_dim, a);
        let mut first = spec.record_episode.then(|| Episode { obs_dim: es.obs_dim, ..Default::default() });
        let record = |step: &EvalStep| {
            let (o, r) = (es.obs_dim, step.result);
            if let Some(ep) = first.as_mut().filter(|_| step.counted[0]) {
                ep.next_obs.extend_from_slice(&r.next_obs[..o]);
                if let Some((x, k)) = step.states {
                    ep.state_dim = k;
                    ep.states.extend_from_slice(&x[..k]);
                }
            }
            for i in (0..n).filter(|&i| step.counted[i]) {
                let (obs, act, next) = (&step.obs[i * o..(i + 1) * o], &step.actions[i * a..(i + 1) * a], &r.next_obs[i * o..(i + 1) * o]);
                episodes.push(0, obs, act, r.reward[i], r.reward[i], next, r.terminated[i], i as u64);
            }
        };
        let policy = |o: Vec<f32>| sac.act(o, n, spec.stochastic.then(|| normals(&mut noise, n * a)));
        let evaluation = evaluate_observed(env.as_mut(), &es, n, 1, policy, record)?.pop().expect("one run");
        let reward_ranking = match (&reward, spec.pairs) {
            (Some(m), pairs) if pairs > 0 => {
                let mut rng = stream(s, Stream::Feedback, RANKING_SUBSTREAM);
                pair_ranking(m, &episodes, pairs, cfg.query.segment_len.min(es.episode_len), &mut rng)
            }
            _ => None,
        };
        out.push(SavedEvaluation { eval_seed: s, replayed: replay, evaluation, reward_ranking, episode: first });
        task = Some(es);
    }
    Ok((task.expect("at least one seed"), out))
}
