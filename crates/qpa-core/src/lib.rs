//! qpa-core: the types every other crate shares. Configs, random streams, replay buffers, the query
//! buffer and segments, the scripted teacher, the preference buffer and query selection. No burn, no
//! pyo3: this crate is plain data and plain arithmetic, tested on its own.

pub mod config;
pub mod error;
pub mod preference;
pub mod query;
pub mod replay;
pub mod replay_segments;
pub mod rng;
pub mod segments;
pub mod teacher;

pub use error::{CoreError, Result};
