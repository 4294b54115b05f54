#!/usr/bin/env bash
# The wheel installs into a fresh venv and trains from it (issue: "a wheel to install"): builds the CPU wheel
# (crates/qpa-py/wheel.sh, dev profile, sharing cargo test's build), installs it with pip into a new venv
# outside the source tree, trains configs/nav2d_sac.toml (one seed, shortened) with the `qpa` command from a
# folder outside the tree, and loads the saved policy with `qpa.Policy`. Usage: bash tests/wheel.sh PYTHON
# (an interpreter with maturin installed; tests/run.sh passes its venv's).
set -euo pipefail
cd "$(dirname "$0")/.."
repo=$PWD
python=${1:?an interpreter with maturin}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
rm -f dist/qpa-*.whl
PYO3_PYTHON="$python" bash crates/qpa-py/wheel.sh "" dev
wheel=$(ls dist/qpa-*-cp39-abi3-*.whl)
# the installed package alone from here: no PYTHONPATH (tests/run.sh's names its venv, whose numpy pip would
# then count as installed) and no QPA_PYTHON_PATH
unset PYTHONPATH QPA_PYTHON_PATH
python3 -m venv "$tmp/venv"
"$tmp/venv/bin/python" -m pip install -q --disable-pip-version-check "$wheel"
cd "$tmp"
"$tmp/venv/bin/qpa" train --config "$repo/configs/nav2d_sac.toml" \
  --set 'run.seeds=[0]' --set run.total_steps=1500 --set run.eval_every=750 --out "$tmp/runs" --quiet
run=$(ls -d "$tmp"/runs/*/)
rows=$(($(wc -l < "$run/eval.csv") - 1))
[ "$rows" -ge 2 ] || { echo "tests/wheel.sh: $run/eval.csv has $rows evaluation rows, expected 2 or more" >&2; exit 1; }
"$tmp/venv/bin/python" - "$run" <<'PY'
import sys

import numpy as np

import qpa

policy = qpa.Policy(sys.argv[1])
actions = policy(np.zeros((4, 2), dtype=np.float32))
assert actions.shape == (4, 2), actions.shape
assert np.isfinite(actions).all(), actions
print(f"tests/wheel.sh: the installed wheel trained {sys.argv[1]} and its policy acts: {actions.shape}")
PY
