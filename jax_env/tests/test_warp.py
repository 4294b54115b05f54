"""The warp backend (MuJoCo Warp through MJX, here on Warp's CPU kernels): observations and rewards equal
dm_control's on the same states, its batch steps like the mjx backend's from the same resets, restores,
resets non-finite environments, and says at construction what is missing or refused. Physics comparisons
use dm_control's solver settings: with the fast ones (2/5 and 4/8 iterations) a truncated Warp solve and
a truncated MJX/MuJoCo solve are different approximations (walker: qvel apart by ~0.5 within 30 physics
steps once two joint limits are active), so there only the settings themselves are checked."""

import dataclasses

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from jax_env.batch import BatchEnv
from jax_env.registry import make_task
from jax_env.base import randomize_joints
from jax_env.tests.test_parity import N_STATES, TOL, _dm_env, _dm_obs_reward, _flat, _random_states
from jax_env.warp_impl import WarpError, overflow

pytest.importorskip("warp", reason="the warp backend needs warp-lang (jax_env/requirements.txt)")

# one task per domain: the others differ from these in reward constants only, checked on mjx
DOMAINS = ["walker_walk", "cheetah_run", "humanoid_stand", "quadruped_walk"]


@pytest.mark.parametrize("name", DOMAINS)
def test_warp_observation_and_reward_match_dm_control(name):
    task = make_task(name, solver="dm_control", impl="warp", worlds=N_STATES)
    env = _dm_env(name)
    states = _random_states(env, N_STATES, seed=1)
    want = [_dm_obs_reward(env, q, v) for q, v in states]

    def ours(qpos, qvel):
        d = task.data_at(qpos, qvel)
        return task.observe(d), task.reward(d)

    qpos = jnp.asarray(np.stack([q for q, _ in states]), jnp.float32)
    qvel = jnp.asarray(np.stack([v for _, v in states]), jnp.float32)
    obs, r = jax.device_get(jax.jit(jax.vmap(ours))(qpos, qvel))
    for i, (want_obs, want_r) in enumerate(want):
        np.testing.assert_allclose(obs[i], want_obs, atol=TOL, rtol=TOL)
        assert abs(float(r[i]) - want_r) <= TOL, (i, float(r[i]), want_r)


def test_warp_batch_starts_where_mjx_does_and_steps_like_dm_control():
    """The batch's resets are the mjx backend's draws (the same ``init`` on the same key streams); from
    them, 5 control steps of Warp (float32) against dm_control's MuJoCo (float64), same actions."""
    seeds = [5, 6]
    env = BatchEnv("walker_walk", seeds, backend="warp", solver="dm_control", episode_len=100)
    env.reset()
    task = env._impl.task
    # _Mjx._fresh: each environment's key split in two, the second half drawing the start
    keys = jax.vmap(jax.random.PRNGKey)(np.asarray(seeds, np.uint32))
    draw = jax.vmap(lambda k: randomize_joints(task.mj_model, jnp.asarray(task.mj_model.qpos0), jax.random.split(k, 2)[1]))
    qpos0 = np.asarray(env._impl.state.data.qpos)
    np.testing.assert_allclose(qpos0, np.asarray(draw(keys)), atol=1e-6)

    dms = [_dm_env("walker_walk", seed=s) for s in seeds]
    for dm, q in zip(dms, qpos0):
        dm.reset()
        _dm_obs_reward(dm, q, np.zeros(task.mj_model.nv))
    rng = np.random.default_rng(4)
    drift = []
    for _ in range(5):
        a = rng.uniform(-1, 1, size=(2, env.act_dim)).astype(np.float32)
        next_obs, _, reward, *_ = env.step(a)
        for i, dm in enumerate(dms):
            ts = dm.step(a[i])
            want = _flat(ts.observation)
            drift.append(np.max(np.abs(next_obs[i] - want)) / (1.0 + np.max(np.abs(want))))
            assert abs(float(reward[i]) - ts.reward) < 1e-3, (float(reward[i]), ts.reward)
    print(f"warp walker_walk: max relative |obs drift| per step {np.round(drift, 6).tolist()}")
    # MJX from the same kind of start drifts ~2e-3 too (test_parity); float32 against float64
    assert max(drift) < 1e-2, drift


def test_the_fast_solver_settings_reach_the_warp_model():
    for name, want in (("walker_walk", (2, 5)), ("cheetah_run", (4, 8))):
        task = make_task(name, solver="fast", impl="warp")
        assert (int(task.mx.opt.iterations), int(task.mx.opt.ls_iterations)) == want, name
        assert task.mx.impl.value == "warp"


@pytest.fixture(scope="module")
def walker():
    """Two warp walkers with 3-step episodes, shared by the tests below (each starts with a reset): one
    jit of the batch's reset and step instead of one per test."""
    return BatchEnv("walker_walk", [7, 8], backend="warp", episode_len=3)


def test_a_restored_warp_batch_continues_with_the_same_steps_and_resets(walker):
    env = walker
    env.reset()
    rng = np.random.default_rng(2)
    env.step(rng.uniform(-1, 1, size=(2, env.act_dim)).astype(np.float32))
    blob = env.get_state()
    actions = rng.uniform(-1, 1, size=(4, 2, env.act_dim)).astype(np.float32)
    want = [env.step(a) for a in actions]
    other = BatchEnv("walker_walk", [1, 2], backend="warp", episode_len=3)
    other.reset()
    other.set_state(blob)
    for w, g in zip(want, [other.step(a) for a in actions]):
        for a, b in zip(w, g):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="is for .*'backend': 'warp'"):
        BatchEnv("walker_walk", [7, 8], backend="mjx", episode_len=3).set_state(blob)


def test_a_non_finite_warp_environment_is_reset_alone(walker):
    env = walker
    env.reset()
    a = np.zeros((2, env.act_dim), np.float32)
    clean = env.get_state()
    want = env.step(a)
    env.set_state(clean)
    s = env._impl.state
    env._impl.state = dataclasses.replace(s, data=s.data.replace(qvel=s.data.qvel.at[0].set(jnp.nan)))
    next_obs, obs, reward, term, trunc, nan, qpos, qvel = env.step(a)
    assert nan.tolist() == [True, False] and not trunc.any()
    assert not np.isfinite(next_obs[0]).all() and np.isfinite(obs).all()
    assert env._impl.t.tolist() == [0, 1]
    # the other environment stepped as without the NaN beside it (Warp's contact buffer is shared)
    np.testing.assert_array_equal(next_obs[1], want[0][1])
    np.testing.assert_array_equal(qvel[1], want[7][1])
    # the reset environment steps on from its new start
    next_obs, obs, *_ = env.step(a)
    assert np.isfinite(next_obs).all() and env._impl.t.tolist() == [1, 2]


def test_a_step_past_warps_buffer_sizes_is_an_error_naming_the_task(walker, monkeypatch):
    walker.reset()
    # sizes below any count: the check runs on every step's real counts
    monkeypatch.setattr(walker._impl.task, "warp_sizes", {"naconmax": -1, "njmax": -1})
    with pytest.raises(RuntimeError, match=r"warp backend, walker_walk: MuJoCo Warp's buffers overflowed \(0 contacts in the batch, room for -1\)"):
        walker.step(np.zeros((2, walker.act_dim), np.float32))


def test_missing_warp_lang_is_named_when_the_environments_are_built(monkeypatch):
    import mujoco.mjx.warp as mjxw

    monkeypatch.setattr(mjxw, "WARP_INSTALLED", False)
    with pytest.raises(WarpError, match=r"warp backend needs warp-lang \(pip install warp-lang==1\.19\.0"):
        BatchEnv("cheetah_run", [0], backend="warp")


def test_a_model_warp_refuses_names_the_task_and_the_reason(monkeypatch):
    from mujoco import mjx

    from jax_env import warp_impl

    real = mjx.put_model

    def refuse(m, *args, impl=None, **kw):
        if impl == "warp":
            raise NotImplementedError("geom pair (hfield, cylinder) is not supported")
        return real(m, *args, impl=impl, **kw)

    monkeypatch.setattr(warp_impl.mjx, "put_model", refuse)
    with pytest.raises(WarpError, match=r"warp backend cannot run cheetah_run: MuJoCo Warp refused the model \(NotImplementedError: geom pair"):
        BatchEnv("cheetah_run", [0], backend="warp")


def test_an_unknown_backend_is_refused_with_the_allowed_ones():
    with pytest.raises(ValueError, match="one of mjx, warp, cpu for walker_walk, got 'wrap'"):
        BatchEnv("walker_walk", [0], backend="wrap")


def test_overflow_reports_the_buffer_that_ran_out():
    sizes = {"naconmax": 8, "njmax": 20}
    assert overflow(np.array([8]), np.array([20, 3]), sizes) is None
    assert overflow(np.array([9]), np.array([1, 2]), sizes) == "9 contacts in the batch, room for 8"
    assert overflow(np.array([0]), np.array([1, 21]), sizes) == "21 constraint rows in one world, room for 20"
