"""Task names (as in the configs) to constructors: ``constructor(solver, impl, worlds)``."""

from typing import Callable

from jax_env.base import MjxTask


def _walker(speed: float) -> Callable[..., MjxTask]:
    def make(solver: str, impl: str, worlds: int) -> MjxTask:
        from jax_env.walker import Walker

        return Walker(speed, solver, impl, worlds)

    return make


def _cheetah(solver: str, impl: str, worlds: int) -> MjxTask:
    from jax_env.cheetah import Cheetah

    return Cheetah(solver, impl, worlds)


def _humanoid_stand(solver: str, impl: str, worlds: int) -> MjxTask:
    from jax_env.humanoid import Humanoid

    return Humanoid(solver, impl, worlds)


def _quadruped(speed: float) -> Callable[..., MjxTask]:
    def make(solver: str, impl: str, worlds: int) -> MjxTask:
        from jax_env.quadruped import Quadruped

        return Quadruped(speed, solver, impl, worlds)

    return make


#: dm_control (domain, task) of every ported task.
DM_CONTROL_NAMES = {
    "walker_walk": ("walker", "walk"),
    "walker_run": ("walker", "run"),
    "cheetah_run": ("cheetah", "run"),
    "humanoid_stand": ("humanoid", "stand"),
    "quadruped_walk": ("quadruped", "walk"),
    "quadruped_run": ("quadruped", "run"),
}

TASKS: dict[str, Callable[..., MjxTask]] = {
    "walker_walk": _walker(1.0),
    "walker_run": _walker(8.0),
    "cheetah_run": _cheetah,
    "humanoid_stand": _humanoid_stand,
    "quadruped_walk": _quadruped(0.5),
    "quadruped_run": _quadruped(5.0),
}


def make_task(name: str, solver: str = "fast", impl: str = "jax", worlds: int = 1) -> MjxTask:
    """A task by config name; ``solver`` is 'fast' (MuJoCo Playground-like iterations) or 'dm_control';
    ``impl`` 'jax' (MJX) or 'warp' (MuJoCo Warp through MJX, sized for ``worlds`` environments a call)."""
    if name not in TASKS:
        raise KeyError(f"unknown task {name!r} (known: {', '.join(sorted(TASKS))})")
    if impl != "warp":
        return TASKS[name](solver, impl, worlds)
    from jax_env.warp_impl import WarpError, require_warp

    require_warp()  # its message names what to install, not a task
    try:
        return TASKS[name](solver, impl, worlds)
    except WarpError as e:
        raise WarpError(f"warp backend cannot run {name}: {e}") from e
