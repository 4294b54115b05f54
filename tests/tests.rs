//! Integration tests of qpa, compiled as one binary. Each module is one behaviour area.

mod batching;
mod bridge;
mod cli;
mod distribute;
mod host;
mod human;
mod learning;
mod methods;
mod preferences;
mod report;
mod resume;
mod saved;
mod util;
