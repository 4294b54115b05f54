//! `reward.diagnostic_pairs`: after every feedback session, how well each run's learned reward orders
//! segment pairs by their true return, on fresh pairs from the run's last `qpa.policy_aligned_episodes`
//! episodes (what its policy does now) and on pairs drawn uniformly from its whole replay buffer (what
//! relabelling rewrites). One `reward_diag.csv` per run. The draws come from their own stream (one
//! sub-stream per session), so a run trains the same with the diagnostic on or off.

use std::path::{Path, PathBuf};

use crate::err;
use crate::error::{Context, Result};

use qpa_core::config::RunPlan;
use qpa_core::query::Budget;
use qpa_core::replay::ReplayBuffer;
use qpa_core::replay_segments::{ReplayEpisodes, ranking_accuracy};
use qpa_core::rng::{Rng, Stream, stream};
use qpa_learn::reward::RewardModel;

use crate::csvlog::{CsvLog, columns};

/// Columns of `reward_diag.csv`, one row per feedback session of a run.
pub const DIAG_COLUMNS: &[&str] =
    &["session", "step", "labeled_feedback", "query_return_gap", "recent_accuracy", "recent_pairs", "replay_accuracy", "replay_pairs"];

/// Feedback sub-streams from here on are the diagnostic's, one per session.
const DIAG_SUBSTREAM: u64 = 0xd1a6_0000;

pub struct RewardDiag {
    logs: Vec<CsvLog>,
    seeds: Vec<u64>,
    pairs: usize,
    recent: usize,
    len: usize,
}

impl RewardDiag {
    /// The diagnostic of a group, `None` where `reward.diagnostic_pairs` is 0. A group resumed from a
    /// checkpoint passes each run's session count there (`resumed_sessions`): the rows of later sessions,
    /// which the resumed run writes again, are dropped from the runs' files before it appends.
    pub fn new(plans: &[RunPlan], dirs: &[PathBuf], resumed_sessions: Option<&[u64]>) -> Result<Option<Self>> {
        let c = &plans[0].config;
        if c.reward.diagnostic_pairs == 0 {
            return Ok(None);
        }
        let mut logs = Vec::with_capacity(dirs.len());
        for (r, d) in dirs.iter().enumerate() {
            let path = d.join("reward_diag.csv");
            logs.push(match resumed_sessions {
                Some(sessions) if std::fs::metadata(&path).is_ok_and(|m| m.len() > 0) => {
                    CsvLog::resume(&path, columns(DIAG_COLUMNS), offset_after_session(&path, sessions[r])?)?
                }
                // (none, or empty: killed between creating it and writing its header)
                _ => {
                    // the header on disk at once: a run killed before its first session resumes from it
                    let mut log = CsvLog::create(&path, columns(DIAG_COLUMNS))?;
                    log.flush()?;
                    log
                }
            });
        }
        Ok(Some(RewardDiag {
            logs,
            seeds: plans.iter().map(|p| p.seed).collect(),
            pairs: c.reward.diagnostic_pairs,
            recent: c.qpa.policy_aligned_episodes,
            len: c.query.segment_len,
        }))
    }

    /// One row for every run with `which[r]`, measured on its replay buffer with its current r̂; `gaps[r]` is
    /// the mean |R(σ0) − R(σ1)| of the session's queries (how far apart in true return the asked pairs were).
    pub fn record(
        &mut self,
        step: u64,
        budgets: &[Budget],
        which: &[bool],
        gaps: &[Option<f64>],
        reward: &RewardModel,
        replay: &ReplayBuffer,
    ) -> Result<()> {
        let (n, l) = (self.pairs, self.len);
        // Per run: the slots of n recent pairs then n replay pairs, `[2n, 2, len]`.
        let slots: Vec<Option<Vec<usize>>> = (0..which.len())
            .map(|r| {
                if !which[r] {
                    return None;
                }
                let eps = ReplayEpisodes::new(replay, r);
                let mut rng: Rng = stream(self.seeds[r], Stream::Feedback, DIAG_SUBSTREAM + budgets[r].sessions);
                let recent = eps.sample(2 * n, l, Some(self.recent), &mut rng)?;
                let all = eps.sample(2 * n, l, None, &mut rng)?;
                Some([recent, all].concat())
            })
            .collect();
        let returns = segment_returns(reward, replay, &slots, l);
        for (r, ret) in returns.iter().enumerate() {
            let Some((pred, truth)) = ret else { continue }; // [4n]: recent pairs, then replay pairs
            let recent = ranking_accuracy(&pred[..2 * n], &truth[..2 * n]);
            let all = ranking_accuracy(&pred[2 * n..], &truth[2 * n..]);
            let b = &budgets[r];
            self.logs[r].row(&[
                Some(b.sessions as f64),
                Some(step as f64),
                Some(b.labeled as f64),
                gaps[r],
                recent.map(|a| a.0),
                Some(recent.map_or(0, |a| a.1) as f64),
                all.map(|a| a.0),
                Some(all.map_or(0, |a| a.1) as f64),
            ])?;
            self.logs[r].flush()?;
        }
        Ok(())
    }
}

/// The learned and the true returns `[2k]` of the segments `slots[r]` (`[2k, len]` slots of run r's replay
/// buffer, pairs in order) for every run of `reward`; `None` where `slots[r]` is.
pub fn segment_returns(
    reward: &RewardModel,
    replay: &ReplayBuffer,
    slots: &[Option<Vec<usize>>],
    len: usize,
) -> Vec<Option<(Vec<f64>, Vec<f64>)>> {
    let rows: Vec<Vec<f32>> = slots
        .iter()
        .enumerate()
        .map(|(r, s)| match s {
            Some(s) => {
                let sa = replay.obs_act(r);
                let d = sa.len() / replay.len(r);
                s.iter().flat_map(|&i| sa[i * d..(i + 1) * d].iter().copied()).collect()
            }
            None => vec![],
        })
        .collect();
    let refs: Vec<&[f32]> = rows.iter().map(|x| x.as_slice()).collect();
    let predicted = reward.predict(&refs); // per run [2k · len]
    let sums = |v: &mut dyn Iterator<Item = f64>| -> Vec<f64> {
        let v: Vec<f64> = v.collect();
        v.chunks(len).map(|c| c.iter().sum()).collect()
    };
    slots
        .iter()
        .enumerate()
        .map(|(r, s)| {
            let s = s.as_ref()?;
            Some((sums(&mut predicted[r].iter().map(|&x| x as f64)), sums(&mut s.iter().map(|&i| replay.true_reward(r, i) as f64))))
        })
        .collect()
}

/// How well the one run of `reward` orders `pairs` segment pairs of `len` steps, drawn uniformly from the
/// episodes of `replay` (one run), by their true returns: (accuracy, pairs counted). `None` where no
/// episode holds a segment, or every pair's true returns tie.
pub fn pair_ranking(reward: &RewardModel, replay: &ReplayBuffer, pairs: usize, len: usize, rng: &mut Rng) -> Option<(f64, usize)> {
    let slots = ReplayEpisodes::new(replay, 0).sample(2 * pairs, len, None, rng)?;
    let (pred, truth) = segment_returns(reward, replay, &[Some(slots)], len).pop().flatten()?;
    ranking_accuracy(&pred, &truth)
}

/// The byte length of `path`'s (a `reward_diag.csv`) header and its rows of sessions `1..=sessions`: rows
/// are written in session order, so the rows of later sessions (which a resumed run writes again) follow.
fn offset_after_session(path: &Path, sessions: u64) -> Result<u64> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {} to resume", path.display()))?;
    let mut offset = 0;
    for (i, line) in text.split_inclusive('\n').enumerate() {
        if i > 0 {
            let first = line.split(',').next().unwrap_or_default();
            let session: f64 = first.parse().map_err(|_| err!("{}:{}: session `{first}` is not a number", path.display(), i + 1))?;
            if session > sessions as f64 {
                break;
            }
        }
        offset += line.len() as u64;
    }
    Ok(offset)
}
