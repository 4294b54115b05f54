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


#: dm_control (domain, task) of every ported task.
DM_CONTROL_NAMES = {"walker_walk": ("walker", "walk"), "walker_run": ("walker", "run"), "cheetah_run": ("cheetah", "run")}

TASKS: dict[str, Callable[[str], MjxTask]] = {"walker_walk": _walker(1.0), "walker_run": _walker(8.0), "cheetah_run": _cheetah}


def make_task(name: str, solver: str = "fast") -> MjxTask:
    """A task by config name; ``solver`` is 'fast' (MuJoCo Playground-like iterations) or 'dm_control'."""
    if name not in TASKS:
        raise KeyError(f"unknown task {name!r} (known: {', '.join(sorted(TASKS))})")
    return TASKS[name](solver)
