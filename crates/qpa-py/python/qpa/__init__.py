"""qpa: preference-based RL batched over runs. ``python -m qpa train --config ...`` runs the Rust trainer
(the ``_qpa`` extension) in this Python process, with ``jax_env`` for the MJX tasks."""

from qpa._qpa import main

__all__ = ["main"]
