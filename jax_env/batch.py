"""The environment batch the Rust trainer drives: ``R × E`` environments stepped by one call.

Backends:
- ``mjx``: the ported tasks, ``jax.vmap``-ed and jitted once per task and batch size (GPU, or CPU JAX).
- ``warp``: the same tasks, resets and batching, the physics stepped by MuJoCo Warp through MJX
  (``warp_impl``: a CUDA GPU, else Warp's CPU kernels).
- ``cpu``: dm_control's own suite, one environment after another (the reference and the CPU fallback);
  with ``threads`` != 1 the batch is split over worker processes (``jax_env.cpu_pool``), same results.

Every step returns host numpy arrays: the true successor observation, the observation to act on next
(after auto-reset), reward, termination/truncation flags, a flag for environments reset because their
state went non-finite (their transition must not enter any buffer), and each successor's physics state
(qpos, qvel) for rendering queried segments later.
"""

from __future__ import annotations

import pickle

import numpy as np

from jax_env.registry import DM_CONTROL_NAMES

EPISODE_LEN = 1000
#: env.backend values this module runs (the config's `auto`, `native` and `host` are resolved in Rust).
BACKENDS = ("mjx", "warp", "cpu")


class StepOut(tuple):
    """(next_obs, obs, reward, terminated, truncated, nan_reset, qpos, qvel) as float32 / bool arrays."""


def _flat(obs) -> np.ndarray:
    return np.concatenate([np.asarray(v, dtype=np.float32).ravel() for v in obs.values()])


class BatchEnv:
    """``len(seeds)`` environments of ``task``; environment i draws its resets from ``seeds[i]``."""

    def __init__(self, task: str, seeds, backend: str = "mjx", solver: str = "fast", episode_len: int = EPISODE_LEN, threads: int = 1):
        if task not in DM_CONTROL_NAMES:
            raise ValueError(f"unknown task {task!r} (known: {', '.join(sorted(DM_CONTROL_NAMES))})")
        if backend not in BACKENDS:
            raise ValueError(f"env.backend must be one of {', '.join(BACKENDS)} for {task}, got {backend!r}")
        self.task_name = task
        self.n = len(seeds)
        self.episode_len = int(episode_len)
        self.backend = backend
        if backend == "cpu":
            self._impl = _DmControl(task, seeds, self.episode_len, threads)
        else:
            self._impl = _Mjx(task, seeds, solver, self.episode_len, impl="jax" if backend == "mjx" else "warp")
        self.obs_dim, self.act_dim, self.nq, self.nv = self._impl.dims()
        self._stepping = False

    def reset(self) -> np.ndarray:
        self._idle("reset")
        return self._impl.reset()

    def step(self, actions: np.ndarray) -> tuple:
        self.step_begin(actions)
        return self.step_end()

    def step_begin(self, actions: np.ndarray) -> None:
        """The first half of ``step``: the environments start stepping with ``actions`` (MJX's step is
        dispatched to the device, the cpu backend's workers are sent their slices) and the call returns, so the
        caller can work while they step; ``step_end`` waits for the step and returns what ``step`` would."""
        if self._stepping:
            raise RuntimeError("step_begin: the step begun before has not been ended (step_end)")
        actions = np.asarray(actions, dtype=np.float32).reshape(self.n, self.act_dim)
        self._impl.step_begin(actions)
        self._stepping = True

    def step_end(self) -> tuple:
        if not self._stepping:
            raise RuntimeError("step_end: no step was begun (step_begin)")
        self._stepping = False
        return self._impl.step_end()

    def _idle(self, what: str) -> None:
        if self._stepping:
            raise RuntimeError(f"{what}: a step was begun and not ended (step_end first)")

    def get_state(self) -> bytes:
        """Every environment's state, mid-episode included, and what its later resets draw from."""
        self._idle("get_state")
        return pickle.dumps({"task": self.task_name, "backend": self.backend, "n": self.n, "impl": self._impl.get_state()})

    def get_state_of(self, lo: int, hi: int) -> bytes:
        """``get_state`` of environments ``lo:hi`` alone, for ``set_state`` of a batch of ``hi - lo``."""
        if not 0 <= lo < hi <= self.n:
            raise ValueError(f"environments {lo}:{hi} of {self.n}")
        self._idle("get_state_of")
        part = self._impl.get_state_of(lo, hi)
        return pickle.dumps({"task": self.task_name, "backend": self.backend, "n": hi - lo, "impl": part})

    def set_state(self, blob: bytes) -> None:
        self._idle("set_state")
        s = pickle.loads(blob)
        mine = {"task": self.task_name, "backend": self.backend, "n": self.n}
        theirs = {k: s.get(k) for k in mine}
        if theirs != mine:
            raise ValueError(f"environment state is for {theirs}, these environments are {mine}")
        self._impl.set_state(s["impl"])


class _DmControl:
    """dm_control's suite, stepped one environment after another; ``threads`` != 1 (0 = one per core on 8 or
    more) hands the batch to worker processes that each run this serial loop on a slice (``jax_env.cpu_pool``)."""

    def __init__(self, task, seeds, episode_len, threads=1):
        from jax_env.cpu_pool import CpuPool, resolve_workers

        self.workers = resolve_workers(int(threads), len(seeds))
        self.pool = CpuPool(task, list(seeds), episode_len, self.workers) if self.workers > 1 else None
        if self.pool is not None:
            return
        from dm_control import suite

        domain, name = DM_CONTROL_NAMES[task]
        self.envs = [suite.load(domain, name, task_kwargs={"random": int(s)}) for s in seeds]
        self.episode_len = episode_len
        self.t = np.zeros(len(seeds), dtype=np.int64)

    def dims(self):
        if self.pool is not None:
            return self.pool.dims()
        e = self.envs[0]
        obs = _flat(e.reset().observation)
        return obs.shape[0], e.action_spec().shape[0], e.physics.model.nq, e.physics.model.nv

    def reset(self):
        if self.pool is not None:
            return self.pool.reset()
        self.t[:] = 0
        return np.stack([_flat(e.reset().observation) for e in self.envs])

    def step(self, actions):
        self.step_begin(actions)
        return self.step_end()

    def step_begin(self, actions):
        if self.pool is not None:
            return self.pool.step_begin(actions)
        self._actions = actions

    def step_end(self):
        if self.pool is not None:
            return self.pool.step_end()
        actions, self._actions = self._actions, None
        n = len(self.envs)
        next_obs, obs, reward = [], [], np.zeros(n, np.float32)
        trunc, nan = np.zeros(n, bool), np.zeros(n, bool)
        qpos, qvel = [], []
        for i, e in enumerate(self.envs):
            ts = e.step(actions[i])
            self.t[i] += 1
            o = _flat(ts.observation)
            next_obs.append(o)
            reward[i] = ts.reward if ts.reward is not None else 0.0
            qpos.append(e.physics.data.qpos.astype(np.float32))
            qvel.append(e.physics.data.qvel.astype(np.float32))
            nan[i] = not (np.isfinite(o).all() and np.isfinite(reward[i]))
            trunc[i] = ts.last() or self.t[i] >= self.episode_len
            if trunc[i] or nan[i]:
                o = _flat(e.reset().observation)
                self.t[i] = 0
            obs.append(o)
        return (np.stack(next_obs), np.stack(obs), reward, np.zeros(n, bool), trunc, nan, np.stack(qpos), np.stack(qvel))

    def get_state(self):
        if self.pool is not None:
            return self.pool.get_state()
        return {
            "t": self.t.copy(),
            "integration": [_integration_state(e.physics) for e in self.envs],
            "random": [e.task.random.get_state() for e in self.envs],
            "env_steps": [(e._step_count, e._reset_next_step) for e in self.envs],
        }

    def get_state_of(self, lo, hi):
        # every entry is per environment, in batch order (the pool's too: it joins its workers' in order)
        return {k: v[lo:hi] for k, v in self.get_state().items()}

    def set_state(self, s):
        if self.pool is not None:
            return self.pool.set_state(s)
        self.t = s["t"].copy()
        if "integration" in s:
            for e, full in zip(self.envs, s["integration"]):
                _set_integration_state(e.physics, full)
        else:
            # a state saved before the integration state was: dm_control's qpos, qvel and act alone, which
            # resume close to, not exactly on, the run that was saved
            for e, p in zip(self.envs, s["physics"]):
                with e.physics.reset_context():
                    e.physics.set_state(p)
        for e, r, (count, reset_next) in zip(self.envs, s["random"], s["env_steps"]):
            e.task.random.set_state(r)
            e._step_count, e._reset_next_step = count, reset_next


def _state_spec():
    import mujoco

    return mujoco.mjtState.mjSTATE_INTEGRATION


def _integration_state(physics) -> np.ndarray:
    """MuJoCo's whole integration state: dm_control's ``get_state`` (qpos, qvel, act) leaves out the time,
    controls, applied forces and the solver's warm start (``qacc_warmstart``). Without the warm start a
    restored walker steps within solver tolerance of the saved one, and the difference grows: qpos 0.37 apart
    after 300 steps (dm_control 1.0.52, mujoco 4.0.1)."""
    import mujoco

    spec = _state_spec()
    out = np.empty(mujoco.mj_stateSize(physics.model.ptr, spec))
    mujoco.mj_getState(physics.model.ptr, physics.data.ptr, out, spec)
    return out


def _set_integration_state(physics, state: np.ndarray) -> None:
    import mujoco

    spec = _state_spec()
    want = mujoco.mj_stateSize(physics.model.ptr, spec)
    if np.shape(state) != (want,):
        raise ValueError(f"environment state: an integration state of {np.shape(state)} values, this model's has {want}")
    mujoco.mj_setState(physics.model.ptr, physics.data.ptr, np.asarray(state, dtype=np.float64), spec)
    # derived quantities (positions, sensors) for the next step, as dm_control's reset_context leaves them;
    # mj_forward does not touch the warm start
    physics.forward()


class _Mjx:
    def __init__(self, task, seeds, solver, episode_len, impl="jax"):
        import jax

        from jax_env.registry import make_task

        self.jax = jax
        self.name = task
        self.task = make_task(task, solver, impl, worlds=len(seeds))
        self.episode_len = episode_len
        self.keys = jax.vmap(jax.random.PRNGKey)(np.asarray(seeds, dtype=np.uint32))
        self._reset = jax.jit(jax.vmap(self.task.reset))
        self._step = jax.jit(jax.vmap(self.task.step))
        self._where = jax.jit(jax.vmap(_select))
        self.state = None
        self.t = np.zeros(len(seeds), dtype=np.int64)

    def dims(self):
        m = self.task.mj_model
        return self.task.obs_dim, self.task.act_dim, m.nq, m.nv

    def _fresh(self):
        split = self.jax.vmap(lambda k: self.jax.random.split(k, 2))(self.keys)
        self.keys = split[:, 0]
        return self._reset(split[:, 1])

    def reset(self):
        self.state = self._fresh()
        self.t[:] = 0
        return np.asarray(self.state.obs)

    def step(self, actions):
        self.step_begin(actions)
        return self.step_end()

    def step_begin(self, actions):
        # (JAX dispatches the jitted step and returns; the device_get in step_end waits for it)
        self.state = self._step(self.state, self.jax.numpy.asarray(actions))

    def step_end(self):
        jax = self.jax
        fetch = (self.state.obs, self.state.reward, self.state.data.qpos, self.state.data.qvel)
        if self.task.warp_sizes:
            # Warp's counts of contacts (whole batch) and constraint rows (per world), in the same transfer
            fetch += (self.state.data._impl.nacon, self.state.data._impl.nefc)
        next_obs, reward, qpos, qvel, *counts = jax.device_get(fetch)
        if counts:
            self._check_warp_sizes(*counts)
        next_obs, reward = np.asarray(next_obs), np.asarray(reward)
        self.t += 1
        nan = ~(np.isfinite(next_obs).all(axis=1) & np.isfinite(qpos).all(axis=1) & np.isfinite(qvel).all(axis=1) & np.isfinite(reward))
        trunc = self.t >= self.episode_len
        obs = next_obs
        done = trunc | nan
        if done.any():
            fresh = self._fresh()
            self.state = self._where(jax.numpy.asarray(done), fresh, self.state)
            obs = np.asarray(self.state.obs)
            self.t[done] = 0
        n = len(self.t)
        return (next_obs, obs, reward, np.zeros(n, bool), trunc & ~nan, nan, np.asarray(qpos), np.asarray(qvel))

    def _check_warp_sizes(self, nacon, nefc):
        from jax_env.warp_impl import overflow

        what = overflow(nacon, nefc, self.task.warp_sizes)
        if what is not None:
            raise RuntimeError(f"warp backend, {self.name}: MuJoCo Warp's buffers overflowed ({what}); what did not fit was dropped")

    def get_state(self):
        leaves = self.jax.tree_util.tree_leaves(self.state) if self.state is not None else None
        return {"t": self.t.copy(), "keys": np.asarray(self.keys), "leaves": None if leaves is None else [np.asarray(x) for x in leaves]}

    def get_state_of(self, lo, hi):
        if self.task.warp_sizes:
            # (Warp's contact buffer is one for the whole batch: no environment's part can be cut out of it)
            raise NotImplementedError("the warp backend cannot save a part of its batch")
        s = self.get_state()
        leaves = s["leaves"]
        return {"t": s["t"][lo:hi], "keys": s["keys"][lo:hi], "leaves": None if leaves is None else [x[lo:hi] for x in leaves]}

    def set_state(self, s):
        jnp = self.jax.numpy
        self.keys = jnp.asarray(s["keys"])
        self.t = s["t"].copy()
        if s["leaves"] is None:
            self.state = None
            return
        # the tree's structure comes from a state of these environments; the saved leaves fill it
        template = self.state if self.state is not None else self._reset(self.keys)
        treedef = self.jax.tree_util.tree_structure(template)
        self.state = self.jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x) for x in s["leaves"]])


def _select(done, fresh, state):
    """One environment's ``fresh`` state where ``done`` else ``state`` (under ``vmap``). The physics data
    merges through ``Data.where``: Warp's contact buffer is one for the whole batch and is not selected."""
    import dataclasses

    import jax

    data = state.data.where(done, fresh.data)
    strip = lambda s: dataclasses.replace(s, data=None)  # noqa: E731
    rest = jax.tree_util.tree_map(lambda x, y: jax.numpy.where(done, x, y), strip(fresh), strip(state))
    return dataclasses.replace(rest, data=data)
