"""JAX's persistent compilation cache for the MJX tasks: a task's jitted reset and step compile for tens of
seconds on a CPU and 30-110 s on a GPU per batch size; with the cache a second process (a resumed sweep, the
next device call) loads them from disk instead.

``QPA_JAX_CACHE`` chooses the directory, as ``QPA_KERNEL_CACHE`` does for the networks' kernels: unset,
``$XDG_CACHE_HOME/qpa/jax`` or ``~/.cache/qpa/jax``; ``off``: nothing is kept; anything else: that directory.
A ``JAX_COMPILATION_CACHE_DIR`` the user set wins over all three. Compiled programs are keyed by JAX on the
program, the JAX version, the device and the compile options, so a stale entry is never used.
"""

from __future__ import annotations

import os
from pathlib import Path

_done = False


def cache_dir() -> Path | None:
    """The directory ``QPA_JAX_CACHE`` chooses (``None``: off)."""
    v = os.environ.get("QPA_JAX_CACHE", "")
    if v == "off":
        return None
    if v:
        return Path(v)
    base = os.environ.get("XDG_CACHE_HOME") or (os.path.join(os.environ["HOME"], ".cache") if "HOME" in os.environ else None)
    return Path(base) / "qpa" / "jax" if base else None


def enable() -> Path | None:
    """Point JAX's persistent cache at :func:`cache_dir` (once per process, before the first compile);
    returns the directory in use."""
    global _done
    import jax

    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(os.environ["JAX_COMPILATION_CACHE_DIR"])
    d = cache_dir()
    if d is None or _done:
        return d
    d.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(d))
    # every program is kept (JAX's default keeps only those that took over a second): with a threshold, one
    # that compiled just under it in one process and just over it in a loaded one was compiled again every time
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    _done = True
    return d
