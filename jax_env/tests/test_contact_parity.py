"""Parity on states dm_control itself visits: bodies on the floor, limbs in contact. A seeded dm_control
rollout under uniform random actions draws, for every task, a few contact-rich states (a capsule standing
steeply on the floor first, if one was visited: the contacts whose frame MJX 3.17 got wrong, which changed
humanoid's physics, ``jax_env/mjx_collision.py``; then the most contacts). From each, with the same
physics state (qpos, qvel, act and the solver's warm start) and the same actions, MJX and dm_control take
one control step and a 10-step rollout; the contacts themselves are compared on every visited contact
state.

Tolerances, and why (the figures are float32 MJX against float64 MuJoCo on the CPU):
- one control step, dm_control's solver: 1e-3 relative (``assert_allclose`` atol = rtol = 1e-3), the
  parity asked of the port, but 1e-2 for quadruped (``ONE_STEP_TOL``). What remains is float32
  arithmetic: with float64 MJX (``JAX_ENABLE_X64=1 pytest jax_env/tests/test_contact_parity.py``, which
  asserts 1e-6) the same steps agree to 6e-8, i.e. MJX computes MuJoCo's physics; in float32 the largest
  error on 150 visited states was 3.9e-4 (humanoid, a joint velocity) and 3.7e-3 (quadruped, a toe
  force sensor), relative to 1 + |value|. Quadruped's float32 constraint solve stalls short of MuJoCo's:
  its constraint force is 2e-4 of its size off at the first substep, the same with tolerance 0 and 100
  iterations; a light leg joint's velocity follows (2.4e-3).
- 10 control steps: the float32 error of each step is amplified as contacts are made and broken; bounds at
  4-15 times the largest drift measured on 24 visited states (``ROLLOUT_DRIFT``), so that a change in the
  physics of that size fails.
- the ``fast`` solver (2-4 Newton iterations, 5-8 line-search steps: a truncated solve, not dm_control's
  physics): its error and drift are printed and bounded at about twice the largest measured
  (``FAST_DRIFT``), so that a change in it is seen rather than hidden; it is no parity claim.
- contacts: float32 geometry against float64, distances and positions 1e-5 m, frames 5e-5 (measured: 4e-7
  m, 7e-6; MJX's own functions were off by 1.2e-4 in sphere–capsule and capsule–capsule normals, and by
  up to 1 in steep plane–capsule frames).

Cost: per task one dm_control rollout of ``DRAW_STEPS`` steps, and three compiles (the control step of each
solver, the collision pass), shared by the tests through module-level caches.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from jax_env.base import State
from jax_env.registry import DM_CONTROL_NAMES, make_task

TASKS = sorted(DM_CONTROL_NAMES)
#: dm_control control steps of the drawing rollout, and every how many a contact state is kept
DRAW_STEPS = 400
KEEP_EVERY = 5
N_STATES = 4
ROLLOUT = 10
#: float64 MJX (``JAX_ENABLE_X64=1``: not in CI, it doubles the compiles) asserts MuJoCo's physics itself
X64 = bool(jax.config.jax_enable_x64)
FLOAT = jnp.float64 if X64 else jnp.float32
#: one control step with dm_control's solver: every observation entry within ``tol`` relative (atol =
#: rtol), 1e-3 the parity asked of the port; float32 falls short on quadruped, 2.4e-3 (a leg's joint
#: velocity) and 3.7e-3 (toe force/torque sensors) at most on 174 visited states, where float64 MJX gives
#: 6e-8: bound 1e-2 there. With float64, 1e-6 everywhere (observations are float32: 6e-8 is their rounding).
ONE_STEP_TOL = {"quadruped_walk": 1e-2, "quadruped_run": 1e-2}
ONE_STEP_DEFAULT_TOL = 1e-3
ONE_STEP_X64_TOL = 1e-6

# 10 control steps with dm_control's solver: the largest per-step drift, max |obs - dm_control| /
# (1 + max |dm_control obs|), measured on 24 visited states per task (float32 MJX against float64 MuJoCo),
# and the bound asserted on the test's states: 4-15 times that, for other CPUs' float32 rounding, which the
# rollout amplifies (quadruped's is a force-sensor spike where a toe touches down one substep apart).
ROLLOUT_DRIFT = {  # task: (measured, bound)
    "cheetah_run": (7.3e-6, 1e-4),
    "humanoid_stand": (3.2e-4, 2e-3),
    "quadruped_run": (1.2e-2, 5e-2),
    "quadruped_walk": (1.2e-2, 5e-2),
    "walker_run": (7.8e-5, 5e-4),
    "walker_walk": (7.8e-5, 5e-4),
}
# The fast solver, same measures and states: the largest one-step error (``_one_step_error``) and 10-step
# drift on 24 visited states, and bounds at about twice that. Its truncated solve (2-4 Newton iterations)
# leaves stiff contacts unconverged: walker and humanoid velocities after one step are off by more than the
# observation's scale; quadruped's solve mostly converges in 4 iterations, cheetah's one step is
# dm_control's to 1e-5 (its 10-step drift comes from one state).
FAST_DRIFT = {  # task: ((one step measured, bound), (10 steps measured, bound))
    "cheetah_run": ((1.2e-5, 1e-4), (7.7e-2, 0.2)),
    "humanoid_stand": ((4.0, 8.0), (2.7, 6.0)),
    "quadruped_run": ((0.21, 0.5), (1.5, 3.0)),
    "quadruped_walk": ((0.21, 0.5), (1.5, 3.0)),
    "walker_run": ((2.6, 6.0), (12.8, 26.0)),
    "walker_walk": ((2.6, 6.0), (12.8, 26.0)),
}


@dataclasses.dataclass
class Visited:
    """A physics state dm_control visited, the actions taken from it and what dm_control returned."""

    qpos: np.ndarray
    qvel: np.ndarray
    act: np.ndarray
    warmstart: np.ndarray
    ncon: int
    steep: bool
    actions: np.ndarray  # [ROLLOUT, nu]
    obs: np.ndarray  # [ROLLOUT, obs_dim]
    reward: np.ndarray  # [ROLLOUT]


def _flat(obs) -> np.ndarray:
    return np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in obs.values()])


def _dm_env(name: str, seed: int):
    from dm_control import suite

    domain, task = DM_CONTROL_NAMES[name]
    return suite.load(domain, task, task_kwargs={"random": seed})


def _steep_capsule_on_plane(model, data) -> bool:
    """Whether some condim-3 contact is a capsule on a plane whose axis is within 30° of the plane normal
    (projection onto the plane shorter than 0.5: where MJX's own frame differed from MuJoCo's)."""
    for c in data.contact[: data.ncon]:
        types = {int(model.geom_type[g]) for g in c.geom}
        if c.dim == 3 and types == {mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_CAPSULE}:
            cap = next(g for g in c.geom if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE)
            axis = data.geom_xmat[cap].reshape(3, 3)[:, 2]
            n = c.frame[:3]
            if np.linalg.norm(axis - n * axis.dot(n)) < 0.5:
                return True
    return False


@functools.cache
def _draw(name: str, seed: int = 0) -> tuple[list[dict], list[Visited]]:
    """The contact states of a seeded random-action rollout (every ``KEEP_EVERY``-th step with a contact),
    and the ``N_STATES`` most contact-rich of them, each with dm_control's next ``ROLLOUT`` steps."""
    env = _dm_env(name, seed)
    spec = env.action_spec()
    rng = np.random.default_rng(seed)
    p = env.physics
    env.reset()
    seen = []
    for t in range(DRAW_STEPS):
        if env.step(rng.uniform(spec.minimum, spec.maximum)).last():
            env.reset()
        if t % KEEP_EVERY == 0 and p.data.ncon > 0:
            seen.append(
                dict(
                    qpos=p.data.qpos.copy(),
                    qvel=p.data.qvel.copy(),
                    act=p.data.act.copy(),
                    warmstart=p.data.qacc_warmstart.copy(),
                    ncon=int(p.data.ncon),
                    steep=_steep_capsule_on_plane(p.model, p.data),
                )
            )
    assert len(seen) >= N_STATES, f"{name}: only {len(seen)} contact states in {DRAW_STEPS} steps"
    # a steep capsule first (if any was visited), then the most contacts
    order = sorted(range(len(seen)), key=lambda i: (not seen[i]["steep"], -seen[i]["ncon"], i))
    picked = []
    for i in order[:N_STATES]:
        s = seen[i]
        env.reset()
        with p.reset_context():
            p.data.qpos[:] = s["qpos"]
            p.data.qvel[:] = s["qvel"]
            p.data.act[:] = s["act"]
        p.data.qacc_warmstart[:] = s["warmstart"]
        actions = rng.uniform(spec.minimum, spec.maximum, size=(ROLLOUT, spec.shape[0]))
        steps = [env.step(a) for a in actions]
        picked.append(
            Visited(
                **s,
                actions=actions,
                obs=np.stack([_flat(ts.observation) for ts in steps]),
                reward=np.array([ts.reward for ts in steps]),
            )
        )
    return seen, picked


@functools.cache
def _stepper(name: str, solver: str):
    """The task and its jitted control step (``jax.jit(task.step)``: the program test_parity compiles too,
    so that JAX's persistent cache serves both)."""
    task = make_task(name, solver=solver)
    return task, jax.jit(task.step)


def _start(task, v: Visited) -> State:
    """A task state whose physics is ``v``'s (qpos, qvel, act, warm start); ``mjx.step`` computes the rest."""
    real = functools.partial(jnp.asarray, dtype=FLOAT)
    data = mjx.make_data(task.mx).replace(qpos=real(v.qpos), qvel=real(v.qvel), act=real(v.act), qacc_warmstart=real(v.warmstart))
    data = data.replace(time=jnp.zeros((), dtype=data.qpos.dtype))
    if X64:  # some of make_data's integer fields are int32, mjx.step's int64 (tendon wrapping)
        out = jax.eval_shape(lambda d: mjx.step(task.mx, d), data)
        data = jax.tree.map(lambda x, o: x.astype(o.dtype), data, out)
    zero = jnp.zeros((), jnp.float32)
    state = State(data=data, obs=jnp.zeros(task.obs_dim, jnp.float32), reward=zero, done=zero, t=jnp.zeros((), jnp.int32))
    # every leaf committed to the device, as the step's outputs are: a mix (jnp.asarray leaves are not)
    # keys another entry of jit's cache, i.e. a second compile of the step
    return jax.device_put(state, jax.devices()[0])


@functools.cache
def _ours(name: str, solver: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """(obs [ROLLOUT, obs_dim], reward [ROLLOUT]) of MJX from every drawn state with its actions."""
    task, step = _stepper(name, solver)
    out = []
    for v in _draw(name)[1]:
        state, obs, reward = _start(task, v), [], []
        for a in v.actions:
            state = step(state, jnp.asarray(a, FLOAT))
            obs.append(np.asarray(state.obs, np.float64))
            reward.append(float(state.reward))
        out.append((np.stack(obs), np.array(reward)))
    return out


def _one_step_error(ours: np.ndarray, want: np.ndarray) -> float:
    """max |ours - want| / (1 + |want|): ``assert_allclose(atol=rtol=tol)`` holds iff this is <= tol."""
    return float(np.max(np.abs(ours - want) / (1.0 + np.abs(want))))


def _drift(ours: np.ndarray, want: np.ndarray) -> np.ndarray:
    """Per step: max |ours - want| / (1 + max |want|), the observation's own scale (velocities reach tens)."""
    return np.max(np.abs(ours - want), axis=-1) / (1.0 + np.max(np.abs(want), axis=-1))


@pytest.mark.parametrize("name", TASKS)
def test_one_control_step_on_visited_contact_states_is_dm_controls(name):
    tol = ONE_STEP_X64_TOL if X64 else ONE_STEP_TOL.get(name, ONE_STEP_DEFAULT_TOL)
    worst = 0.0
    for v, (obs, reward) in zip(_draw(name)[1], _ours(name, "dm_control")):
        err = _one_step_error(obs[0], v.obs[0])
        worst = max(worst, err)
        print(f"{name}: ncon {v.ncon} steep capsule {v.steep}: one-step obs error {err:.2e}, reward error {abs(reward[0] - v.reward[0]):.1e}")
        np.testing.assert_allclose(obs[0], v.obs[0], atol=tol, rtol=tol)
        assert abs(reward[0] - v.reward[0]) <= tol, (reward[0], v.reward[0])
    print(f"{name}: worst one-step error {worst:.2e} (tolerance {tol})")


@pytest.mark.parametrize("name", TASKS)
def test_ten_step_rollout_from_visited_contact_states_stays_close(name):
    measured, bound = ROLLOUT_DRIFT[name]
    worst = 0.0
    for v, (obs, reward) in zip(_draw(name)[1], _ours(name, "dm_control")):
        drift = _drift(obs, v.obs)
        worst = max(worst, float(drift.max()))
        print(f"{name}: drift per step {np.round(drift, 5).tolist()}, max reward error {np.abs(reward - v.reward).max():.1e}")
    print(f"{name}: worst 10-step drift {worst:.2e} (largest on 24 states: {measured}, bound {bound})")
    assert worst <= bound, (worst, bound)


@pytest.mark.parametrize("name", TASKS)
def test_fast_solvers_drift_on_visited_contact_states(name):
    (one_measured, one_bound), (ten_measured, ten_bound) = FAST_DRIFT[name]
    one = ten = 0.0
    for v, (obs, _) in zip(_draw(name)[1], _ours(name, "fast")):
        one = max(one, _one_step_error(obs[0], v.obs[0]))
        ten = max(ten, float(_drift(obs, v.obs).max()))
    print(
        f"{name} fast solver: one-step error {one:.2e} (largest on 24 states {one_measured}, bound {one_bound}), "
        f"10-step drift {ten:.2e} (largest {ten_measured}, bound {ten_bound})"
    )
    assert one <= one_bound and ten <= ten_bound, (one, ten)


@functools.cache
def _collide(name: str):
    task = _stepper(name, "dm_control")[0]

    @jax.jit
    def collide(qpos):
        d = mjx.make_data(task.mx).replace(qpos=qpos)
        c = mjx.collision(task.mx, mjx.kinematics(task.mx, d))._impl.contact
        return c.dist, c.geom, c.frame, c.pos, c.includemargin

    return task, collide


@pytest.mark.parametrize("name", TASKS)
def test_contacts_on_visited_states_are_mujocos(name):
    """Every contact MuJoCo finds on the visited contact states (50-75 a task) has an MJX contact of the
    same geom pair at the same place, with the same distance and the same frame (normal and tangents);
    MJX has no other (tolerances in the module's docstring)."""
    task, collide = _collide(name)
    m = task.mj_model
    d = mujoco.MjData(m)
    n_contacts = 0
    for s in _draw(name)[0]:
        d.qpos[:] = s["qpos"]
        mujoco.mj_forward(m, d)
        dist, geom, frame, pos, margin = (np.asarray(x, np.float64) for x in collide(jnp.asarray(s["qpos"], FLOAT)))
        used = set()
        for c in d.contact[: d.ncon]:
            pair = sorted(int(g) for g in c.geom)
            # among all of MJX's candidates of the pair, so that a contact at the margin within float32
            # rounding is matched (and its distance checked) whichever side of it MJX puts it
            same = [j for j in range(len(dist)) if sorted(geom[j].astype(int)) == pair and j not in used]
            assert same, f"{name}: MuJoCo's contact of geoms {pair} is missing in MJX"
            j = min(same, key=lambda j: np.linalg.norm(pos[j] - c.pos))
            used.add(j)
            np.testing.assert_allclose(dist[j], c.dist, atol=1e-5)
            np.testing.assert_allclose(pos[j], c.pos, atol=1e-5)
            np.testing.assert_allclose(frame[j], c.frame.reshape(3, 3), atol=5e-5, err_msg=f"{name}: frame of geoms {pair}")
            n_contacts += 1
        extra = [j for j in np.nonzero(dist < margin - 1e-5)[0] if j not in used]
        assert not extra, f"{name}: MJX has contacts MuJoCo has not: geoms {geom[extra].astype(int).tolist()}, dist {dist[extra]}"
    print(f"{name}: {n_contacts} contacts on {len(_draw(name)[0])} visited states agree")
