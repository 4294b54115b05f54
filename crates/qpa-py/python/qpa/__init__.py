"""qpa: preference-based RL batched over runs. ``python -m qpa train --config ...`` runs the Rust trainer
(the ``_qpa`` extension) in this Python process, with ``jax_env`` for the MJX tasks. ``qpa.Policy(run_dir)``
loads a run's saved policy: ``policy(obs)`` maps a numpy batch ``[n, obs_dim]`` to actions ``[n, act_dim]``."""

import os

# The trainer imports jax_env and runs host_env/worker.py from QPA_PYTHON_PATH: where they are installed beside
# this package (the wheel, the GPU tarball), that folder, unless the user named another.
_beside = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if all(os.path.isdir(os.path.join(_beside, d)) for d in ("jax_env", "host_env")):
    os.environ.setdefault("QPA_PYTHON_PATH", _beside)

from qpa._qpa import Policy, main  # noqa: E402

__all__ = ["Policy", "main"]
