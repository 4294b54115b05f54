"""One worker of qpa's host backend: steps a slice of the environments for the Rust side (crates/qpa-env/src/host.rs).

Runs as ``<env.python> -u host_env/worker.py`` under any interpreter with numpy and the task's package
(gymnasium, or metaworld in its own venv). Protocol, one line each way:

- stdin line 1: the init message (JSON): task kind and id, gymnasium kwargs, this worker's seeds, the index
  ``lo`` of its first environment among ``n``, the time limit, the shared file's path.
  Answer: ``{"obs_dim", "act_dim", "info_names"}``.
- then commands ``map`` (map the shared file, which the Rust side has sized), ``reset``, ``step``; each is
  answered ``{"ok": true}`` once this worker's part of the shared file is written. End of input: exit.
- any exception is answered ``{"error": <traceback>}`` and the worker exits 1.

Shared file layout (float32, native order, the same as ``host::Layout``): actions ``[n, act]``, then next_obs
``[n, obs]``, obs ``[n, obs]``, reward, terminated, truncated, nan_reset ``[n]`` each, info ``[n, info]``.

Step semantics match the other backends: an environment whose episode ends (terminated, time limit
``episode_len``, or a non-finite observation or reward) resets at once; ``next_obs`` is the successor and
``obs`` the observation to act on next. Actions arrive in [-1, 1] and are mapped linearly onto a finite Box
action space (unchanged when it already is [-1, 1]).

What this does not do: discrete action spaces, rendering, vectorised gymnasium envs.
"""

from __future__ import annotations

import faulthandler
import json
import os
import signal
import sys
import traceback

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def scale_action(a: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Map ``a`` in [-1, 1] onto the Box [low, high]: unchanged for [-1, 1], linear when the bounds are finite."""
    if np.all(low == -1) and np.all(high == 1):
        return a
    if np.all(np.isfinite(low)) and np.all(np.isfinite(high)):
        return np.clip(low + (a + 1.0) * 0.5 * (high - low), low, high)
    return a


class GymEnv:
    """``gymnasium.make(id, max_episode_steps=episode_len, **kwargs)``; seeded once, at its first reset."""

    info_names: list[str] = []

    def __init__(self, env_id: str, kwargs: dict, seed: int, episode_len: int):
        import gymnasium as gym

        self.gym = gym
        self.env = gym.make(env_id, max_episode_steps=episode_len, **kwargs)
        space = self.env.action_space
        if not isinstance(space, gym.spaces.Box):
            raise TypeError(f"{env_id} has a {type(space).__name__} action space; the host backend needs a Box (continuous actions)")
        self.low, self.high = space.low, space.high
        self.act_dim = int(np.prod(space.shape))
        self.act_shape = space.shape
        self.obs_dim = int(gym.spaces.flatdim(self.env.observation_space))
        self.seed = seed
        self.first = True

    def _flat(self, o) -> np.ndarray:
        return np.asarray(self.gym.spaces.flatten(self.env.observation_space, o), dtype=np.float32)

    def reset(self) -> np.ndarray:
        o, _ = self.env.reset(seed=self.seed if self.first else None)
        self.first = False
        return self._flat(o)

    def step(self, a: np.ndarray):
        a = scale_action(a.reshape(self.act_shape), self.low, self.high)
        o, r, term, trunc, _ = self.env.step(a)
        return self._flat(o), float(r), bool(term), bool(trunc), ()


class MetaWorldEnv:
    """A MetaWorld v3 task as B-Pref makes its v2 ones: the goal and object positions are drawn anew at every
    reset (``_freeze_rand_vec = False``; the env's own seeded RNG, not numpy's global one), goal hidden from the
    observation (MetaWorld's default), time limit ``episode_len`` (MetaWorld's is 500). ``success`` is 1 once any
    step of the episode so far succeeded, as B-Pref and QPA count an episode's success."""

    info_names = ["success"]

    def __init__(self, name: str, seed: int, episode_len: int):
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        if name not in ALL_V3_ENVIRONMENTS:
            raise ValueError(f"unknown MetaWorld v3 environment {name!r}")
        env = ALL_V3_ENVIRONMENTS[name]()
        env._freeze_rand_vec = False
        env._set_task_called = True
        env.seeded_rand_vec = True
        env.max_path_length = episode_len
        env.seed(seed)
        self.env = env
        self.low, self.high = env.action_space.low, env.action_space.high
        self.act_dim = int(env.action_space.shape[0])
        self.obs_dim = int(env.observation_space.shape[0])
        self.success = 0.0

    def reset(self) -> np.ndarray:
        o, _ = self.env.reset()
        self.success = 0.0
        return np.asarray(o, dtype=np.float32)

    def step(self, a: np.ndarray):
        a = scale_action(a, self.low, self.high)
        o, r, term, trunc, info = self.env.step(a)
        self.success = max(self.success, float(info["success"]))
        return np.asarray(o, dtype=np.float32), float(r), bool(term), bool(trunc), (self.success,)


def make_env(kind: str, env_id: str, kwargs: dict, seed: int, episode_len: int):
    if kind == "gym":
        return GymEnv(env_id, kwargs, seed, episode_len)
    if kind == "metaworld":
        return MetaWorldEnv(env_id, seed, episode_len)
    raise ValueError(f"unknown task kind {kind!r}")


class Batch:
    """This worker's environments ``[lo, lo + len(seeds))`` of ``n``."""

    def __init__(self, init: dict):
        self.lo, self.n = int(init["lo"]), int(init["n"])
        self.episode_len = int(init["episode_len"])
        self.envs = [make_env(init["kind"], init["id"], init.get("kwargs") or {}, int(s), self.episode_len) for s in init["seeds"]]
        first = self.envs[0]
        self.obs_dim, self.act_dim, self.info_names = first.obs_dim, first.act_dim, list(first.info_names)
        self.t = np.zeros(len(self.envs), dtype=np.int64)
        self.views = None

    def spec(self) -> dict:
        return {"obs_dim": self.obs_dim, "act_dim": self.act_dim, "info_names": self.info_names}

    def map(self, path: str) -> None:
        n, o, a, k = self.n, self.obs_dim, self.act_dim, len(self.info_names)
        buf = np.memmap(path, dtype=np.float32, mode="r+", shape=(n * (a + 2 * o + 4 + k),))
        parts, at = {}, 0
        for name, width in (("act", a), ("next_obs", o), ("obs", o), ("reward", 1), ("term", 1), ("trunc", 1), ("nan", 1), ("info", k)):
            parts[name] = buf[at : at + n * width].reshape(n, width)[self.lo : self.lo + len(self.envs)]
            at += n * width
        self.buf, self.views = buf, parts

    def reset(self) -> None:
        v = self.views
        for j, e in enumerate(self.envs):
            v["obs"][j] = e.reset()
            self.t[j] = 0

    def step(self) -> None:
        v = self.views
        actions = np.array(v["act"], dtype=np.float32)
        for j, e in enumerate(self.envs):
            o, r, term, trunc, info = e.step(actions[j])
            self.t[j] += 1
            nan = not (np.isfinite(o).all() and np.isfinite(r))
            trunc = (trunc or self.t[j] >= self.episode_len) and not nan
            term = term and not nan
            v["next_obs"][j] = o
            v["reward"][j] = r
            v["term"][j] = float(term)
            v["trunc"][j] = float(trunc)
            v["nan"][j] = float(nan)
            if info:
                v["info"][j] = info
            if term or trunc or nan:
                o = e.reset()
                self.t[j] = 0
            v["obs"][j] = o


def _die_with_parent() -> None:
    """Linux: be killed when the process that started us dies, so a killed trainer leaves no workers."""
    try:
        import ctypes

        ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def main() -> None:
    proto = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # whatever the environments print goes to stderr, never into the protocol
    sys.stdout = sys.stderr
    faulthandler.enable()  # a fatal signal (a crash in C) prints the Python stack to stderr
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # the Rust side asks a hung worker for its stack
    _die_with_parent()
    sys.path.insert(0, ROOT)

    def answer(msg: dict) -> None:
        proto.write(json.dumps(msg) + "\n")
        proto.flush()

    line = sys.stdin.readline()
    if not line:
        return
    try:
        init = json.loads(line)
        batch = Batch(init)
        answer(batch.spec())
    except BaseException:
        answer({"error": traceback.format_exc()})
        sys.exit(1)
    for line in sys.stdin:
        cmd = line.strip()
        try:
            if cmd == "map":
                batch.map(init["shm"])
            elif cmd == "reset":
                batch.reset()
            elif cmd == "step":
                batch.step()
            else:
                raise ValueError(f"unknown command {cmd!r}")
            answer({"ok": True})
        except BaseException:
            answer({"error": traceback.format_exc()})
            sys.exit(1)


if __name__ == "__main__":
    main()
