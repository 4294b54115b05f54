//! qpa-train's one error type, [`TrainError`], and [`Context`], which adds what a function was doing to the
//! error that stopped it. Printed with `{:#}` (as the command line does, or through anyhow's `{:#}`), an
//! error reads from the outermost context in, each part after a colon; `{}` prints the outermost part.

use std::fmt;

use crate::feedback::SessionStopped;
use crate::stop::Stopped;

/// Why a training, a checkpoint, a saved agent or a log could not be made or read.
#[derive(Debug)]
pub enum TrainError {
    /// What qpa-train found wrong itself; the message names the key, value or file.
    Message(String),
    /// What a function was doing, over the error that stopped it.
    Context { context: String, source: Box<TrainError> },
    /// A run stopped on request, its checkpoint written.
    Stopped(Stopped),
    /// A feedback session ended inside its reward training by a stop request (the loop then stops).
    SessionStopped(SessionStopped),
    /// The environments.
    Env(qpa_env::EnvError),
    /// A file or the operating system.
    Io(std::io::Error),
    /// A library below qpa-train (a config, checkpoint or agent-file format, the labelling page).
    Other(Box<dyn std::error::Error + Send + Sync + 'static>),
}

pub type Result<T> = std::result::Result<T, TrainError>;

impl TrainError {
    pub fn msg(message: impl fmt::Display) -> Self {
        TrainError::Message(message.to_string())
    }

    /// The stop request this error ends with, under any contexts.
    pub fn stopped(&self) -> Option<&Stopped> {
        match self {
            TrainError::Stopped(s) => Some(s),
            TrainError::Context { source, .. } => source.stopped(),
            _ => None,
        }
    }

    /// Whether a feedback session's stop request ended it, under any contexts.
    pub fn is_session_stop(&self) -> bool {
        match self {
            TrainError::SessionStopped(_) => true,
            TrainError::Context { source, .. } => source.is_session_stop(),
            _ => false,
        }
    }

    fn part(&self) -> &dyn fmt::Display {
        match self {
            TrainError::Message(m) => m,
            TrainError::Context { context, .. } => context,
            TrainError::Stopped(s) => s,
            TrainError::SessionStopped(s) => s,
            TrainError::Env(e) => e,
            TrainError::Io(e) => e,
            TrainError::Other(e) => e,
        }
    }
}

impl fmt::Display for TrainError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.part())?;
        if f.alternate() {
            let mut next = std::error::Error::source(self);
            while let Some(e) = next {
                write!(f, ": {e}")?;
                next = e.source();
            }
        }
        Ok(())
    }
}

impl std::error::Error for TrainError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            TrainError::Context { source, .. } => Some(source.as_ref()),
            TrainError::Env(e) => e.source(),
            TrainError::Io(e) => e.source(),
            TrainError::Other(e) => e.source(),
            TrainError::Message(_) | TrainError::Stopped(_) | TrainError::SessionStopped(_) => None,
        }
    }
}

impl From<Stopped> for TrainError {
    fn from(s: Stopped) -> Self {
        TrainError::Stopped(s)
    }
}

impl From<SessionStopped> for TrainError {
    fn from(s: SessionStopped) -> Self {
        TrainError::SessionStopped(s)
    }
}

impl From<qpa_env::EnvError> for TrainError {
    fn from(e: qpa_env::EnvError) -> Self {
        TrainError::Env(e)
    }
}

impl From<std::io::Error> for TrainError {
    fn from(e: std::io::Error) -> Self {
        TrainError::Io(e)
    }
}

/// The libraries below qpa-train whose errors pass through it as they are.
macro_rules! other_errors {
    ($($t:ty),* $(,)?) => {
        $(impl From<$t> for TrainError {
            fn from(e: $t) -> Self {
                TrainError::Other(Box::new(e))
            }
        })*
    };
}
other_errors!(
    qpa_core::CoreError,
    qpa_learn::LearnError,
    qpa_human::HumanError,
    toml::de::Error,
    toml::ser::Error,
    postcard::Error,
    serde_json::Error,
    safetensors::SafeTensorError,
    std::num::ParseIntError,
    std::num::ParseFloatError,
);

/// What a function was doing when a call failed, added to that call's error (anyhow's `Context`).
pub trait Context<T> {
    fn context(self, context: impl fmt::Display) -> Result<T>;
    fn with_context<C: fmt::Display>(self, context: impl FnOnce() -> C) -> Result<T>;
}

impl<T, E: Into<TrainError>> Context<T> for std::result::Result<T, E> {
    fn context(self, context: impl fmt::Display) -> Result<T> {
        self.map_err(|e| TrainError::Context { context: context.to_string(), source: Box::new(e.into()) })
    }

    fn with_context<C: fmt::Display>(self, context: impl FnOnce() -> C) -> Result<T> {
        self.map_err(|e| TrainError::Context { context: context().to_string(), source: Box::new(e.into()) })
    }
}

impl<T> Context<T> for Option<T> {
    fn context(self, context: impl fmt::Display) -> Result<T> {
        self.ok_or_else(|| TrainError::msg(context))
    }

    fn with_context<C: fmt::Display>(self, context: impl FnOnce() -> C) -> Result<T> {
        self.ok_or_else(|| TrainError::msg(context()))
    }
}

/// A [`TrainError::Message`] from a format string.
#[macro_export]
macro_rules! err {
    ($($arg:tt)*) => {
        $crate::error::TrainError::Message(format!($($arg)*))
    };
}

/// Return a [`TrainError::Message`] from a format string.
#[macro_export]
macro_rules! bail {
    ($($arg:tt)*) => {
        return Err($crate::err!($($arg)*))
    };
}
