//! `[teacher]`: who answers a run's queries (`qpa_core::teacher`, the labelling page of `qpa-human`).

use serde::{Deserialize, Serialize};

/// Who answers a run's queries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TeacherKind {
    /// B-Pref's simulated teacher on the ground-truth rewards (the knobs of `[teacher]`).
    Scripted,
    /// A person, on the local labelling page (`qpa-human`); training waits for each session.
    Human,
    /// Answers read from the JSON-lines label file `teacher.labels` (a labelled session played back).
    Replay,
}

/// What the scripted teacher answers for a pair whose (myopic) returns are exactly equal, e.g. two segments
/// that both sit at nav2d's goal with reward 0 at every step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TieRule {
    /// B-Pref's answer: σ0 preferred (y = 1[R0 < R1] = 0) for β ≤ 0, a fair draw for β > 0.
    First,
    /// y = ½, as for a pair within `eps_equal` (after mistakes, like it).
    Equal,
    /// Not answered, like a skipped query: it counts against the budget and adds no label.
    Skip,
}

/// `[teacher]`: who labels, and B-Pref's scripted teacher's knobs. Defaults: the scripted oracle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TeacherConfig {
    /// `scripted`, `human` (a browser page) or `replay` (the labels in `teacher.labels`). Default: `scripted`.
    pub kind: TeacherKind,
    /// JSON-lines label file. human: every answer is appended and flushed to disk before the page is told;
    /// a pair already in the file is not asked again (restarts pick up there); "" means `labels.jsonl` in
    /// the run's directory. replay: the file to read answers from (required). Default: "".
    pub labels: String,
    /// IP address the labelling page listens on (human). Any address but a loopback one also requires the
    /// random token printed on the terminal. Default: "127.0.0.1".
    pub bind: String,
    /// TCP port of the labelling page (human); 0 takes a free one (printed). Default: 8421.
    pub port: u16,
    /// Rationality β: > 0 samples from Bradley–Terry on β·returns; ≤ 0 answers deterministically.
    /// Default: -1.
    pub beta: f64,
    /// Myopia γ: step k of H weighs γ^(H−1−k). Default: 1.
    pub gamma: f64,
    /// Probability of flipping an answer. Default: 0.
    pub eps_mistake: f64,
    /// Skip a query whose better segment returns at most eps_skip × margin. Default: 0.
    pub eps_skip: f64,
    /// Answer ½ when returns differ by less than eps_equal × margin. Default: 0.
    pub eps_equal: f64,
    /// Reproduce B-Pref's bug of applying eps_skip/eps_equal twice after the first session. Default: false.
    pub reference_eps_twice: bool,
    /// A pair whose returns tie exactly: `first` (B-Pref's σ0), `equal` (½) or `skip` ([`TieRule`]).
    /// Default: `first`.
    pub ties: TieRule,
}

impl Default for TeacherConfig {
    fn default() -> Self {
        TeacherConfig {
            kind: TeacherKind::Scripted,
            labels: String::new(),
            bind: "127.0.0.1".into(),
            port: 8421,
            beta: -1.0,
            gamma: 1.0,
            eps_mistake: 0.0,
            eps_skip: 0.0,
            eps_equal: 0.0,
            reference_eps_twice: false,
            ties: TieRule::First,
        }
    }
}
