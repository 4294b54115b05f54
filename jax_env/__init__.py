"""jax_env: the DMC locomotion tasks of the QPA paper on batched MuJoCo physics.

One task per file, each a pure ``reset(key) -> State`` / ``step(state, action) -> State`` pair on
``mujoco.mjx`` (MuJoCo Playground's ``mjx_env`` shape), with dm_control's observations, rewards, control
timesteps and reset distributions. ``batch.BatchEnv`` is what the Rust trainer drives: one call steps every
environment of every run, resets finished ones and returns host arrays.
"""

from jax_env.registry import TASKS, make_task

__all__ = ["TASKS", "make_task"]
