//! qpa-learn: burn networks and losses, batched over independent runs (a leading run dimension `R` on every
//! parameter and optimizer state). Backend-agnostic: the device is a runtime value picked once, by the
//! binary, through [`device::select`].

pub mod device;
pub mod entropy;
pub mod error;
pub mod init;
pub mod losses;
pub mod nets;
pub mod params;
pub mod reward;
pub mod sac;
pub mod snapshot;

pub use error::{LearnError, Result};
