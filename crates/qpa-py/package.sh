#!/usr/bin/env bash
# Build the qpa extension for a GPU box and lay it out as an importable package in dist/qpa-gpu/:
#   dist/qpa-gpu/qpa/{__init__,__main__}.py, qpa/_qpa.abi3.so, jax_env/, host_env/
# Usage: bash crates/qpa-py/package.sh [cargo features, default "cuda,vulkan,kernel-cache"]
set -euo pipefail
cd "$(dirname "$0")/../.."
features="${1:-cuda,vulkan,kernel-cache}"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/qpa-target}"
export PYO3_PYTHON="${PYO3_PYTHON:-python3}"
cargo build --release -p qpa-py --features "$features"
out=dist/qpa-gpu
rm -rf "$out" && mkdir -p "$out/qpa"
cp crates/qpa-py/python/qpa/*.py "$out/qpa/"
cp "$CARGO_TARGET_DIR/release/lib_qpa.so" "$out/qpa/_qpa.abi3.so"
cp -r jax_env "$out/jax_env" && cp -r host_env "$out/host_env" && find "$out" -name __pycache__ -prune -exec rm -rf {} +
strip "$out/qpa/_qpa.abi3.so"
tar -C dist -cJf dist/qpa-gpu.tar.xz qpa-gpu
du -sh "$out" dist/qpa-gpu.tar.xz
