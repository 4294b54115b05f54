//! B-Pref's scripted teachers (Lee et al. 2021, "B-Pref"): a simulated overseer that labels segment pairs
//! from their ground-truth rewards, with knobs for irrationality.
//!
//! For a pair (σ0, σ1) of segments of length H the label is y = P[σ1 ≻ σ0] ∈ {0, ½, 1}:
//! 1. skip: if both undiscounted returns are at most `thres_skip`, the query is not answered;
//! 2. equal: if the undiscounted returns differ by less than `thres_equal`, y = ½;
//! 3. myopia: returns are re-weighted with γ^(H−1−k) for step k (recent steps weigh more);
//! 4. rationality: β > 0 draws y ~ Bernoulli(softmax(β·[R0, R1])₁); β ≤ 0 answers y = 1[R0 < R1];
//! 5. mistakes: with probability ε the answer is flipped (before the equal override, as B-Pref does);
//! 6. ties: a pair whose myopic returns are exactly equal gets `ties`' answer (B-Pref's σ0 by default, ½, or
//!    no answer; [`TieRule`]).
//!
//! Thresholds are `eps × margin`, the margin being the mean recent episode return scaled to a segment
//! (`mean return × H / episode length`). B-Pref multiplies by ε a second time at every session after the
//! first; that bug is reproduced only with `reference_eps_twice`.

use rand::Rng as _;

use crate::config::{TeacherConfig, TieRule};
use crate::rng::Rng;

/// A teacher's answer to one query.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Answer {
    /// The teacher declined (both segments below the skip threshold).
    Skipped,
    /// y = P[σ1 ≻ σ0]: 0, ½ or 1.
    Label(f32),
}

/// A scripted teacher with its current thresholds.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Teacher {
    cfg: TeacherConfig,
    thres_skip: f64,
    thres_equal: f64,
}

impl Teacher {
    pub fn new(cfg: &TeacherConfig) -> Self {
        Teacher { cfg: cfg.clone(), thres_skip: 0.0, thres_equal: 0.0 }
    }

    /// Set the thresholds from the segment-scaled margin before a session.
    pub fn set_margin(&mut self, margin: f64, first_session: bool) {
        let twice = self.cfg.reference_eps_twice && !first_session;
        let f = |eps: f64| if twice { margin * eps * eps } else { margin * eps };
        self.thres_skip = f(self.cfg.eps_skip);
        self.thres_equal = f(self.cfg.eps_equal);
    }

    pub fn thresholds(&self) -> (f64, f64) {
        (self.thres_skip, self.thres_equal)
    }

    /// `self` with `other`'s tie rule (the rational teacher a run's answers are compared with to count the
    /// noisy ones: a tie answered by the rule is not noise).
    pub fn with_ties_of(&self, other: &Teacher) -> Teacher {
        let mut t = self.clone();
        t.cfg.ties = other.cfg.ties;
        t
    }

    /// Answer `n` queries; `r0` and `r1` are the pairs' ground-truth rewards `[n, h]`.
    pub fn answer(&self, r0: &[f32], r1: &[f32], h: usize, rng: &mut Rng) -> Vec<Answer> {
        assert_eq!(r0.len(), r1.len());
        assert!(h > 0 && r0.len().is_multiple_of(h));
        let n = r0.len() / h;
        (0..n).map(|i| self.answer_one(&r0[i * h..(i + 1) * h], &r1[i * h..(i + 1) * h], rng)).collect()
    }

    fn answer_one(&self, r0: &[f32], r1: &[f32], rng: &mut Rng) -> Answer {
        let c = &self.cfg;
        let sum = |r: &[f32]| r.iter().map(|&x| x as f64).sum::<f64>();
        let (s0, s1) = (sum(r0), sum(r1));
        // B-Pref skips only with a positive threshold (a negative margin disables skipping).
        if self.thres_skip > 0.0 && s0.max(s1) <= self.thres_skip {
            return Answer::Skipped;
        }
        let equal = (s0 - s1).abs() < self.thres_equal;
        let h = r0.len();
        let myopic = |r: &[f32]| r.iter().enumerate().map(|(k, &x)| x as f64 * c.gamma.powi((h - 1 - k) as i32)).sum::<f64>();
        let (m0, m1) = (myopic(r0), myopic(r1));
        let tie = m0 == m1;
        if tie && c.ties == TieRule::Skip {
            return Answer::Skipped;
        }
        let mut y = if c.beta > 0.0 {
            // softmax(β [m0, m1])₁ = σ(β (m1 − m0))
            let p1 = 1.0 / (1.0 + (-c.beta * (m1 - m0)).exp());
            if rng.random::<f64>() < p1 { 1.0 } else { 0.0 }
        } else if m0 < m1 {
            1.0
        } else {
            0.0
        };
        if c.eps_mistake > 0.0 && rng.random::<f64>() <= c.eps_mistake {
            y = 1.0 - y;
        }
        if equal || (tie && c.ties == TieRule::Equal) {
            y = 0.5;
        }
        Answer::Label(y)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{Stream, stream};

    fn teacher(f: impl FnOnce(&mut TeacherConfig)) -> Teacher {
        let mut c = TeacherConfig::default();
        f(&mut c);
        Teacher::new(&c)
    }

    fn rng() -> Rng {
        stream(0, Stream::Feedback, 0)
    }

    #[test]
    fn oracle_prefers_the_higher_return() {
        let t = teacher(|_| {});
        // returns: pair 0: 3 vs 1 -> σ0; pair 1: 0 vs 2 -> σ1; pair 2: tie -> 0 (B-Pref: 1[R0 < R1])
        let a = t.answer(&[1.0, 2.0, 0.0, 0.0, 1.0, 1.0], &[0.5, 0.5, 1.0, 1.0, 1.0, 1.0], 2, &mut rng());
        assert_eq!(a, vec![Answer::Label(0.0), Answer::Label(1.0), Answer::Label(0.0)]);
    }

    #[test]
    fn myopic_teacher_weighs_recent_steps_more() {
        // σ0 = [10, 0, 0], σ1 = [0, 0, 4]: undiscounted σ0 wins; with γ = 0.5, σ0 -> 10·0.25 = 2.5 < 4.
        let r0 = [10.0, 0.0, 0.0];
        let r1 = [0.0, 0.0, 4.0];
        assert_eq!(teacher(|_| {}).answer(&r0, &r1, 3, &mut rng()), vec![Answer::Label(0.0)]);
        assert_eq!(teacher(|c| c.gamma = 0.5).answer(&r0, &r1, 3, &mut rng()), vec![Answer::Label(1.0)]);
    }

    #[test]
    fn mistake_probability_one_flips_every_label() {
        let t = teacher(|c| c.eps_mistake = 1.0);
        let a = t.answer(&[1.0, 0.0], &[0.0, 1.0], 1, &mut rng());
        assert_eq!(a, vec![Answer::Label(1.0), Answer::Label(0.0)]);
    }

    #[test]
    fn mistake_rate_matches_eps() {
        let t = teacher(|c| c.eps_mistake = 0.1);
        let n = 20_000;
        let r0 = vec![1.0; n];
        let r1 = vec![0.0; n];
        let flipped = t.answer(&r0, &r1, 1, &mut rng()).iter().filter(|a| **a == Answer::Label(1.0)).count();
        let rate = flipped as f64 / n as f64;
        assert!((rate - 0.1).abs() < 0.01, "{rate}");
    }

    #[test]
    fn stochastic_teacher_follows_bradley_terry() {
        // β = 1, returns 0 vs ln 3: P[σ1] = 3 / (1 + 3) = 0.75.
        let t = teacher(|c| c.beta = 1.0);
        let n = 20_000;
        let a = t.answer(&vec![0.0; n], &vec![3f32.ln(); n], 1, &mut rng());
        let p = a.iter().filter(|a| **a == Answer::Label(1.0)).count() as f64 / n as f64;
        assert!((p - 0.75).abs() < 0.01, "{p}");
    }

    #[test]
    fn skip_threshold_drops_queries_where_both_segments_are_poor() {
        // margin 10, eps_skip 0.3 -> threshold 3: (1, 2) skipped; (1, 5) answered.
        let mut t = teacher(|c| c.eps_skip = 0.3);
        t.set_margin(10.0, true);
        let a = t.answer(&[1.0, 1.0], &[2.0, 5.0], 1, &mut rng());
        assert_eq!(a, vec![Answer::Skipped, Answer::Label(1.0)]);
    }

    #[test]
    fn equal_threshold_answers_one_half() {
        // margin 10, eps_equal 0.1 -> threshold 1: |3 - 3.5| < 1 -> ½; |3 - 5| -> 1.
        let mut t = teacher(|c| c.eps_equal = 0.1);
        t.set_margin(10.0, true);
        let a = t.answer(&[3.0, 3.0], &[3.5, 5.0], 1, &mut rng());
        assert_eq!(a, vec![Answer::Label(0.5), Answer::Label(1.0)]);
    }

    #[test]
    fn equal_overrides_a_mistake() {
        let mut t = teacher(|c| {
            c.eps_equal = 0.1;
            c.eps_mistake = 1.0;
        });
        t.set_margin(10.0, true);
        assert_eq!(t.answer(&[3.0], &[3.5], 1, &mut rng()), vec![Answer::Label(0.5)]);
    }

    #[test]
    fn an_exact_tie_gets_the_tie_rules_answer_and_nothing_else_changes() {
        // pair 0: 3 vs 1; pair 1: a tie at 0 (both at a goal with reward 0); pair 2: a tie at 2
        let (r0, r1) = ([1.0, 2.0, 0.0, 0.0, 1.0, 1.0], [0.5, 0.5, 0.0, 0.0, 0.5, 1.5]);
        let answers = |ties| teacher(|c| c.ties = ties).answer(&r0, &r1, 2, &mut rng());
        let l = Answer::Label;
        assert_eq!(answers(TieRule::First), vec![l(0.0), l(0.0), l(0.0)]);
        assert_eq!(answers(TieRule::Equal), vec![l(0.0), l(0.5), l(0.5)]);
        assert_eq!(answers(TieRule::Skip), vec![l(0.0), Answer::Skipped, Answer::Skipped]);
        // a tie of the myopic returns is what counts: γ = 0.5 splits [2, 0] from [0, 2]
        let myopic = teacher(|c| {
            c.ties = TieRule::Equal;
            c.gamma = 0.5;
        });
        assert_eq!(myopic.answer(&[2.0, 0.0], &[0.0, 2.0], 2, &mut rng()), vec![l(1.0)]);
        // ½ on a tie holds against a mistake, as the equal threshold's does
        let flipped = teacher(|c| {
            c.ties = TieRule::Equal;
            c.eps_mistake = 1.0;
        });
        assert_eq!(flipped.answer(&r0, &r1, 2, &mut rng()), vec![l(1.0), l(0.5), l(0.5)]);
    }

    #[test]
    fn the_rational_comparison_takes_the_runs_tie_rule() {
        let oracle = Teacher::new(&TeacherConfig::default());
        let skipping = teacher(|c| c.ties = TieRule::Skip);
        let tie = ([0.0, 0.0], [0.0, 0.0]);
        assert_eq!(oracle.answer(&tie.0, &tie.1, 2, &mut rng()), vec![Answer::Label(0.0)]);
        assert_eq!(oracle.with_ties_of(&skipping).answer(&tie.0, &tie.1, 2, &mut rng()), vec![Answer::Skipped]);
    }

    #[test]
    fn eps_is_applied_once_unless_the_reference_bug_is_asked_for() {
        let mut once = teacher(|c| c.eps_skip = 0.5);
        once.set_margin(8.0, false);
        assert_eq!(once.thresholds().0, 4.0);
        let mut twice = teacher(|c| {
            c.eps_skip = 0.5;
            c.reference_eps_twice = true;
        });
        twice.set_margin(8.0, true);
        assert_eq!(twice.thresholds().0, 4.0, "the first session applies eps once even in the reference");
        twice.set_margin(8.0, false);
        assert_eq!(twice.thresholds().0, 2.0);
    }
}
