"""jax_env: the DMC locomotion tasks of the QPA paper on batched MuJoCo physics.

One task per file, each a pure ``reset(key) -> State`` / ``step(state, action) -> State`` pair on
``mujoco.mjx`` (MuJoCo Playground's ``mjx_env`` shape), with dm_control's observations, rewards, control
timesteps and reset distributions. ``batch.BatchEnv`` is what the Rust trainer drives: one call steps every
environment of every run, resets finished ones and returns host arrays.
"""

import contextlib
import io

# MJX prints "Failed to import warp: ..." (and the same for mujoco_warp) on stdout at its first import when
# MuJoCo Warp is not installed (mujoco/mjx/warp/__init__.py): once per process, so every environment worker
# of a sweep repeated it. jax_env gives the reason itself where Warp is asked for (warp_impl.require_warp),
# so that first import is made here, quietly; an import error of MJX itself is raised as usual.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401

from jax_env.registry import TASKS, make_task  # noqa: E402

__all__ = ["TASKS", "make_task"]
