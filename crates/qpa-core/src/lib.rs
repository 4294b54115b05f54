//! qpa-core: the types every other crate shares. Configs, random streams, replay buffers, and (next) the
//! scripted teacher, preference buffer and query selection. No burn, no pyo3: this crate is plain data and
//! plain arithmetic, tested on its own.

pub mod config;
pub mod error;
pub mod replay;
pub mod rng;

pub use error::{CoreError, Result};
