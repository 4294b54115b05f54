"""dm_control environments stepped on several CPU cores: the ``cpu`` backend's batch split into contiguous
slices; this process steps the first slice itself while one worker process per other slice runs the serial
reference loop on its own.

Why processes and not threads: MuJoCo's Python bindings release the GIL inside ``mj_step``, but most of
a dm_control control step is Python under the GIL (action checks, named-index observations, rewards,
about two thirds of walker's step and more of cheetah's), so threads cap near 1.5x whatever the core count.

Bit-identical to one process by construction: every worker is ``batch._DmControl`` (the serial loop)
on its own environments, made from the same seeds; environments share no state, so which process steps
which one changes nothing. ``get_state`` joins the slices into the serial layout, so saved states move
freely between thread counts.

What this does not do: rebalance slices, restart a dead worker (its error ends the batch), or share a
pool between batches.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import traceback
from multiprocessing.connection import Connection

import numpy as np


# ``env.threads = 0`` (the default) uses every core from this many on; below, the batch steps in the
# trainer's process: 15 workers stepped 15 walker_run environments 2.9x faster than one on a 16-core box
# (bench/results/2026-12-12-h100-env-rows-and-cpu-crossover.md), while 2 workers on a shared 2-core machine were slower than
# one (bench/results/2026-12-12-devbox-cpu-backend-threads.md).
AUTO_MIN_CORES = 8


def resolve_workers(threads: int, n_envs: int, cores: int | None = None) -> int:
    """Worker processes for ``n_envs`` environments: ``threads``, or for 0 one per CPU core this process
    may use when it may use at least ``AUTO_MIN_CORES`` (else 1); never more than the environments."""
    if threads < 0:
        raise ValueError(f"env.threads must be >= 0 (0 = one per core on {AUTO_MIN_CORES} cores or more), got {threads}")
    if cores is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    auto = cores if cores >= AUTO_MIN_CORES else 1
    return max(1, min(threads or auto, n_envs))


def _python() -> str:
    """The interpreter to start workers with. Inside the Rust trainer ``sys.executable`` is the ``qpa``
    binary (Python is embedded), so fall back to the interpreter of the running Python's installation."""
    exe = sys.executable or ""
    if os.path.basename(exe).startswith("python") and os.path.exists(exe):
        return exe
    v = sys.version_info
    for name in (f"python{v.major}.{v.minor}", f"python{v.major}", "python"):
        p = os.path.join(sys.base_exec_prefix, "bin", name)
        if os.path.exists(p):
            return p
    raise RuntimeError(f"env.threads: no Python interpreter found beside {sys.base_exec_prefix} to start workers with")


def _worker(fd: int) -> None:
    """A worker's whole life: build its slice from the first message, then answer method calls until told
    to close or the parent goes away. Started as its own interpreter (not multiprocessing's spawn, which
    re-runs the parent's main script in every child)."""
    from jax_env.batch import _DmControl

    conn = Connection(fd)
    try:
        task, seeds, episode_len = conn.recv()
        env = _DmControl(task, seeds, episode_len, threads=1)
        conn.send(("ok", None))
    except BaseException:  # noqa: BLE001 - the parent raises it with this traceback
        conn.send(("err", traceback.format_exc()))
        return
    while True:
        try:
            method, arg = conn.recv()
        except (EOFError, OSError):  # the parent went away
            return
        if method == "close":
            return
        try:
            out = getattr(env, method)() if arg is None else getattr(env, method)(arg)
            conn.send(("ok", out))
        except BaseException:  # noqa: BLE001
            conn.send(("err", traceback.format_exc()))


class CpuPool:
    """``len(seeds)`` dm_control environments of ``task`` on ``workers`` cores (this process and
    ``workers - 1`` worker processes); the same interface as ``batch._DmControl`` and the same results."""

    def __init__(self, task, seeds, episode_len, workers):
        from jax_env.batch import _DmControl

        python = _python()
        # the workers import what this process imports, from the same places
        child_env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
        # and this jax_env first: `python -c` puts the working directory ahead of PYTHONPATH, so a checkout's
        # jax_env there would shadow the installed one this process runs (on the GPU box: the package's)
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        self.bounds = [(int(a[0]), int(a[-1]) + 1) for a in np.array_split(np.arange(len(seeds)), workers)]
        self.conns, self.procs = [], []
        for lo, hi in self.bounds[1:]:
            parent, child = socket.socketpair()
            code = f"import sys; sys.path.insert(0, {root!r}); from jax_env.cpu_pool import _worker; _worker({child.fileno()})"
            # process_group=0: a terminal's Ctrl-C or `timeout`'s signal to the group reaches the trainer
            # alone, which saves every worker's state in its checkpoint before the workers are closed
            p = subprocess.Popen(
                [python, "-c", code], pass_fds=(child.fileno(),), env=child_env, stdin=subprocess.DEVNULL, process_group=0
            )
            child.close()
            conn = Connection(parent.detach())
            conn.send((task, [int(x) for x in seeds[lo:hi]], episode_len))
            self.conns.append(conn)
            self.procs.append(p)
        # the workers import and build while this process makes its own slice
        lo, hi = self.bounds[0]
        try:
            self.local = _DmControl(task, list(seeds[lo:hi]), episode_len, threads=1)
        except BaseException:
            self.close()
            raise
        self._gather([None])
        # dims() resets the first environment (drawing from its stream): only slice 0's, as serially
        self._dims = self.local.dims()

    def _gather(self, first):
        """``first`` (this process's own part) followed by every worker's answer, in slice order."""
        outs, errors = list(first), []
        for i, c in enumerate(self.conns):
            try:
                status, out = c.recv()
            except EOFError:
                status, out = "err", f"worker {i + 1} (pid {self.procs[i].pid}) exited with code {self.procs[i].poll()}"
            (outs if status == "ok" else errors).append(out)
        if errors:
            self.close()
            raise RuntimeError(f"cpu backend worker failed:\n{errors[0]}")
        return outs

    def _call(self, method, args=None):
        self._send(method, args)
        return self._finish(method, args)

    def _send(self, method, args=None):
        """``method`` sent to every worker (with its slice of ``args``); ``_finish`` runs this process's part
        and gathers the answers."""
        if len(self.conns) != len(self.bounds) - 1:
            raise RuntimeError("cpu backend: the worker processes were closed after an error")
        for i, c in enumerate(self.conns):
            c.send((method, None if args is None else args[i + 1]))

    def _finish(self, method, args=None):
        try:
            own = getattr(self.local, method)() if args is None else getattr(self.local, method)(args[0])
        except BaseException:
            self._gather([])  # leave no answer unread in a pipe
            raise
        return self._gather([own])

    def dims(self):
        return self._dims

    def reset(self):
        return np.concatenate(self._call("reset"))

    def step(self, actions):
        self.step_begin(actions)
        return self.step_end()

    def step_begin(self, actions):
        """The workers start stepping their slices; this process steps its own in ``step_end``, then gathers."""
        self._begun = [actions[lo:hi] for lo, hi in self.bounds]
        self._send("step", self._begun)

    def step_end(self):
        args, self._begun = self._begun, None
        parts = self._finish("step", args)
        return tuple(np.concatenate(col) for col in zip(*parts))

    def get_state(self):
        parts = self._call("get_state")
        return {k: np.concatenate([p[k] for p in parts]) if k == "t" else [x for p in parts for x in p[k]] for k in parts[0]}

    def set_state(self, s):
        self._call("set_state", [{k: v[lo:hi] for k, v in s.items()} for lo, hi in self.bounds])

    def close(self):
        for c, p in zip(self.conns, self.procs):
            try:
                c.send(("close", None))
            except (OSError, ValueError):
                pass
            c.close()
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        self.conns, self.procs = [], []

    def __del__(self):
        if getattr(self, "conns", None):
            self.close()
