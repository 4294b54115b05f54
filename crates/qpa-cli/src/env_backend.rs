//! Which physics backend a group's environments get: `env.backend` as written, except that `auto` on a
//! DMC task is decided here, where the run batch is known and JAX can be asked for a GPU
//! ([`qpa_core::config::EnvConfig::dmc_backend`]). Each distinct decision is printed once per process.

use std::sync::Mutex;

use qpa_core::config::Config;

static LOGGED: Mutex<Vec<String>> = Mutex::new(Vec::new());

/// The backend name for `batch` training environments of `cfg`'s task.
pub(crate) fn choose(cfg: &Config, batch: usize) -> &'static str {
    let choice = cfg.env.dmc_backend(&cfg.run.task, batch, || match qpa_env::jax_has_gpu() {
        Ok(gpu) => gpu,
        Err(e) => {
            eprintln!("env.backend = auto: could not ask JAX for a GPU ({e}); taking none");
            false
        }
    });
    if !choice.reason.is_empty() {
        let line = format!("env.backend = auto: {} for {} ({})", choice.backend.name(), cfg.run.task, choice.reason);
        let mut logged = LOGGED.lock().unwrap_or_else(|p| p.into_inner());
        if !logged.contains(&line) {
            eprintln!("{line}");
            logged.push(line);
        }
    }
    choice.backend.name()
}
