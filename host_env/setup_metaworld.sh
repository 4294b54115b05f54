#!/usr/bin/env bash
# Make the MetaWorld venv the host backend's MetaWorld workers run under (metaworld 3.1.1 pins mujoco 3.3.0,
# which cannot share the main venv with MJX's mujoco 4). Idempotent: when the venv was made from the same
# requirements it returns at once without calling pip.
#   QPA_METAWORLD_VENV  where (default ~/.cache/qpa-metaworld-venv; its bin/python is env.python's default
#                       for the MetaWorld tasks, or set QPA_METAWORLD_PYTHON to it)
#   QPA_BASE_PYTHON     the interpreter that makes it (default python3; Python >= 3.9)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
venv="${QPA_METAWORLD_VENV:-$HOME/.cache/qpa-metaworld-venv}"
req="$here/requirements-metaworld.txt"
stamp="$venv/.qpa-requirements"
if [ -x "$venv/bin/python" ] && [ -f "$stamp" ] && cmp -s "$req" "$stamp"; then
  exit 0
fi
if [ ! -x "$venv/bin/python" ]; then
  "${QPA_BASE_PYTHON:-python3}" -m venv "$venv"
fi
"$venv/bin/python" -m pip install -q --disable-pip-version-check -r "$req"
"$venv/bin/python" -c "import metaworld, gymnasium" # fails loudly here rather than in a run
cp "$req" "$stamp"
echo "MetaWorld venv ready: $venv/bin/python" >&2
