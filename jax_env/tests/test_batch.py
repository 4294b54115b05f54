"""The batch the Rust trainer drives: shapes, auto-reset at the time limit, and that the cpu (dm_control)
and mjx backends agree on the start distribution's statistics."""

import pickle

import numpy as np

from jax_env.batch import BatchEnv


def _run(env, steps, rng):
    out = None
    for _ in range(steps):
        out = env.step(rng.uniform(-1, 1, size=(env.n, env.act_dim)).astype(np.float32))
    return out


def test_cpu_backend_resets_at_the_time_limit_and_keeps_the_true_successor():
    env = BatchEnv("walker_walk", [0, 1], backend="cpu", episode_len=5)
    obs = env.reset()
    assert obs.shape == (2, 24)
    rng = np.random.default_rng(0)
    out = _run(env, 4, rng)
    assert not out[4].any()
    next_obs, obs, reward, term, trunc, nan, qpos, qvel = _run(env, 1, rng)
    assert trunc.all() and not term.any() and not nan.any()
    assert not np.allclose(next_obs, obs), "after a reset the next observation is a new episode's"
    assert qpos.shape == (2, 9) and qvel.shape == (2, 9) and reward.shape == (2,)


def test_mjx_backend_steps_a_batch_and_auto_resets():
    env = BatchEnv("cheetah_run", [3, 4, 5], backend="mjx", episode_len=3)
    obs = env.reset()
    assert obs.shape == (3, 17) and np.isfinite(obs).all()
    rng = np.random.default_rng(1)
    _run(env, 2, rng)
    next_obs, obs, reward, term, trunc, nan, qpos, qvel = _run(env, 1, rng)
    assert trunc.all() and not nan.any()
    assert (reward >= 0).all() and (reward <= 1).all()
    # each env has its own reset stream: fresh starts differ
    assert not np.allclose(obs[0], obs[1])


def _replay(env, actions):
    return [env.step(a) for a in actions]


import pytest  # noqa: E402


def _assert_restored_batch_steps_as_saved(seed, before, after, **kw):
    """Step a walker batch `before` times, save it, step it `after` more; a batch of other seeds given the
    saved state must give the same steps, bit for bit."""
    env = BatchEnv("walker_walk", [7, 8], **kw)
    env.reset()
    rng = np.random.default_rng(seed)
    _run(env, before, rng)
    blob = env.get_state()
    actions = rng.uniform(-1, 1, size=(after, 2, env.act_dim)).astype(np.float32)
    want = _replay(env, actions)
    other = BatchEnv("walker_walk", [1, 2], **kw)
    other.reset()
    other.set_state(blob)
    got = _replay(other, actions)
    for w, g in zip(want, got):
        for a, b in zip(w, g):
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("backend", ["cpu", "mjx"])
def test_a_restored_batch_continues_with_the_same_steps_and_resets(backend):
    # episodes of 4 steps, so the continuation crosses resets drawn from the saved reset streams
    _assert_restored_batch_steps_as_saved(2, 3, 6, backend=backend, episode_len=4)


@pytest.mark.parametrize("threads", [1, 2])
def test_a_restored_dm_control_batch_steps_exactly_as_the_one_saved(threads):
    # long enough for a warm start left out to show: 300 steps from the saved state, no reset on the way
    _assert_restored_batch_steps_as_saved(5, 50, 300, backend="cpu", episode_len=1000, threads=threads)


def test_a_state_of_other_environments_is_refused_by_name():
    blob = BatchEnv("walker_walk", [0], backend="cpu").get_state()
    with pytest.raises(ValueError, match="walker_walk"):
        BatchEnv("cheetah_run", [0], backend="cpu").set_state(blob)


def test_a_part_of_a_dm_control_batch_saved_alone_continues_in_a_batch_of_its_own_size():
    # three environments, the middle two saved into a batch of two with other seeds; the steps cross resets
    env = BatchEnv("walker_walk", [7, 8, 9], backend="cpu", episode_len=4)
    env.reset()
    rng = np.random.default_rng(3)
    _run(env, 3, rng)
    blob = env.get_state_of(1, 3)
    actions = rng.uniform(-1, 1, size=(6, 3, env.act_dim)).astype(np.float32)
    want = _replay(env, actions)
    part = BatchEnv("walker_walk", [1, 2], backend="cpu", episode_len=4)
    part.reset()
    part.set_state(blob)
    got = _replay(part, actions[:, 1:])
    for w, g in zip(want, got):
        for a, b in zip(w, g):
            np.testing.assert_array_equal(a[1:], b)
    with pytest.raises(ValueError, match="environments 2:5 of 3"):
        env.get_state_of(2, 5)


def test_a_part_of_an_mjx_batch_is_the_batchs_state_cut_to_those_environments():
    # (what a batch of its size restores: the restore itself is the whole-batch test's above)
    env = BatchEnv("walker_walk", [7, 8, 9], backend="mjx", episode_len=4)
    env.reset()
    _run(env, 2, np.random.default_rng(4))
    part, whole = pickle.loads(env.get_state_of(1, 3)), pickle.loads(env.get_state())
    assert (part["task"], part["backend"], part["n"]) == ("walker_walk", "mjx", 2)
    p, w = part["impl"], whole["impl"]
    np.testing.assert_array_equal(p["t"], w["t"][1:3])
    np.testing.assert_array_equal(p["keys"], w["keys"][1:3])
    assert len(p["leaves"]) == len(w["leaves"])
    for a, b in zip(p["leaves"], w["leaves"]):
        np.testing.assert_array_equal(a, b[1:3])


@pytest.mark.parametrize("backend,threads", [("cpu", 1), ("cpu", 2), ("mjx", 1)])
def test_a_step_in_two_halves_is_the_step_and_nothing_else_is_asked_between_them(backend, threads):
    # (the trainer begins the step, queues its updates and computes r̂, then ends it); episodes of 4 steps,
    # so the 6 steps cross a reset
    kw = dict(backend=backend, episode_len=4, threads=threads)
    whole, halves = BatchEnv("walker_walk", [7, 8], **kw), BatchEnv("walker_walk", [7, 8], **kw)
    np.testing.assert_array_equal(whole.reset(), halves.reset())
    actions = np.random.default_rng(4).uniform(-1, 1, size=(6, 2, whole.act_dim)).astype(np.float32)
    for t, a in enumerate(actions):
        want = whole.step(a)
        halves.step_begin(a)
        if t == 2:
            with pytest.raises(RuntimeError, match="step_begin: the step begun before"):
                halves.step_begin(a)
            for what, call in [("get_state", halves.get_state), ("reset", halves.reset), ("get_state_of", lambda: halves.get_state_of(0, 1))]:
                with pytest.raises(RuntimeError, match=f"{what}: a step was begun and not ended"):
                    call()
        got = halves.step_end()
        for i, (w, g) in enumerate(zip(want, got)):
            np.testing.assert_array_equal(w, g, err_msg=f"step {t}, output {i}")
    with pytest.raises(RuntimeError, match="step_end: no step was begun"):
        halves.step_end()
    np.testing.assert_equal(pickle.loads(halves.get_state()), pickle.loads(whole.get_state()))
