//! MRN inside the SAC loop: when a bilevel reward step is due and what it touches. The gradient itself is
//! `qpa_learn::mrn`; this gathers its inputs from the replay minibatch and the preference buffers, steps
//! the reward ensembles, and relabels what the new reward changed.
//!
//! As the reference (`train_MRN.py`), the step comes every `mrn.num_meta_steps` environment steps after the
//! first session while a run has feedback left, and the SAC update of that step then trains on the
//! updated r̂. Runs whose budget is spent (or that have no labels yet) sit it out: their reward model,
//! minibatch rewards and random streams are untouched, so a run trains the same alone as in a batch.

use rand_distr::{Distribution, StandardNormal};

use qpa_core::config::{Config, Method};
use qpa_core::replay::{Batch, ReplayBuffer};
use qpa_core::rng::Rng;
use qpa_learn::mrn::{BilevelBatch, bilevel_weights};
use qpa_learn::sac::Sac;

use crate::feedback::Feedback;

/// Whether the step that brought the count from `steps − envs` to `steps` crosses a multiple of
/// `mrn.num_meta_steps`, after PEBBLE's first session at `pref_start`.
pub fn due(cfg: &Config, steps: u64, envs: u64, pref_start: u64) -> bool {
    let every = cfg.mrn.num_meta_steps;
    cfg.run.method == Method::Mrn && steps >= pref_start + envs && steps / every > (steps - envs) / every
}

/// One bilevel reward step of every run with feedback left, on `batch` (the SAC minibatch of this step,
/// whose rewards are replaced by the updated r̂ for those runs); their replay buffers are relabelled.
pub fn bilevel_update(sac: &Sac, prefs: &mut Feedback, cfg: &Config, batch: &mut Batch, replay: &mut ReplayBuffer, rngs: &mut [Rng]) {
    let (runs, b) = (batch.runs, batch.batch);
    let per = cfg.query.per_session as usize;
    let active: Vec<bool> = (0..runs).map(|r| !prefs.budgets[r].spent() && !prefs.recent_pairs(r, per).1.is_empty()).collect();
    if !active.iter().any(|a| *a) {
        return;
    }
    let (o, a) = (batch.obs.len() / (runs * b), batch.act.len() / (runs * b));
    let d = o + a;
    let rows: Vec<f32> = (0..runs * b)
        .flat_map(|i| batch.obs[i * o..(i + 1) * o].iter().chain(&batch.act[i * a..(i + 1) * a]).copied().collect::<Vec<_>>())
        .collect();
    let per_run: Vec<&[f32]> = rows.chunks(b * d).collect();
    let reward = prefs.reward.predict(&per_run).concat();
    // noise only from the streams of runs that take part
    let noise_next: Vec<f32> = rngs
        .iter_mut()
        .zip(&active)
        .flat_map(|(rng, &on)| (0..b * a).map(|_| if on { StandardNormal.sample(rng) } else { 0.0 }).collect::<Vec<f32>>())
        .collect();
    // the first (obs, act) of σ0 and σ1 of each run's last `per_session` labelled pairs, zero-padded
    let (mut first0, mut first1, mut y, mut w) = (vec![], vec![], vec![], vec![]);
    for r in 0..runs {
        let (pairs, labels) = prefs.recent_pairs(r, per);
        let len = if labels.is_empty() { 0 } else { pairs.len() / (labels.len() * 2 * d) };
        for k in 0..per {
            match labels.get(k).filter(|_| active[r]) {
                Some(&label) => {
                    let p = &pairs[k * 2 * len * d..(k + 1) * 2 * len * d];
                    first0.extend_from_slice(&p[..d]);
                    first1.extend_from_slice(&p[len * d..len * d + d]);
                    y.push(label);
                    w.push(1.0);
                }
                None => {
                    first0.extend(std::iter::repeat_n(0.0, d));
                    first1.extend(std::iter::repeat_n(0.0, d));
                    y.push(0.0);
                    w.push(0.0);
                }
            }
        }
    }
    let input = BilevelBatch { batch, reward: &reward, noise_next, first0, first1, y, w, pairs: per };
    let (c, _outer) = bilevel_weights(sac, cfg.sac.discount, cfg.sac.critic_lr, cfg.mrn.outer_weight, input);
    prefs.reward.step_weighted(rows.clone(), c, b, &active);
    let updated = prefs.reward.predict(&per_run);
    for r in 0..runs {
        if active[r] {
            batch.reward[r * b..(r + 1) * b].copy_from_slice(&updated[r]);
        }
    }
    prefs.relabel(replay, &active);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bilevel_step_is_due_when_the_step_count_crosses_a_multiple_after_the_first_session() {
        let mut cfg = qpa_core::config::parse("[run]\nmethod = \"mrn\"\n[mrn]\nnum_meta_steps = 100\n", &[]).unwrap();
        // one env: exactly the multiples after pref_start = 200
        let due1: Vec<u64> = (1..=500).filter(|&s| due(&cfg, s, 1, 200)).collect();
        assert_eq!(due1, vec![300, 400, 500]);
        // three envs per step: the steps that pass 300, 400, 500
        let due3: Vec<u64> = (1..=170).map(|k| 3 * k).filter(|&s| due(&cfg, s, 3, 200)).collect();
        assert_eq!(due3, vec![300, 402, 501]);
        cfg.run.method = Method::Pebble;
        assert!(!due(&cfg, 300, 1, 200));
    }
}
