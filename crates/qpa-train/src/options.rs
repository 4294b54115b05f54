//! The options of a training call that are not part of the config.

use crate::checkpoint::CheckpointSpec;

/// Options of a training call that are not part of the config.
#[derive(Debug, Clone, Default)]
pub struct TrainOptions {
    pub progress: bool,
    /// Record every update's (critic, actor) loss per run in [`RunSummary::loss_trace`].
    pub trace_losses: bool,
    /// Fault injection for tests: at environment step `.1`, overwrite run `.0`'s replay rewards with NaN
    /// (the SAC loop). Only in builds with the `fault-injection` feature, which tests turn on.
    #[cfg(feature = "fault-injection")]
    pub poison: Option<(usize, u64)>,
    /// Save the group every so many steps (and go on from that file when `resume` and it exists).
    pub checkpoint: Option<CheckpointSpec>,
    pub resume: bool,
    /// Keep a copy of the loop's timing when it first reaches this step (`qpa bench --iteration`: the
    /// steady cost per step is what the loop spends after the mark).
    pub mark_step: Option<u64>,
    /// Print the loop's timing so far to stderr every so many steps (a log that is not a terminal shows no
    /// progress bar: `qpa bench --iteration` reports this way, so a cut-off call still says how far it got).
    pub report_every: Option<u64>,
    /// The environments step while the step's updates are queued and r̂ is computed, instead of after them
    /// ([`overlap_env_requested`]: `QPA_ENV_OVERLAP=1`). Off by default: on a 16-core GPU box with dm_control
    /// on 15 worker processes it made the walker step slower
    /// (`bench/results/2026-12-25-h100-iteration-env-overlap-and-reward-rows.md`).
    pub overlap_env: bool,
}

/// Whether the environment variable `QPA_ENV_OVERLAP` is `1` ([`TrainOptions::overlap_env`]).
pub fn overlap_env_requested() -> bool {
    std::env::var("QPA_ENV_OVERLAP").is_ok_and(|v| v == "1")
}
