//! `qpa`: train preference-based RL agents, many runs batched at once.

fn main() -> std::process::ExitCode {
    std::process::ExitCode::from(qpa_cli::cli::run(std::env::args()) as u8)
}
