"""Cross-checks against dm_control (code nobody here wrote): for the same physics state, our MJX
observation and reward equal ``dm_control.suite``'s; a short rollout from the same state and actions stays
close. MJX runs with dm_control's solver settings here (the 'fast' settings change dynamics, not the
observation or reward of a given state; their drift is measured in ``test_contact_parity.py``)."""

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from mujoco import mjx

from jax_env.base import State, make_data
from jax_env.registry import DM_CONTROL_NAMES, make_task

N_STATES = 16
TOL = 1e-4


def _dm_env(name, seed=0):
    from dm_control import suite

    domain, task = DM_CONTROL_NAMES[name]
    return suite.load(domain, task, task_kwargs={"random": seed})


def _flat(obs):
    return np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in obs.values()])


def _random_states(env, n, seed):
    """Reset-distribution states of dm_control itself, with random velocities added."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        env.reset()
        qpos = env.physics.data.qpos.copy()
        qvel = rng.normal(0.0, 1.0, size=env.physics.model.nv)
        out.append((qpos, qvel))
    return out


def _dm_obs_reward(env, qpos, qvel):
    p = env.physics
    with p.reset_context():
        p.data.qpos[:] = qpos
        p.data.qvel[:] = qvel
    return _flat(env.task.get_observation(p)), float(env.task.get_reward(p))


def _state_at(task, qpos, qvel):
    """A task state whose physics is (qpos, qvel); ``mjx.step`` computes the rest from them. Built without
    running MJX (an unjitted reset or forward pass runs op by op, hundreds of small compiles), with every
    leaf committed to the device as the step's outputs are, so that the jitted step compiles once: the
    program test_contact_parity compiles too, which JAX's persistent cache then serves to both."""
    data = mjx.make_data(task.mx).replace(qpos=jnp.asarray(qpos, jnp.float32), qvel=jnp.asarray(qvel, jnp.float32))
    data = data.replace(time=jnp.zeros((), dtype=data.qpos.dtype))
    zero = jnp.zeros((), jnp.float32)
    state = State(data=data, obs=jnp.zeros(task.obs_dim, jnp.float32), reward=zero, done=zero, t=jnp.zeros((), jnp.int32))
    return jax.device_put(state, jax.devices()[0])


@pytest.mark.parametrize("name", sorted(DM_CONTROL_NAMES))
def test_observation_and_reward_match_dm_control(name):
    task = make_task(name, solver="dm_control")
    env = _dm_env(name)

    @jax.jit
    def ours(qpos, qvel):
        d = make_data(task.mx, qpos, qvel)
        return task.observe(d), task.reward(d)

    for qpos, qvel in _random_states(env, N_STATES, seed=1):
        want_obs, want_r = _dm_obs_reward(env, qpos, qvel)
        obs, r = ours(jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32))
        np.testing.assert_allclose(np.asarray(obs), want_obs, atol=TOL, rtol=TOL)
        assert abs(float(r) - want_r) <= TOL, (float(r), want_r)


@pytest.mark.parametrize("name", ["walker_walk", "cheetah_run"])
def test_short_rollout_stays_close_to_dm_control(name):
    """Same start, same actions, 10 control steps; float32 MJX against float64 MuJoCo."""
    task = make_task(name, solver="dm_control")
    env = _dm_env(name)
    step = jax.jit(task.step)
    (qpos, qvel), = _random_states(env, 1, seed=2)
    _dm_obs_reward(env, qpos, qvel)
    state = _state_at(task, qpos, qvel)
    rng = np.random.default_rng(3)
    drift = []
    for _ in range(10):
        a = rng.uniform(-1, 1, size=task.act_dim)
        ts = env.step(a)
        state = step(state, jnp.asarray(a, jnp.float32))
        want = _flat(ts.observation)
        # relative to the observation's scale: velocities reach several units right after a random reset
        drift.append(np.max(np.abs(np.asarray(state.obs) - want)) / (1.0 + np.max(np.abs(want))))
        assert abs(float(state.reward) - ts.reward) < 5e-2
    print(f"{name}: max relative |obs drift| per step {np.round(drift, 5).tolist()}")
    assert max(drift) < 2e-2, drift


@pytest.mark.parametrize("name", sorted(DM_CONTROL_NAMES))
def test_one_control_step_gives_dm_controls_observation_and_reward(name):
    """From the same state, one control step with the same action: the observation and reward dm_control
    returns (its legacy step ends with ``mj_step1``: positions, velocities and their sensors are those of
    the new state) equal ours, float32 MJX against float64 MuJoCo."""
    task = make_task(name, solver="dm_control")
    env = _dm_env(name)
    step = jax.jit(task.step)
    rng = np.random.default_rng(4)
    for qpos, qvel in _random_states(env, 3, seed=5):
        _dm_obs_reward(env, qpos, qvel)
        a = rng.uniform(-1, 1, size=task.act_dim)
        ts = env.step(a)
        state = step(_state_at(task, qpos, qvel), jnp.asarray(a, jnp.float32))
        want = _flat(ts.observation)
        err = np.abs(np.asarray(state.obs, np.float64) - want)
        worst = int(np.argmax(err / (1e-3 + 1e-3 * np.abs(want))))
        print(f"{name}: max |obs error| {err.max():.2e} (entry {worst}), |reward error| {abs(float(state.reward) - ts.reward):.2e}")
        np.testing.assert_allclose(np.asarray(state.obs), want, atol=1e-3, rtol=1e-3)
        assert abs(float(state.reward) - ts.reward) <= 1e-3, (float(state.reward), ts.reward)


def test_cheetahs_settled_reset_state_is_dm_controls():
    """dm_control's cheetah reset (random limited joints, then 200 steps at zero control whose first one
    integrates with the dynamics of qpos0) from the same random joints: the same state."""
    from jax_env.cheetah import Cheetah

    task = Cheetah(solver="dm_control")
    settle = jax.jit(task.settle)
    m = task.mj_model
    limited = m.jnt_limited == 1
    for seed in (7, 8):
        qpos = m.qpos0.copy()
        qpos[limited] = np.random.RandomState(seed).uniform(*m.jnt_range[limited].T)
        env = _dm_env("cheetah_run", seed)
        env.reset()
        d = settle(jnp.asarray(qpos, jnp.float32))
        err_q = np.max(np.abs(np.asarray(d.qpos) - env.physics.data.qpos))
        err_v = np.max(np.abs(np.asarray(d.qvel) - env.physics.data.qvel))
        print(f"seed {seed}: max |qpos error| {err_q:.2e}, max |qvel error| {err_v:.2e}")
        assert err_q < 1e-3 and err_v < 1e-2, (err_q, err_v)
