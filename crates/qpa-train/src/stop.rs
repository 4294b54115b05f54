//! A stop request from outside: SIGINT (Ctrl-C) or SIGTERM (`timeout`, a batch scheduler's preemption).
//! The first one asks the training loop to save a checkpoint at its next step and exit; a second one, a
//! second or more later, ends the process at once (the signal's default action), for a user who will not
//! wait. One that comes sooner is the same request again: coreutils' `timeout` signals its child and then
//! its whole process group, the child included, and when the child's handler ran between the two (a
//! loaded machine) the second used to end it before its checkpoint.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use signal_hook::consts::{SIGINT, SIGTERM};

/// A stop signal this soon after the first is the same request sent twice, not a user's second one.
pub const SAME_REQUEST: Duration = Duration::from_secs(1);

struct Flags {
    /// Set [`SAME_REQUEST`] after the first SIGINT/SIGTERM (by a watcher thread); a signal that finds it
    /// set takes the default action.
    any: Arc<AtomicBool>,
    /// Which signal that was (0: none).
    which: Arc<AtomicUsize>,
}

fn flags() -> &'static Flags {
    static FLAGS: OnceLock<Flags> = OnceLock::new();
    FLAGS.get_or_init(|| Flags { any: Arc::new(AtomicBool::new(false)), which: Arc::new(AtomicUsize::new(0)) })
}

/// Route SIGINT and SIGTERM to [`requested`] for the rest of the process; calling it again does nothing.
/// Environment workers run in process groups of their own, so a terminal's Ctrl-C or `timeout`'s signal
/// to the group reaches only the trainer, which still needs them to save their states.
pub fn install() -> std::io::Result<()> {
    static INSTALLED: OnceLock<std::io::Result<()>> = OnceLock::new();
    let r = INSTALLED.get_or_init(|| {
        let f = flags();
        for sig in [SIGINT, SIGTERM] {
            // registered first, so it runs before this signal is recorded: only a later signal ends us
            signal_hook::flag::register_conditional_default(sig, f.any.clone())?;
            signal_hook::flag::register_usize(sig, f.which.clone(), sig as usize)?;
        }
        // (the handlers only record; the arming waits here, outside them)
        let (which, any) = (f.which.clone(), f.any.clone());
        std::thread::Builder::new().name("qpa-stop".into()).spawn(move || {
            while which.load(Ordering::SeqCst) == 0 {
                std::thread::sleep(Duration::from_millis(50));
            }
            std::thread::sleep(SAME_REQUEST);
            any.store(true, Ordering::SeqCst);
        })?;
        Ok(())
    });
    match r {
        Ok(()) => Ok(()),
        Err(e) => Err(std::io::Error::new(e.kind(), e.to_string())),
    }
}

/// The signal that asked to stop, if one did.
pub fn requested() -> Option<Signal> {
    match flags().which.load(Ordering::SeqCst) {
        0 => None,
        s => Some(Signal(s as i32)),
    }
}

/// A stop signal's number, named as shells name it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Signal(pub i32);

impl Signal {
    pub fn name(self) -> &'static str {
        match self.0 {
            SIGINT => "SIGINT",
            SIGTERM => "SIGTERM",
            _ => "a signal",
        }
    }

    /// The exit code shells give a process ended by this signal (128 + its number).
    pub fn exit_code(self) -> i32 {
        128 + self.0
    }
}

/// The error a run stopped on request ends with: its checkpoint is written (when it has one).
#[derive(Debug)]
pub struct Stopped {
    pub signal: Signal,
    /// The step per run it stopped at (`None`: a pool of group processes, each at its own).
    pub step: Option<u64>,
    pub checkpoint: Option<std::path::PathBuf>,
    /// It came while a human-labelling session waited for answers (that session was withdrawn).
    pub labelling: bool,
}

impl std::fmt::Display for Stopped {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "stopped by {}", self.signal.name())?;
        if let Some(step) = self.step {
            write!(f, " at step {step}")?;
        }
        if self.labelling {
            return write!(
                f,
                " during a labelling session, which was withdrawn: the answers given are in the label log, and a \
                 resumed sweep (from its group's last checkpoint, where it made one) shows only the pairs still open"
            );
        }
        match &self.checkpoint {
            Some(p) => write!(f, "; checkpoint written to {}: `qpa sweep --resume` goes on from there", p.display()),
            None => write!(f, "; the logs so far are kept, no checkpoint was made (`qpa train` makes none; `qpa sweep` does)"),
        }
    }
}

impl std::error::Error for Stopped {}
