"""cheetah_run (dm_control ``suite/cheetah.py``) on MJX.

Observation (17): qpos without the horizontal root position (8) and qvel (9). Reward: the torso
subtree's forward speed as a linear tolerance from 10 m/s (0 at standstill). Control step = physics
step (0.01 s). Reset: limited joints uniform in their ranges, then 200 physics steps with zero control to
settle, as dm_control does.
"""

import jax
import jax.numpy as jnp
from mujoco import mjx

from jax_env.base import MjxTask, Solver, physics_step, sensor_slice, tolerance

RUN_SPEED = 10.0
SETTLE_STEPS = 200


class Cheetah(MjxTask):
    domain = "cheetah"
    n_substeps = 1
    fast_solver = Solver(iterations=4, ls_iterations=8)

    def setup(self) -> None:
        self._vel = sensor_slice(self.mj_model, "torso_subtreelinvel")

    def init(self, key: jax.Array) -> mjx.Data:
        m = self.mj_model
        limited = jnp.asarray(m.jnt_limited == 1)
        lo, hi = jnp.asarray(m.jnt_range[:, 0]), jnp.asarray(m.jnt_range[:, 1])
        draw = jax.random.uniform(key, (m.njnt,), minval=lo, maxval=hi)
        # every cheetah joint is a hinge or slide with one qpos (dm_control asserts nq == njnt)
        return self.settle(jnp.where(limited, draw, jnp.asarray(m.qpos0)))

    def settle(self, qpos: jax.Array) -> mjx.Data:
        """dm_control's cheetah reset from its randomised ``qpos``: 200 physics steps at zero control."""
        m = self.mj_model
        zero = jnp.zeros(m.nu)
        if self.impl == "jax":
            # dm_control's reset: a forward pass at qpos0, then the task writes qpos without one, so the first
            # of its 200 settling steps (`mj_step2`) integrates from the random qpos with qpos0's dynamics
            at0 = self.data_at(jnp.asarray(m.qpos0))
            data = mjx.euler(self.mx, at0.replace(qpos=qpos, ctrl=zero))
            data = physics_step(self.mx, data, zero, SETTLE_STEPS - 1)
        else:
            # MuJoCo Warp has no separate integration step here: 200 whole steps from the random qpos
            data = physics_step(self.mx, self.data_at(qpos), zero, SETTLE_STEPS)
        # and reset_context's closing forward pass
        data = mjx.forward(self.mx, data)
        return data.replace(time=jnp.zeros_like(data.time))

    def observe(self, data: mjx.Data) -> jax.Array:
        return jnp.concatenate([data.qpos[1:], data.qvel]).astype(jnp.float32)

    def reward(self, data: mjx.Data) -> jax.Array:
        speed = data.sensordata[self._vel][0]
        return tolerance(speed, bounds=(RUN_SPEED, float("inf")), margin=RUN_SPEED, value_at_margin=0.0, sigmoid="linear")
