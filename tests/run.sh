#!/usr/bin/env bash
# The test command of qpa (README, "Tests"): sets up what the tests need and runs all of them on the CPU.
# Safe on a fresh machine: cargo fetches the crates and pip the Python packages; the cargo target dir and
# the Python venv are cached outside the clone (QPA_VENV, default ~/.cache/qpa-venv).
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/qpa-target}"
venv="${QPA_VENV:-$HOME/.cache/qpa-venv}"
if ! command -v cargo >/dev/null; then
  echo "cargo not found: install Rust >= 1.95 (rustup, or your distribution's rustc/cargo)" >&2
  exit 1
fi
# Python side: jax_env, the interpreter the qpa binary embeds, and gymnasium for the host backend's gym tasks.
# ray: the driver of `qpa sweep --ray` and the local cluster of its test (tests/distribute.rs).
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
# maturin: the wheel's build (tests/wheel.sh).
"$venv/bin/python" -m pip install -q --disable-pip-version-check -r jax_env/requirements.txt -r host_env/requirements.txt -r python/requirements.txt \
  -r crates/qpa-py/requirements-build.txt
# MetaWorld runs in its own venv (host backend workers); made once, then this returns at once.
bash host_env/setup_metaworld.sh
site=$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
export PYO3_PYTHON="$venv/bin/python"
export PYTHONPATH="$site:$PWD${PYTHONPATH:+:$PYTHONPATH}"
# The labelling page's tests (tests/human.rs, jax_env/tests/test_render.py): MuJoCo renders on the CPU
# through OSMesa (libosmesa6); Debian's chromium and playwright-core from npm drive the page (never
# `playwright install`: it downloads its own browser build).
# Only the missing ones are installed: a node/npm from elsewhere (NodeSource) conflicts with Debian's
# nodejs and npm packages, and asking for them anyway fails the whole install.
missing=()
[ -x /usr/bin/chromium ] || missing+=(chromium)
command -v node >/dev/null || missing+=(nodejs)
command -v npm >/dev/null || missing+=(npm)
ldconfig -p | grep libOSMesa >/dev/null || missing+=(libosmesa6)
if [ ${#missing[@]} -gt 0 ]; then
  if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
    echo "tests: installing ${missing[*]} with apt-get (the labelling page's browser test drives Debian's chromium with node; MuJoCo renders through libOSMesa)" >&2
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    echo "the labelling-page tests need /usr/bin/chromium, node, npm and libOSMesa (Debian: apt-get install chromium nodejs npm libosmesa6)" >&2
    exit 1
  fi
fi
export MUJOCO_GL=osmesa
if ! cmp -s tests/browser/package-lock.json tests/browser/node_modules/.qpa-installed-lock; then
  npm ci --prefix tests/browser --no-audit --no-fund --loglevel=error
  cp tests/browser/package-lock.json tests/browser/node_modules/.qpa-installed-lock
fi
# Every stage runs, whatever an earlier one gave (a pytest failure must not hide the cargo tests, nor one
# failing test binary the others); the last line says which failed.
failed=()
stage() {
  local name=$1; shift
  echo "tests: == $name" >&2
  "$@" || failed+=("$name (exit $?)")
}
# (-n: the tests spread over the cores, up to 4 processes: most of their time is MJX programs compiling on one
# core each, and 2 processes took a warm run from ~7.5 to 3.9 min on 2 cores; --durations: the slowest named)
stage pytest "$venv/bin/python" -m pytest -n auto --maxprocesses 4 --durations=12 jax_env/tests host_env/tests bench/tests
# default members: everything but the abi3 extension (crates/qpa-py), which is built on its own
stage "cargo test" cargo test --locked --no-fail-fast "$@"
# The GPU box's train stage (bench/gpu_call.sh: stop, in-call resume, the runs archive) on the CPU build that
# cargo test just made, so a broken stage is found here rather than in a device call (~40 s; skipped when
# arguments pick cargo tests)
if [ $# -eq 0 ]; then
  stage "train stage" bash bench/train_stage_on_cpu.sh "$CARGO_TARGET_DIR/debug/qpa"
  # the wheel: built, installed into a fresh venv, a nav2d run trained from it and its policy loaded (~1 min
  # after cargo test's build; skipped like the train stage)
  stage wheel bash tests/wheel.sh "$venv/bin/python"
fi
if [ ${#failed[@]} -gt 0 ]; then
  echo "tests: ${#failed[@]} stage(s) failed: ${failed[*]}" >&2
  exit 1
fi
echo "tests: every stage passed" >&2
