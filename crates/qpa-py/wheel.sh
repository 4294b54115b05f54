#!/usr/bin/env bash
# Build the qpa wheel into dist/ with maturin: `qpa-0.1.0-cp39-abi3-manylinux_*_x86_64.whl`, one file for every
# CPython >= 3.9, giving the `qpa` command and the Python module (`qpa`, `qpa.Policy`) with jax_env and host_env
# beside it. `pip install dist/qpa-*.whl` then trains from any folder: the package points the trainer at its own
# jax_env and host_env (QPA_PYTHON_PATH, unless set). The physics packages come apart: `pip install
# 'qpa[dmc]'`'s extra, or jax_env/requirements.txt.
# Usage: bash crates/qpa-py/wheel.sh [cargo features, default none: the CPU build; e.g. cuda,vulkan,kernel-cache]
#        [cargo profile, default release]. maturin is taken from $PYO3_PYTHON's environment (pip install maturin).
set -euo pipefail
cd "$(dirname "$0")/../.."
features=${1:-}
profile=${2:-release}
python=${PYO3_PYTHON:-python3}
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/qpa-target}"
if ! "$python" -m maturin --version >/dev/null 2>&1; then
  echo "wheel.sh: maturin is not installed for $python (pip install 'maturin>=1.5,<2')" >&2
  exit 1
fi
# maturin packs python-source's folders and does not follow links: jax_env and host_env are copied in for the
# build (without their tests) and removed after it
stage=crates/qpa-py/python
clean() { rm -rf "$stage/jax_env" "$stage/host_env"; }
trap clean EXIT
clean
for d in jax_env host_env; do
  cp -r "$d" "$stage/$d"
  rm -rf "$stage/$d/tests"
  find "$stage/$d" -name __pycache__ -prune -exec rm -rf {} +
done
args=(build -m crates/qpa-py/Cargo.toml --profile "$profile" --strip --out dist --interpreter "$python")
[ -n "$features" ] && args+=(--features "$features")
"$python" -m maturin "${args[@]}"
