//! What a training loop shows while it runs and leaves when it ends: where its wall-clock time went
//! ([`Timing`]), the progress bar, and the timing lines a log that is not a terminal gets instead.

use std::io::IsTerminal;
use std::time::Instant;

use crate::error::{Result, TrainError};
use indicatif::{ProgressBar, ProgressStyle};

use crate::options::TrainOptions;
use crate::runs::RunLogs;

/// Where a group's wall-clock time went. A GPU computes asynchronously: queued update work is waited
/// for by the next read-back (usually the next `act`), so `act` absorbs some of `updates` there.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Timing {
    pub env: f64,
    pub act: f64,
    /// Of `act`, reading the actions back: the device finishing what was queued before them, and them
    /// (in a step of PEBBLE's pretraining or of the critic reset, those updates too: they are queued first).
    pub act_read: f64,
    /// Drawing the agent's minibatches from the replay buffer (hybrid replay included).
    pub sample: f64,
    /// r̂ of each step's transitions (and MRN's bilevel step).
    pub reward: f64,
    /// Queuing the SAC updates (their noise drawn, inputs uploaded; PEBBLE's pretraining whole).
    pub updates: f64,
    /// Of `updates`, preparing them: noise drawn, inputs packed and uploaded (the rest queues them).
    pub update_prepare: f64,
    /// Algorithm 1's store: every transition into the replay and query buffers, episode ends logged.
    pub store: f64,
    pub sessions: f64,
    pub eval: f64,
    pub total: f64,
    /// Environment steps per run this process trained (a resumed group counts from its checkpoint's step).
    pub steps: u64,
}

/// A part of the loop [`Timing`] adds up.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Part {
    Env,
    Act,
    ActRead,
    Sample,
    Reward,
    Updates,
    UpdatePrepare,
    Store,
    Sessions,
    Eval,
}

impl Part {
    fn name(self) -> &'static str {
        match self {
            Part::Env => "env",
            Part::Act => "act",
            Part::ActRead => "act_read",
            Part::Sample => "sample",
            Part::Reward => "reward",
            Part::Updates => "updates",
            Part::UpdatePrepare => "update_prepare",
            Part::Store => "store",
            Part::Sessions => "sessions",
            Part::Eval => "eval",
        }
    }
}

impl Timing {
    /// `secs` more of `part`.
    pub fn add(&mut self, part: Part, secs: f64) {
        let slot = match part {
            Part::Env => &mut self.env,
            Part::Act => &mut self.act,
            Part::ActRead => &mut self.act_read,
            Part::Sample => &mut self.sample,
            Part::Reward => &mut self.reward,
            Part::Updates => &mut self.updates,
            Part::UpdatePrepare => &mut self.update_prepare,
            Part::Store => &mut self.store,
            Part::Sessions => &mut self.sessions,
            Part::Eval => &mut self.eval,
        };
        *slot += secs;
    }

    /// This timing with the loop's wall-clock since `start` and the `steps` per run it trained.
    pub fn so_far(&self, start: Instant, steps: u64) -> Timing {
        Timing { total: start.elapsed().as_secs_f64(), steps, ..self.clone() }
    }

    /// What the loop spent after `earlier` (a copy of this timing taken sooner), part by part.
    pub fn since(&self, earlier: &Timing) -> Timing {
        Timing {
            env: self.env - earlier.env,
            act: self.act - earlier.act,
            act_read: self.act_read - earlier.act_read,
            sample: self.sample - earlier.sample,
            reward: self.reward - earlier.reward,
            updates: self.updates - earlier.updates,
            update_prepare: self.update_prepare - earlier.update_prepare,
            store: self.store - earlier.store,
            sessions: self.sessions - earlier.sessions,
            eval: self.eval - earlier.eval,
            total: self.total - earlier.total,
            steps: self.steps - earlier.steps,
        }
    }

    pub fn line(&self) -> String {
        let pct = |x: f64| 100.0 * x / self.total.max(1e-9);
        format!(
            "{} steps per run in {:.1} s ({:.0} steps/s per run): env {:.0}%, act {:.0}%, sample {:.0}%, reward {:.0}%, \
             updates {:.0}%, store {:.0}%, sessions {:.0}%, eval {:.0}%",
            self.steps,
            self.total,
            self.steps as f64 / self.total.max(1e-9),
            pct(self.env),
            pct(self.act),
            pct(self.sample),
            pct(self.reward),
            pct(self.updates),
            pct(self.store),
            pct(self.sessions),
            pct(self.eval)
        )
    }
}

/// Where the environment variable `QPA_STEP_TRACE` names a file, every timed part of the loop as a row
/// `part,start_ns,end_ns` of that CSV, in Unix-epoch nanoseconds: the host's side of a step laid beside a
/// device profile's timeline (`bench/profile_update.py --timeline`), to see what the device waits for.
pub struct StepTrace {
    out: std::io::BufWriter<std::fs::File>,
    /// An instant and the Unix-epoch nanoseconds at it.
    origin: (Instant, u128),
}

impl StepTrace {
    /// The trace `QPA_STEP_TRACE` asks for, `None` where it is unset; a file that cannot be made is an error
    /// naming it.
    pub fn from_env() -> Result<Option<StepTrace>> {
        let Some(path) = std::env::var_os("QPA_STEP_TRACE").filter(|p| !p.is_empty()) else { return Ok(None) };
        StepTrace::create(std::path::Path::new(&path)).map(Some)
    }

    /// A trace into a new file at `path`, its header written.
    pub fn create(path: &std::path::Path) -> Result<StepTrace> {
        let named = |e: std::io::Error| TrainError::msg(format!("QPA_STEP_TRACE: cannot write {}: {e}", path.display()));
        let file = std::fs::File::create(path).map_err(named)?;
        let epoch = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
        let mut out = std::io::BufWriter::new(file);
        use std::io::Write as _;
        writeln!(out, "part,start_ns,end_ns").map_err(named)?;
        Ok(StepTrace { out, origin: (Instant::now(), epoch) })
    }

    /// `part` from `start`, `secs` long.
    pub fn record(&mut self, part: Part, start: Instant, secs: f64) {
        use std::io::Write as _;
        let from = self.origin.1 as i128 + start.saturating_duration_since(self.origin.0).as_nanos() as i128;
        // (a row the disk refuses is lost from the trace; the training goes on)
        let _ = writeln!(self.out, "{},{from},{}", part.name(), from + (secs * 1e9) as i128);
    }
}

/// The end of a training loop, finished or stopped: the progress bar cleared, every log flushed.
pub(crate) fn close(bar: &ProgressBar, logs: &mut RunLogs) -> Result<()> {
    bar.finish_and_clear();
    logs.flush()
}

/// [`TrainOptions::report_every`]'s line, when `steps` (just advanced by `e`) crossed a multiple of it.
pub(crate) fn report(opts: &TrainOptions, steps: u64, e: usize, total: u64, line: impl FnOnce() -> String) {
    if opts.report_every.is_some_and(|k| k > 0 && steps / k != steps.saturating_sub(e as u64) / k) {
        eprintln!("step {steps}/{total}: {}", line());
    }
}

pub(crate) fn progress_bar(show: bool, total: u64, runs: usize) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{{elapsed_precise}} [{{bar:40}}] {{pos}}/{{len}} steps x {runs} runs  {{per_sec}}  eta {{eta}}"
        ))
        .expect("static template"),
    );
    bar
}

/// Whether stderr is a file or pipe (a sweep group's log, a cluster job's) rather than a terminal: such a log
/// gets timing lines in place of the progress bar, and a line per feedback session phase.
pub fn stderr_is_a_log() -> bool {
    !std::io::stderr().is_terminal()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_step_trace_has_each_part_with_its_start_and_end_on_the_system_clock() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("trace.csv");
        let mut trace = StepTrace::create(&path).unwrap();
        let t0 = Instant::now();
        std::thread::sleep(std::time::Duration::from_millis(20));
        trace.record(Part::Env, t0, t0.elapsed().as_secs_f64());
        let t1 = Instant::now();
        trace.record(Part::ActRead, t1, 0.001);
        drop(trace);
        let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as i128;
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], "part,start_ns,end_ns");
        let row = |l: &str| {
            let f: Vec<&str> = l.split(',').collect();
            (f[0].to_string(), f[1].parse::<i128>().unwrap(), f[2].parse::<i128>().unwrap())
        };
        let ((p0, s0, e0), (p1, s1, e1)) = (row(lines[1]), row(lines[2]));
        assert_eq!((p0.as_str(), p1.as_str()), ("env", "act_read"));
        assert!(e0 - s0 >= 20_000_000, "the env part lasted its 20 ms: {}", e0 - s0);
        assert!(s1 >= e0 && e1 - s1 == 1_000_000, "the second part starts after the first and lasts 1 ms");
        assert!((now - e1).abs() < 60_000_000_000, "on the system clock: {e1} against {now}");
    }

    #[test]
    fn a_step_trace_that_cannot_be_written_names_its_file() {
        let e = StepTrace::create(std::path::Path::new("/nonexistent-dir/trace.csv")).err().unwrap().to_string();
        assert!(e.contains("QPA_STEP_TRACE") && e.contains("/nonexistent-dir/trace.csv"), "{e}");
    }
}
