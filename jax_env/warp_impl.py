"""The ``warp`` backend's physics: MuJoCo Warp through MJX (``mjx.put_model(m, impl='warp')``), the copy
of MuJoCo Warp that mujoco-mjx ships, which needs only the ``warp-lang`` package. Warp runs its kernels on
the CUDA GPU JAX sees, else on the CPU (MuJoCo Warp calls CPU execution a development and debugging
target: it is slow, but gives the same numbers).

The tasks themselves do not change: they read the public ``mjx.Data`` fields (qpos, xpos, xmat,
sensordata, ...) both implementations fill. Two things differ from the JAX implementation:

- Data cannot be made from an ``mjx.Model`` (``mjx.make_data`` takes the ``MjModel``), and its contact
  arrays are one buffer shared by every world of a batch (``naconmax`` contacts in all), while its
  constraint rows are per world (``njmax``). Both are sized here from what the JAX implementation holds
  per world for the same model: its fixed contact list is every contact the model's geom pairs can make
  (``ncon``), with their constraint rows (``nefc``). So ``naconmax = worlds × ncon`` and ``njmax = nefc``,
  the memory the ``mjx`` backend spends on the same batch.
- The contact search of the humanoid and quadruped resets keeps using the JAX model (``MjxTask.mx_jax``):
  the reset distribution is the ``mjx`` backend's, to the draw.

Everything that can fail is made to fail when the environments are built (``WarpError``), not in the
middle of a run: warp-lang missing, ``put_model`` refusing the model, a control step that does not trace.
A step whose contacts or constraint rows overflow these sizes (MuJoCo Warp then drops them silently) is
caught after the step by ``overflow``.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

#: the warp-lang release this backend is tested with (jax_env/requirements.txt pins the same).
WARP_LANG = "warp-lang==1.19.0"


class WarpError(ValueError):
    """The warp backend cannot run here, or cannot run this task; the message says why."""


def require_warp() -> None:
    """Raise ``WarpError`` unless MJX can use MuJoCo Warp (warp-lang importable, MJX's copy loaded)."""
    import mujoco.mjx.warp as mjxw

    if not mjxw.WARP_INSTALLED:
        try:
            import warp  # noqa: F401  (the import error is the reason)

            reason = "mujoco.mjx.warp did not load warp"
        except Exception as e:  # ImportError, or warp's own RuntimeError at init
            reason = f"{type(e).__name__}: {e}"
        raise WarpError(f"warp backend needs warp-lang (pip install {WARP_LANG}; tests/run.sh installs it): {reason}")
    import warp

    # no banner and no line per kernel module loaded (hundreds a process); errors and warnings still print
    warp.config.log_level = warp.LOG_WARNING


def capacity(mx_jax: mjx.Model) -> tuple[int, int]:
    """(contacts, constraint rows) one world can have: the sizes of the JAX implementation's lists."""
    d = mjx.make_data(mx_jax)
    return int(d._impl.ncon), int(d._impl.nefc)


def put(mj_model: mujoco.MjModel, mx_jax: mjx.Model, worlds: int) -> tuple[mjx.Model, Callable[[], mjx.Data], dict]:
    """The Warp model, a function making blank Warp data for ``worlds`` worlds (call it inside the traced
    function), and the sizes chosen (``naconmax``, ``njmax``)."""
    require_warp()
    ncon, nefc = capacity(mx_jax)
    # at least one slot each: MuJoCo Warp skips collision altogether when naconmax is 0
    sizes = {"naconmax": max(1, worlds * ncon), "njmax": max(1, nefc)}
    try:
        mx = mjx.put_model(mj_model, impl="warp")
        blank = mjx.make_data(mj_model, impl="warp", **sizes)
    except Exception as e:
        raise WarpError(f"MuJoCo Warp refused the model ({type(e).__name__}: {e})") from e
    return _quiet_iteration_limits(mx), _in_trace(blank), sizes


def _quiet_iteration_limits(mx: mjx.Model) -> mjx.Model:
    """No printed warning when the solver stops at its iteration limits: the fast solver settings (2/5,
    4/8 iterations) stop there by design, as MJX's JAX solver does without a word; Warp would print
    two lines per world and step. Its buffer-overflow warnings stay on."""
    from mujoco.mjx.third_party.mujoco_warp._src.types import OverflowType

    quiet = int(mx.opt._impl.warn_overflow) & ~int(OverflowType.ITERATIONS | OverflowType.LS_ITERATIONS)
    return mx.replace(opt=mx.opt.replace(_impl=mx.opt._impl.replace(warn_overflow=quiet)))


def _in_trace(blank: mjx.Data) -> Callable[[], mjx.Data]:
    """``blank`` rebuilt on each call, its constant-valued arrays (the shared contact buffer, sized by the
    batch, among them) made by ``jnp.full`` rather than captured as constants of the traced function."""
    leaves, treedef = jax.tree_util.tree_flatten(blank)
    parts = []
    for x in leaves:
        a = np.asarray(x)
        if a.size > 0 and (a == a.flat[0]).all():
            parts.append((a.shape, a.dtype, a.flat[0].item()))
        else:
            parts.append(a)

    def make() -> mjx.Data:
        out = [jnp.full(p[0], p[2], p[1]) if isinstance(p, tuple) else jnp.asarray(p) for p in parts]
        return jax.tree_util.tree_unflatten(treedef, out)

    return make


def overflow(nacon: np.ndarray, nefc: np.ndarray, sizes: dict) -> str | None:
    """What overflowed in a step's Warp data (MuJoCo Warp counts past its sizes, then drops), or None."""
    nacon, nefc = int(np.max(nacon)), int(np.max(nefc))
    if nacon > sizes["naconmax"]:
        return f"{nacon} contacts in the batch, room for {sizes['naconmax']}"
    if nefc > sizes["njmax"]:
        return f"{nefc} constraint rows in one world, room for {sizes['njmax']}"
    return None
