"""The cpu backend on several cores (worker processes, ``jax_env.cpu_pool``) against the serial loop:
the same observations, rewards, flags, qpos/qvel and saved states, bit for bit, across resets."""

import pickle

import numpy as np
import pytest

from jax_env.batch import BatchEnv
from jax_env.cpu_pool import resolve_workers


def _same(x, y):
    if isinstance(x, np.ndarray):
        return isinstance(y, np.ndarray) and x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y)
    if isinstance(x, (list, tuple)):
        return type(x) is type(y) and len(x) == len(y) and all(_same(a, b) for a, b in zip(x, y))
    if isinstance(x, dict):
        return x.keys() == y.keys() and all(_same(x[k], y[k]) for k in x)
    return type(x) is type(y) and x == y


def _assert_same_steps(a, b, actions):
    for t, act in enumerate(actions):
        for i, (x, y) in enumerate(zip(a.step(act), b.step(act))):
            assert _same(x, y), f"step {t}, output {i} differs"


@pytest.mark.parametrize("task", ["walker_walk", "cheetah_run"])
def test_the_cpu_backend_on_three_cores_steps_and_saves_as_one_core_does(task):
    # 5 environments in slices of 2, 2 and 1; episodes of 37 steps, so 300 steps cross 8 resets each
    seeds = [11, 12, 13, 14, 15]
    one = BatchEnv(task, seeds, backend="cpu", episode_len=37, threads=1)
    many = BatchEnv(task, seeds, backend="cpu", episode_len=37, threads=3)
    assert many._impl.workers == 3 and one._impl.workers == 1
    assert (one.obs_dim, one.act_dim, one.nq, one.nv) == (many.obs_dim, many.act_dim, many.nq, many.nv)
    assert _same(one.reset(), many.reset())
    rng = np.random.default_rng(5)
    actions = rng.uniform(-1, 1, size=(300, len(seeds), one.act_dim)).astype(np.float32)
    _assert_same_steps(one, many, actions[:200])
    blob = many.get_state()
    assert _same(pickle.loads(blob), pickle.loads(one.get_state())), "saved states differ"
    # a state saved on three cores continues on one core, and one saved on one core on three
    fresh_one = BatchEnv(task, [0, 1, 2, 3, 4], backend="cpu", episode_len=37, threads=1)
    fresh_one.set_state(blob)
    many.set_state(one.get_state())
    _assert_same_steps(fresh_one, many, actions[200:])


def test_a_negative_thread_count_is_refused_by_name():
    with pytest.raises(ValueError, match="env.threads"):
        resolve_workers(-1, 4)
    assert resolve_workers(8, 3) == 3, "never more workers than environments"
    assert resolve_workers(0, 10**6) >= 1


def test_the_default_thread_count_uses_every_core_only_on_a_many_core_machine():
    assert resolve_workers(0, 15, cores=16) == 15, "one worker per environment up to the cores"
    assert resolve_workers(0, 64, cores=16) == 16
    assert resolve_workers(0, 15, cores=2) == 1, "a small machine steps the batch in the trainer's process"
    assert resolve_workers(2, 15, cores=2) == 2, "an explicit count is kept"


def test_the_workers_import_the_jax_env_this_process_runs_not_one_in_the_working_directory(tmp_path, monkeypatch):
    # on the GPU box the trainer runs the package's jax_env from a checkout of the repository; `python -c`
    # puts the working directory first, so without the fix the workers import the checkout's jax_env, another
    # version (bench/results/2026-12-22-h100-cheetah-sweep.md: its states lacked a key the package's pool joined,
    # and every cheetah sweep failed)
    decoy = tmp_path / "jax_env"
    decoy.mkdir()
    (decoy / "__init__.py").write_text("raise ImportError('the decoy jax_env in the working directory')\n")
    monkeypatch.chdir(tmp_path)
    env = BatchEnv("walker_walk", [3, 4], backend="cpu", episode_len=20, threads=2)
    assert env._impl.workers == 2
    env.reset()
    env.step(np.zeros((2, env.act_dim), np.float32))
    env.set_state(env.get_state())
