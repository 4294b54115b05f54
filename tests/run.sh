#!/usr/bin/env bash
# The test command of qpa (README, "Tests"): sets up what the tests need and runs all of them on the CPU.
# Safe on a fresh machine: cargo fetches the crates; the cargo target dir is cached outside the clone.
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/qpa-target}"
if ! command -v cargo >/dev/null; then
  echo "cargo not found: install Rust >= 1.95 (rustup, or your distribution's rustc/cargo)" >&2
  exit 1
fi
cargo test --workspace --locked "$@"
