"""quadruped_walk and quadruped_run (dm_control ``suite/quadruped.py``, task ``Move``) on MJX.

Model: the XML is dm_control's own ``make_model(floor_size=20 s * speed)`` output, i.e. quadruped.xml
without the terrain height field, the rangefinders, the four walls, the ball and the target (the same string
dm_control compiles for walk and run; MJX has no height-field/cylinder collision, so the surgery is needed).

Observation (78), dm_control's ``_common_observations`` in key order: egocentric state = the 16 leg hinge
positions, their 16 velocities and the 12 actuator activations (44); the torso velocimeter (3); torso zz
(1); the IMU, i.e. the accelerometer and gyro sensors in sensor order (6); arcsinh of the force then torque
sensors at the four toes (24). The accelerometer and force/torque readings depend on the constraint
solution, so they match dm_control only with dm_control's solver settings (``solver="dm_control"``); with
the fast solver they are those of a less converged solve. Every sensor here is computed by MJX itself.

Reward: move (velocimeter x, bounds [speed, ∞), linear margin ``speed``, 0.5 at the margin) × upright
(torso zz, bounds [1, ∞), linear margin 2, 0 at the margin: dm_control's deviation angle 0). Control step
0.02 s = 4 physics steps of 0.005 s.

Reset: dm_control's ``_find_non_contacting_height``: a uniformly random orientation (normalised normal
4-vector), joints at qpos0, the root at (0, 0, z) with z = 0, 0.01, 0.02, ... until no contact, then a
forward pass at rest. Contact is ``base.contact_at`` (some MJX candidate contact with
``dist < includemargin``), which is dm_control's ``ncon > 0`` for this model (no geom margins or gaps) up to
float32 against float64 distances. As in dm_control the search gives up after 10000 heights (dm_control
raises; here the last height is kept). The draws come from JAX's PRNG: same distribution, not the same
numbers.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from jax_env.base import MjxTask, Solver, body_id, contact_at, sensor_slice, tolerance

WALK_SPEED = 0.5
RUN_SPEED = 5.0
TIME_LIMIT = 20.0  # dm_control's default (s): sets the floor size, as in dm_control
HEIGHT_STEP = 0.01
MAX_HEIGHTS = 10000


def _sensor_indices(model: mujoco.MjModel, *types: mujoco.mjtSensor) -> np.ndarray:
    """sensordata indices of every sensor of the given types, in sensor order (dm_control's lookup)."""
    ids = np.nonzero(np.isin(model.sensor_type, [int(t) for t in types]))[0]
    return np.concatenate([np.arange(model.sensor_adr[i], model.sensor_adr[i] + model.sensor_dim[i]) for i in ids])


class Quadruped(MjxTask):
    domain = "quadruped"
    n_substeps = 4
    fast_solver = Solver(iterations=4, ls_iterations=8)

    def __init__(self, speed: float, solver: str = "fast", impl: str = "jax", worlds: int = 1):
        self.speed = speed
        super().__init__(solver, impl, worlds)

    def edit_xml(self, xml: str) -> str:
        from dm_control.suite import quadruped

        out = quadruped.make_model(floor_size=TIME_LIMIT * self.speed, terrain=False, rangefinders=False, walls_and_ball=False)
        return out.decode() if isinstance(out, bytes) else out

    def setup(self) -> None:
        m = self.mj_model
        if m.jnt_type[0] != mujoco.mjtJoint.mjJNT_FREE or m.jnt_qposadr[0] != 0:
            raise ValueError("quadruped: expected the free root joint first")
        if m.geom_margin.any() or m.geom_gap.any() or m.npair:
            raise ValueError("quadruped: contact_at matches dm_control's ncon only without margins, gaps, pairs")
        hinges = np.nonzero(m.jnt_type == mujoco.mjtJoint.mjJNT_HINGE)[0]
        self._hinge_qpos = jnp.asarray(m.jnt_qposadr[hinges])
        self._hinge_qvel = jnp.asarray(m.jnt_dofadr[hinges])
        self._torso = body_id(m, "torso")
        self._velocimeter = sensor_slice(m, "velocimeter")
        S = mujoco.mjtSensor
        self._imu = jnp.asarray(_sensor_indices(m, S.mjSENS_GYRO, S.mjSENS_ACCELEROMETER))
        self._force_torque = jnp.asarray(_sensor_indices(m, S.mjSENS_FORCE, S.mjSENS_TORQUE))

    def init(self, key: jax.Array) -> mjx.Data:
        quat = jax.random.normal(key, (4,))
        qpos = jnp.asarray(self.mj_model.qpos0).at[3:7].set(quat / jnp.linalg.norm(quat))

        def at_height(k):
            return qpos.at[:3].set(jnp.stack([0.0, 0.0, k * HEIGHT_STEP]).astype(qpos.dtype))

        def again(carry):
            k, touching = carry
            return touching & (k < MAX_HEIGHTS - 1)

        def up(carry):
            k, _ = carry
            return k + 1, contact_at(self.mx_jax, at_height(k + 1))

        k0 = jnp.zeros((), jnp.int32)
        k, _ = jax.lax.while_loop(again, up, (k0, contact_at(self.mx_jax, at_height(k0))))
        return self.data_at(at_height(k))

    def observe(self, data: mjx.Data) -> jax.Array:
        return jnp.concatenate(
            [
                data.qpos[self._hinge_qpos],
                data.qvel[self._hinge_qvel],
                data.act,
                data.sensordata[self._velocimeter],
                data.xmat[self._torso, 2, 2][None],
                data.sensordata[self._imu],
                jnp.arcsinh(data.sensordata[self._force_torque]),
            ]
        ).astype(jnp.float32)

    def reward(self, data: mjx.Data) -> jax.Array:
        move = tolerance(
            data.sensordata[self._velocimeter][0],
            bounds=(self.speed, float("inf")),
            margin=self.speed,
            value_at_margin=0.5,
            sigmoid="linear",
        )
        upright = tolerance(data.xmat[self._torso, 2, 2], bounds=(1.0, float("inf")), sigmoid="linear", margin=2.0, value_at_margin=0.0)
        return upright * move
