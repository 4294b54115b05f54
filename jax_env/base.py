"""Shared pieces of the MJX tasks: the state pytree, model loading from dm_control's assets, solver
settings, the physics implementation (MJX's JAX one, or MuJoCo Warp through MJX: ``impl``), and
dm_control's reward shaping (``tolerance``) written for jax.numpy. Importing it puts MuJoCo's contact
geometry for three primitive pairs into MJX's collision (``mjx_collision``).

What this module does not do: batching, auto-reset and time limits (``wrappers.py``), host transfer
(``batch.py``).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import mujoco
from mujoco import mjx

from jax_env import compile_cache, mjx_collision

# MuJoCo's contact geometry for plane-capsule, sphere-capsule and capsule-capsule pairs in every MJX
# program traced from here (``mjx_collision``)
mjx_collision.install()


def full_precision_matmuls() -> str:
    """Have JAX compute float32 matrix products in float32 (``highest``); returns the setting in force.

    On Ampere and later NVIDIA GPUs (the H100) JAX's default computes them in TF32, a 10-bit mantissa, so
    MJX's dynamics and constraint solver drift from float32 MuJoCo there (the CPU, where our parity tests
    run, is unaffected) and a stiff contact can go non-finite; MuJoCo Playground sets ``highest`` for the same
    reason. A ``JAX_DEFAULT_MATMUL_PRECISION`` the user set is kept. Process-wide, like JAX's setting itself:
    it applies to what is traced after it. A precision already set (the variable, or ``jax.config.update``)
    is kept."""
    chosen = os.environ.get("JAX_DEFAULT_MATMUL_PRECISION") or jax.config.jax_default_matmul_precision
    if chosen:
        return str(chosen)
    jax.config.update("jax_default_matmul_precision", "highest")
    return "highest"


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class State:
    """One environment's state after a control step."""

    data: mjx.Data
    obs: jax.Array
    reward: jax.Array
    #: 1.0 where the task ended the episode (never for these DMC tasks; time limits truncate).
    done: jax.Array
    #: control steps since the last reset.
    t: jax.Array


@dataclasses.dataclass(frozen=True)
class Solver:
    """Constraint-solver settings of an MJX model: they set MJX's cost."""

    iterations: int
    ls_iterations: int


def load_model(xml: str, assets: dict[str, bytes], solver: Solver | None) -> mujoco.MjModel:
    """Compile a dm_control XML; ``solver`` overrides its iteration counts (``None`` keeps dm_control's)."""
    model = mujoco.MjModel.from_xml_string(xml, assets)
    if solver is not None:
        model.opt.iterations = solver.iterations
        model.opt.ls_iterations = solver.ls_iterations
    return model


def dm_control_asset(domain: str) -> tuple[str, dict[str, bytes]]:
    """The XML of ``domain`` from the installed dm_control suite, with its common assets."""
    from dm_control.suite import common

    return common.read_model(f"{domain}.xml"), common.ASSETS


def _sigmoid(x: jax.Array, value_at_1: float, kind: str) -> jax.Array:
    """dm_control's ``rewards._sigmoids``: 1 at x = 0, ``value_at_1`` at |x| = 1."""
    if kind == "gaussian":
        scale = jnp.sqrt(-2.0 * jnp.log(value_at_1))
        return jnp.exp(-0.5 * (x * scale) ** 2)
    if kind == "linear":
        scaled = x * (1.0 - value_at_1)
        return jnp.where(jnp.abs(scaled) < 1.0, 1.0 - scaled, 0.0)
    if kind == "quadratic":
        scaled = x * jnp.sqrt(1.0 - value_at_1)
        return jnp.where(jnp.abs(scaled) < 1.0, 1.0 - scaled**2, 0.0)
    raise ValueError(f"sigmoid {kind!r} is not ported (gaussian, linear, quadratic are)")


def tolerance(
    x: jax.Array,
    bounds: tuple[float, float] = (0.0, 0.0),
    margin: float = 0.0,
    sigmoid: str = "gaussian",
    value_at_margin: float = 0.1,
) -> jax.Array:
    """dm_control's ``rewards.tolerance``: 1 inside ``bounds``, decaying with distance/``margin`` outside."""
    lower, upper = bounds
    inside = (lower <= x) & (x <= upper)
    if margin == 0:
        return jnp.where(inside, 1.0, 0.0)
    d = jnp.where(x < lower, lower - x, x - upper) / margin
    return jnp.where(inside, 1.0, _sigmoid(d, value_at_margin, sigmoid))


def body_id(model: mujoco.MjModel, name: str) -> int:
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)


def sensor_slice(model: mujoco.MjModel, name: str) -> slice:
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, name)
    adr, dim = int(model.sensor_adr[i]), int(model.sensor_dim[i])
    return slice(adr, adr + dim)


def randomize_joints(model: mujoco.MjModel, qpos: jax.Array, key: jax.Array) -> jax.Array:
    """dm_control's ``randomize_limited_and_rotational_joints`` for hinge, slide and free joints: limited
    ones uniform in range, unlimited hinges uniform in [-π, π], free-joint quaternions from ``rand(4)``
    normalised (dm_control's draw, not a uniform rotation); positions of free joints are kept."""
    keys = jax.random.split(key, model.njnt)
    for j in range(model.njnt):
        adr = int(model.jnt_qposadr[j])
        kind = int(model.jnt_type[j])
        lo, hi = (float(v) for v in model.jnt_range[j])
        if kind in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
            if model.jnt_limited[j]:
                qpos = qpos.at[adr].set(jax.random.uniform(keys[j], (), minval=lo, maxval=hi))
            elif kind == mujoco.mjtJoint.mjJNT_HINGE:
                qpos = qpos.at[adr].set(jax.random.uniform(keys[j], (), minval=-jnp.pi, maxval=jnp.pi))
        elif kind == mujoco.mjtJoint.mjJNT_FREE and not model.jnt_limited[j]:
            quat = jax.random.uniform(keys[j], (4,))
            qpos = qpos.at[adr + 3 : adr + 7].set(quat / jnp.linalg.norm(quat))
        elif kind == mujoco.mjtJoint.mjJNT_BALL:
            raise NotImplementedError("ball joints are not used by the ported tasks")
    return qpos


def contact_at(mx: mjx.Model, qpos: jax.Array) -> jax.Array:
    """Whether any geom pair is in contact at ``qpos``: kinematics and collision only, true where some
    candidate contact of MJX's fixed list has ``dist < includemargin`` (MJX's detection margin). For
    models whose geoms have no margin and no gap this is meant as MuJoCo's ``ncon > 0`` after a forward
    pass (MuJoCo's narrow phase keeps the contacts closer than the margin; MJX keeps every candidate pair
    with its signed distance). Checked on 2000 random humanoid and 2000 random quadruped poses: it agreed
    with MuJoCo on every one."""
    data = mjx.make_data(mx).replace(qpos=qpos)
    if data._impl.ncon == 0:
        return jnp.zeros((), dtype=bool)
    data = mjx.collision(mx, mjx.kinematics(mx, data))
    contact = data._impl.contact
    return jnp.any(contact.dist < contact.includemargin)


def physics_step(mx: mjx.Model, data: mjx.Data, action: jax.Array, n_substeps: int) -> mjx.Data:
    """Apply ``action`` as controls (clipped to the control range, as MuJoCo does) for ``n_substeps``,
    then bring positions, velocities and their sensors up to the new state (:func:`step1`)."""
    data = data.replace(ctrl=action)

    def body(d, _):
        return mjx.step(mx, d), None

    data, _ = jax.lax.scan(body, data, None, length=n_substeps)
    return step1(mx, data)


def acc_sensor_index(mx: mjx.Model) -> np.ndarray:
    """``sensordata`` entries of the sensors computed at the acceleration stage (accelerometer, force,
    torque, touch, ...)."""
    acc = int(mujoco.mjtStage.mjSTAGE_ACC)
    parts = [np.arange(a, a + n) for a, n, st in zip(mx.sensor_adr, mx.sensor_dim, mx.sensor_needstage) if int(st) == acc]
    return np.concatenate(parts).astype(np.int32) if parts else np.zeros(0, np.int32)


def step1(mx: mjx.Model, data: mjx.Data) -> mjx.Data:
    """What dm_control's legacy step ends with (``mj_step1``): kinematics, centres of mass, tendons and the
    position and velocity sensors at the state ``mjx.step`` integrated to (MJX's step computes them
    before integrating, so after it ``xpos``, ``xmat`` and ``sensordata`` describe the previous substep).
    The acceleration-stage sensors keep the values of the last substep, as in dm_control. Dynamics are
    untouched: the next ``mjx.step`` recomputes everything from qpos and qvel."""
    if mx.impl == mjx.Impl.WARP:
        # MuJoCo Warp has no stage-by-stage entry points here: a whole forward pass, then the
        # acceleration sensors put back
        acc = acc_sensor_index(mx)
        kept = data.sensordata[acc]
        data = mjx.forward(mx, data)
        return data.replace(sensordata=data.sensordata.at[acc].set(kept))
    d = mjx.kinematics(mx, data)
    d = mjx.com_pos(mx, d)
    d = mjx.camlight(mx, d)
    d = mjx.tendon(mx, d)
    d = mjx.transmission(mx, d)
    d = mjx.sensor_pos(mx, d)
    d = d.tree_replace({"_impl.actuator_velocity": d._impl.actuator_moment @ d.qvel, "_impl.ten_velocity": d._impl.ten_J @ d.qvel})
    d = mjx.com_vel(mx, d)
    return mjx.sensor_vel(mx, d)


def make_data(mx: mjx.Model, qpos: jax.Array, qvel: jax.Array | None = None, blank: mjx.Data | None = None) -> mjx.Data:
    """Data at (qpos, qvel) with kinematics and sensors computed; ``time`` strongly typed (mujoco#2306:
    a weak-typed time makes the second call of a jitted step recompile). ``blank`` is the empty data to
    start from (``MjxTask.blank``; default: ``mjx.make_data(mx)``, which only the JAX implementation has)."""
    data = mjx.make_data(mx) if blank is None else blank
    data = data.replace(qpos=qpos, time=jnp.zeros((), dtype=data.qpos.dtype))
    if qvel is not None:
        data = data.replace(qvel=qvel)
    return mjx.forward(mx, data)



class MjxTask:
    """A dm_control task on MJX. Subclasses set ``domain``, ``n_substeps``, ``fast_solver`` and implement
    ``init`` (the reset distribution), ``observe`` and ``reward``; this class supplies the pure
    ``reset(key) -> State`` and ``step(state, action) -> State``."""

    domain: str
    n_substeps: int
    fast_solver: Solver
    episode_len: int = 1000

    def __init__(self, solver: str = "fast", impl: str = "jax", worlds: int = 1):
        """``impl``: 'jax' (MJX's own) or 'warp' (MuJoCo Warp through MJX, ``warp_impl``); ``worlds``: how
        many environments one batched call steps (Warp sizes its shared contact buffer by it)."""
        compile_cache.enable()
        full_precision_matmuls()
        xml, assets = dm_control_asset(self.domain)
        xml = self.edit_xml(xml)
        if solver not in ("fast", "dm_control"):
            raise ValueError(f"solver must be 'fast' or 'dm_control', got {solver!r}")
        if impl not in ("jax", "warp"):
            raise ValueError(f"impl must be 'jax' or 'warp', got {impl!r}")
        self.impl = impl
        self.mj_model = load_model(xml, assets, self.fast_solver if solver == "fast" else None)
        #: the JAX implementation's model: the physics of impl 'jax', the contact search of every impl
        self.mx_jax = mjx.put_model(self.mj_model)
        self.mx = self.mx_jax
        self._blank = None
        #: Warp's buffer sizes (naconmax, njmax); empty for impl 'jax'
        self.warp_sizes: dict = {}
        if impl == "warp":
            from jax_env import warp_impl

            self.mx, self._blank, self.warp_sizes = warp_impl.put(self.mj_model, self.mx_jax, worlds)
        self.setup()
        # shape only: tracing is instant, running an unjitted mjx.forward took ~100 s per domain
        probe = jax.eval_shape(lambda q: self.observe(self.data_at(q)), jnp.asarray(self.mj_model.qpos0))
        self.obs_dim = int(probe.shape[0])
        self.act_dim = int(self.mj_model.nu)
        if impl == "warp":
            self._trace_step()

    def _trace_step(self) -> None:
        """Trace one reset and control step (shapes only) so that an unsupported part of the model fails
        here, with the reason, rather than at the first step of a run."""
        from jax_env.warp_impl import WarpError

        try:
            jax.eval_shape(lambda k: self.step(self.reset(k), jnp.zeros(self.act_dim)), jax.random.PRNGKey(0))
        except Exception as e:
            raise WarpError(f"its reset or control step does not trace on MuJoCo Warp ({type(e).__name__}: {e})") from e

    def data_at(self, qpos: jax.Array, qvel: jax.Array | None = None) -> mjx.Data:
        """``make_data`` on this task's physics model (and, for Warp, its blank data)."""
        return make_data(self.mx, qpos, qvel, None if self._blank is None else self._blank())

    def setup(self) -> None:
        """Look up body, joint and sensor ids once the model exists."""

    def edit_xml(self, xml: str) -> str:
        """Model surgery before compiling (quadruped removes terrain, rangefinders, walls, ball)."""
        return xml

    def init(self, key: jax.Array) -> mjx.Data:
        raise NotImplementedError

    def observe(self, data: mjx.Data) -> jax.Array:
        raise NotImplementedError

    def reward(self, data: mjx.Data) -> jax.Array:
        raise NotImplementedError

    def reset(self, key: jax.Array) -> State:
        data = self.init(key)
        zero = jnp.zeros((), dtype=jnp.float32)
        return State(data=data, obs=self.observe(data), reward=zero, done=zero, t=jnp.zeros((), dtype=jnp.int32))

    def step(self, state: State, action: jax.Array) -> State:
        data = physics_step(self.mx, state.data, action, self.n_substeps)
        return State(
            data=data,
            obs=self.observe(data),
            reward=self.reward(data).astype(jnp.float32),
            done=jnp.zeros((), dtype=jnp.float32),
            t=state.t + 1,
        )
