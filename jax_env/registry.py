"""Task names (as in the configs) to constructors."""

from typing import Callable

from jax_env.base import MjxTask


def _walker(speed: float) -> Callable[[str], MjxTask]:
    def make(solver: str) -> MjxTask:
        from jax_env.walker import Walker

        return Walker(speed, solver)

    return make


def _cheetah(solver: str) -> MjxTask:
    from jax_env.cheetah import Cheetah

    return Cheetah(solver)


def _humanoid_stand(solver: str) -> MjxTask:
    from jax_env.humanoid import Humanoid

    return Humanoid(solver)


def _quadruped(speed: float) -> Callable[[str], MjxTask]:
    def make(solver: str) -> MjxTask:
        from jax_env.quadruped import Quadruped

        return Quadruped(speed, solver)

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

TASKS: dict[str, Callable[[str], MjxTask]] = {
    "walker_walk": _walker(1.0),
    "walker_run": _walker(8.0),
    "cheetah_run": _cheetah,
    "humanoid_stand": _humanoid_stand,
    "quadruped_walk": _quadruped(0.5),
    "quadruped_run": _quadruped(5.0),
}


def make_task(name: str, solver: str = "fast") -> MjxTask:
    """A task by config name; ``solver`` is 'fast' (MuJoCo Playground-like iterations) or 'dm_control'."""
    if name not in TASKS:
        raise KeyError(f"unknown task {name!r} (known: {', '.join(sorted(TASKS))})")
    return TASKS[name](solver)
