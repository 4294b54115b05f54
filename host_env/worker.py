"""One worker of qpa's host backend: steps a slice of the environments for the Rust side (crates/qpa-env/src/host.rs).

Runs as ``<env.python> -u host_env/worker.py`` under any interpreter with numpy and the task's package
(gymnasium, or metaworld in its own venv). Protocol, one line each way:

- stdin line 1: the init message (JSON): task kind and id, gymnasium kwargs, this worker's seeds, the index
  ``lo`` of its first environment among ``n``, the time limit, the shared file's path.
  Answer: ``{"obs_dim", "act_dim", "info_names"}``.
- then commands ``map`` (map the shared file, which the Rust side has sized), ``reset``, ``step``; each is
  answered ``{"ok": true}`` once this worker's part of the shared file is written. End of input: exit.
- ``get_state`` is answered ``{"ok": true, "envs": [...]}``, one base64 string per environment of this worker
  (see ``save_env``), or ``{"ok": true, "unsaveable": <why>}`` where an environment cannot be pickled;
  ``set_state {"envs": [...]}`` (one line) restores them and is answered ``{"ok": true}``.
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

import base64
import faulthandler
import io
import json
import os
import pickle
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


def _mujoco(env):
    """The MjModel and MjData of a MuJoCo environment (gymnasium's ``MujocoEnv``, MetaWorld), else None."""
    u = getattr(env, "unwrapped", env)
    model, data = getattr(u, "model", None), getattr(u, "data", None)
    if type(model).__name__ == "MjModel" and type(data).__name__ == "MjData":
        return model, data
    return None


def _is_mujoco(obj, name: str) -> bool:
    return type(obj).__name__ == name and type(obj).__module__.startswith("mujoco")


_REFERENCE_MODELS: dict = {}


def _model_fields(model) -> dict:
    """The model's numeric arrays and its options' values by name (views into the model, where arrays)."""
    out = {}
    for name in dir(model):
        if not name.startswith("_") and isinstance(a := getattr(model, name, None), np.ndarray):
            out[name] = a
    for name in dir(model.opt):
        if not name.startswith("_") and isinstance(v := getattr(model.opt, name, None), (int, float, np.ndarray)):
            out["opt." + name] = v
    return out


def _reference(env):
    """The model as MuJoCo compiles it from the environment's XML (``fullpath``, gymnasium's and MetaWorld's
    attribute), before any reset moved a body or a site; None where the environment has no such file."""
    import mujoco

    path = getattr(getattr(env, "unwrapped", env), "fullpath", None)
    if not isinstance(path, str) or not os.path.isfile(path):
        return None
    if path not in _REFERENCE_MODELS:
        _REFERENCE_MODELS[path] = _model_fields(mujoco.MjModel.from_xml_path(path))
    return _REFERENCE_MODELS[path]


def _model_changes(model, ref) -> dict:
    """What a reset made of the model (MetaWorld moves its objects by writing ``body_pos`` and the like):
    every field that differs from the compiled reference, or every field where there is none."""
    out = {}
    for name, v in _model_fields(model).items():
        r = None if ref is None else ref.get(name)
        if r is None or np.shape(r) != np.shape(v) or not np.array_equal(r, v, equal_nan=True):
            out[name] = np.copy(v)
    return out


def _set_model(model, changes: dict, ref) -> None:
    fields = _model_fields(model)
    for name in set(changes) | set(ref or {}):
        if name not in fields:
            raise pickle.UnpicklingError(f"the saved MuJoCo model has a field {name!r} this model has not")
        v = changes[name] if name in changes else ref[name]
        if name.startswith("opt."):
            setattr(model.opt, name[4:], v)
        elif np.shape(v) != fields[name].shape:
            raise pickle.UnpicklingError(f"the saved MuJoCo model's {name} is {np.shape(v)}, this model's {fields[name].shape}")
        elif not np.array_equal(fields[name], v, equal_nan=True):
            fields[name][...] = v


def _object(cls):
    return cls.__new__(cls)


def _set_dict(obj, d):
    obj.__dict__.update(d)


def save_env(env) -> bytes:
    """Everything ``env`` is, its wrappers' and its own attributes pickled, with its MuJoCo model and data,
    if any, saved apart: the model as the fields a reset changed from the one compiled from its XML (the
    restoring worker made the same task), and the data as MuJoCo's whole integration
    state (``mj_getState``: qpos, qvel, act, controls, time and the solver's warm start). Pickling the data
    itself would take ~22 MB an environment for MetaWorld; dm_control's qpos/qvel alone drifts on restore
    (``jax_env.batch._integration_state``). Raises ``pickle.PicklingError`` for an environment that holds
    something pickle cannot save, or a second MuJoCo model."""
    mj = _mujoco(env)
    import gymnasium

    if mj is not None:
        import mujoco

        # once, though the environment and its renderer both refer to the model and the data
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(mj[0], spec))
        mujoco.mj_getState(mj[0], mj[1], state, spec)
        saved = {id(mj[0]): ("mjmodel", _model_changes(mj[0], _reference(env))), id(mj[1]): ("mjdata", state)}

    class Saver(pickle.Pickler):
        def reducer_override(self, obj):
            # an environment or wrapper as its attributes: EzPickle's own pickling (MetaWorld's) saves only
            # the arguments it was made with, and unpickling it makes a fresh environment
            if isinstance(obj, (gymnasium.Env, gymnasium.Wrapper)) and not isinstance(obj, type):
                return _object, (type(obj),), dict(vars(obj)), None, None, _set_dict
            return NotImplemented

        def persistent_id(self, obj):
            if mj is not None and (obj is mj[0] or obj is mj[1]):
                return saved[id(obj)]
            if _is_mujoco(obj, "MjModel") or _is_mujoco(obj, "MjData"):
                raise pickle.PicklingError(f"a MuJoCo {type(obj).__name__} other than the environment's own")
            return None

    buf = io.BytesIO()
    Saver(buf, protocol=pickle.HIGHEST_PROTOCOL).dump(env)
    return buf.getvalue()


def load_env(live, blob: bytes):
    """The environment ``save_env`` saved, rebuilt around ``live``'s MuJoCo model and data (``live`` is the
    same task made by this worker): the data gets the saved integration state, then ``mj_forward`` recomputes
    what follows from it (positions of bodies and sites that observations read)."""
    mj = _mujoco(live)

    class Loader(pickle.Unpickler):
        def persistent_load(self, pid):
            if mj is None:
                raise pickle.UnpicklingError("the saved environment has a MuJoCo model, this one has none")
            if pid[0] == "mjmodel":
                _set_model(mj[0], pid[1], _reference(live))
                return mj[0]
            import mujoco

            spec = mujoco.mjtState.mjSTATE_INTEGRATION
            want = mujoco.mj_stateSize(mj[0], spec)
            if np.shape(pid[1]) != (want,):
                raise pickle.UnpicklingError(f"a MuJoCo state of {np.shape(pid[1])} values, this model's has {want}")
            mujoco.mj_setState(mj[0], mj[1], pid[1], spec)
            return mj[1]

    env = Loader(io.BytesIO(blob)).load()
    if mj is not None:
        import mujoco

        # mj_forward writes the warm start too (1e-14 apart on MetaWorld, mujoco 3.3), and the steps after a
        # restore would follow it, not the saved run
        warm = mj[1].qacc_warmstart.copy()
        mujoco.mj_forward(mj[0], mj[1])
        mj[1].qacc_warmstart[:] = warm
    return env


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

    def get_state(self) -> dict:
        return {"env": save_env(self.env), "first": self.first}

    def set_state(self, s: dict) -> None:
        self.env = load_env(self.env, s["env"])
        self.first = s["first"]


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

    def get_state(self) -> dict:
        return {"env": save_env(self.env), "success": self.success}

    def set_state(self, s: dict) -> None:
        self.env = load_env(self.env, s["env"])
        self.success = s["success"]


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

    def get_state(self) -> dict:
        """This worker's environments as base64 strings, each with its step in the episode; or, where one
        cannot be pickled, why (the pool stays usable: only checkpoints are refused)."""
        try:
            states = [pickle.dumps({"t": int(t), "task": e.get_state()}) for e, t in zip(self.envs, self.t)]
        except (pickle.PicklingError, TypeError, AttributeError) as err:
            return {"ok": True, "unsaveable": f"{type(err).__name__}: {err}"}
        return {"ok": True, "envs": [base64.b64encode(b).decode("ascii") for b in states]}

    def set_state(self, arg: str) -> None:
        envs = json.loads(arg)["envs"]
        if len(envs) != len(self.envs):
            raise ValueError(f"set_state: {len(envs)} environment states for this worker's {len(self.envs)} environments")
        for j, (e, b) in enumerate(zip(self.envs, envs)):
            s = pickle.loads(base64.b64decode(b))
            e.set_state(s["task"])
            self.t[j] = s["t"]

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
            elif cmd == "get_state":
                answer(batch.get_state())
                continue
            elif cmd.startswith("set_state "):
                batch.set_state(cmd[len("set_state ") :])
            else:
                raise ValueError(f"unknown command {cmd[:80]!r}")
            answer({"ok": True})
        except BaseException:
            answer({"error": traceback.format_exc()})
            sys.exit(1)


if __name__ == "__main__":
    main()
