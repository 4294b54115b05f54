"""walker_walk and walker_run (dm_control ``suite/walker.py``) on MJX.

Observation (24): for every body but the world, the xx and xz entries of its orientation matrix (14),
the torso height (1), and qvel (9). Reward: standing (torso height tolerance, bounds [1.2, ∞), margin 0.6)
and uprightness combined with the horizontal speed of the torso's subtree (tolerance from the target
speed, linear, value 0.5 at half the speed). Control step 0.025 s = 10 physics steps; reset randomises
the joints as dm_control does and starts at rest.
"""

import jax
import jax.numpy as jnp
from mujoco import mjx

from jax_env.base import MjxTask, Solver, body_id, randomize_joints, sensor_slice, tolerance

STAND_HEIGHT = 1.2


class Walker(MjxTask):
    domain = "walker"
    n_substeps = 10
    fast_solver = Solver(iterations=2, ls_iterations=5)

    def __init__(self, speed: float, solver: str = "fast", impl: str = "jax", worlds: int = 1):
        self.speed = speed
        super().__init__(solver, impl, worlds)

    def setup(self) -> None:
        self._torso = body_id(self.mj_model, "torso")
        self._vel = sensor_slice(self.mj_model, "torso_subtreelinvel")

    def init(self, key: jax.Array) -> mjx.Data:
        qpos = randomize_joints(self.mj_model, jnp.asarray(self.mj_model.qpos0), key)
        return self.data_at(qpos)

    def observe(self, data: mjx.Data) -> jax.Array:
        orient = data.xmat[1:][:, 0, [0, 2]].reshape(-1)  # [xx, xz] per body
        height = data.xpos[self._torso, 2][None]
        return jnp.concatenate([orient, height, data.qvel]).astype(jnp.float32)

    def reward(self, data: mjx.Data) -> jax.Array:
        height = data.xpos[self._torso, 2]
        standing = tolerance(height, bounds=(STAND_HEIGHT, float("inf")), margin=STAND_HEIGHT / 2)
        upright = (1.0 + data.xmat[self._torso, 2, 2]) / 2.0
        stand = (3.0 * standing + upright) / 4.0
        speed = data.sensordata[self._vel][0]
        move = tolerance(speed, bounds=(self.speed, float("inf")), margin=self.speed / 2, value_at_margin=0.5, sigmoid="linear")
        return stand * (5.0 * move + 1.0) / 6.0
