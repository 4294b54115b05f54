"""humanoid_stand (dm_control ``suite/humanoid.py``, move_speed 0, egocentric features) on MJX.

Observation (67), in dm_control's key order: joint angles, i.e. qpos past the free root (21); head height
(1); hands and feet relative to the torso in the torso frame, left hand, left foot, right hand, right foot
(12); the torso z-axis's world components, i.e. the bottom row of its orientation matrix (3); the torso
subtree's linear velocity sensor (3); qvel (27).

Reward: standing (head height tolerance, bounds [1.4, ∞), gaussian margin 0.35) × upright (torso zz,
bounds [0.9, ∞), linear margin 1.9, 0 at the margin) × small control ((4 + mean quadratic tolerance of
ctrl, margin 1) / 5) × don't-move (mean gaussian tolerance of the horizontal centre-of-mass velocity,
margin 2): dm_control's speed-0 branch. Control step 0.025 s = 5 physics steps of 0.005 s.

Reset: as dm_control, hinges uniform in their ranges and the root quaternion from ``rand(4)`` normalised
(root position kept at qpos0), redrawn until the pose has no contact, then a forward pass at rest. Contact
here is ``base.contact_at`` (some MJX candidate contact with ``dist < includemargin``); humanoid geoms have
no margin or gap, so this is dm_control's ``ncon > 0`` up to float32 against float64 distances and MJX's
collision routines against MuJoCo's (a pose within ~1e-6 of touching may be judged differently). Two
differences from dm_control's loop: the draws come from JAX's PRNG (same distribution, not the same
numbers), and the loop stops after ``MAX_DRAWS`` draws, keeping the last one (dm_control loops without
bound; about 1 draw in 4 of this distribution touches, so ~1.4 draws are needed on average).
"""

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from jax_env.base import MjxTask, Solver, body_id, contact_at, randomize_joints, sensor_slice, tolerance

STAND_HEIGHT = 1.4
MAX_DRAWS = 1000
_EXTREMITIES = ("left_hand", "left_foot", "right_hand", "right_foot")


class Humanoid(MjxTask):
    domain = "humanoid"
    n_substeps = 5
    fast_solver = Solver(iterations=4, ls_iterations=8)

    def setup(self) -> None:
        m = self.mj_model
        if m.jnt_type[0] != mujoco.mjtJoint.mjJNT_FREE or m.jnt_qposadr[0] != 0:
            raise ValueError("humanoid: expected the free root joint first")
        if m.geom_margin.any() or m.geom_gap.any() or m.npair:
            raise ValueError("humanoid: contact_at matches dm_control's ncon only without margins, gaps, pairs")
        self._torso = body_id(m, "torso")
        self._head = body_id(m, "head")
        self._limbs = jnp.asarray([body_id(m, name) for name in _EXTREMITIES])
        self._com_vel = sensor_slice(m, "torso_subtreelinvel")

    def init(self, key: jax.Array) -> mjx.Data:
        qpos0 = jnp.asarray(self.mj_model.qpos0)

        def draw(carry):
            key, _, n, _ = carry
            key, sub = jax.random.split(key)
            qpos = randomize_joints(self.mj_model, qpos0, sub)
            return key, qpos, n + 1, contact_at(self.mx_jax, qpos)

        def again(carry):
            _, _, n, touching = carry
            return touching & (n < MAX_DRAWS)

        start = (key, qpos0, jnp.zeros((), jnp.int32), jnp.ones((), bool))
        _, qpos, _, _ = jax.lax.while_loop(again, draw, start)
        return self.data_at(qpos)

    def observe(self, data: mjx.Data) -> jax.Array:
        torso_mat = data.xmat[self._torso]
        extremities = (data.xpos[self._limbs] - data.xpos[self._torso]) @ torso_mat
        return jnp.concatenate(
            [
                data.qpos[7:],
                data.xpos[self._head, 2][None],
                extremities.reshape(-1),
                torso_mat[2],
                data.sensordata[self._com_vel],
                data.qvel,
            ]
        ).astype(jnp.float32)

    def reward(self, data: mjx.Data) -> jax.Array:
        standing = tolerance(data.xpos[self._head, 2], bounds=(STAND_HEIGHT, float("inf")), margin=STAND_HEIGHT / 4)
        upright = tolerance(data.xmat[self._torso, 2, 2], bounds=(0.9, float("inf")), sigmoid="linear", margin=1.9, value_at_margin=0.0)
        small_control = tolerance(data.ctrl, margin=1.0, value_at_margin=0.0, sigmoid="quadratic").mean()
        small_control = (4.0 + small_control) / 5.0
        horizontal = data.sensordata[self._com_vel][:2]
        dont_move = tolerance(horizontal, margin=2.0).mean()
        return small_control * standing * upright * dont_move
