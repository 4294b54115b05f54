"""qpa: preference-based RL batched over runs. ``python -m qpa train --config ...`` runs the Rust trainer
(the ``_qpa`` extension) in this Python process, with ``jax_env`` for the MJX tasks. ``qpa.Policy(run_dir)``
loads a run's saved policy: ``policy(obs)`` maps a numpy batch ``[n, obs_dim]`` to actions ``[n, act_dim]``."""

from qpa._qpa import Policy, main

__all__ = ["Policy", "main"]
