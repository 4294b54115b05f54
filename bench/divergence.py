"""How often a task's physics goes non-finite under saturating and random actions, per backend and solver.

The trainer resets an environment whose state went non-finite (``env/nan_resets``) and leaves the
transition out of every buffer; an evaluation episode that diverges is left out of its run's mean. This
measures how often that happens, so that a researcher can tell a solver setting that loses episodes
from one that does not. Policies: uniform random actions each step, random ±1 each step ("bang"), random
±1 held for 25 steps ("sticky": what an early deterministic policy's saturated tanh does), and all +1 /
all −1. Every environment runs ``--steps`` control steps from its own reset (auto-reset at 1000).

    python bench/divergence.py --tasks walker_walk cheetah_run --batch 32 --steps 1000 --out div.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # jax_env from this checkout

POLICIES = ("uniform", "bang", "sticky", "plus", "minus")


def actions(policy: str, rng: np.random.Generator, t: int, held: np.ndarray, n: int, a: int) -> np.ndarray:
    if policy == "uniform":
        return rng.uniform(-1.0, 1.0, (n, a)).astype(np.float32)
    if policy == "bang":
        return rng.choice(np.float32([-1.0, 1.0]), (n, a))
    if policy == "sticky":
        if t % 25 == 0:
            held[...] = rng.choice(np.float32([-1.0, 1.0]), (n, a))
        return held
    return np.full((n, a), 1.0 if policy == "plus" else -1.0, np.float32)


def measure(task: str, backend: str, solver: str, policy: str, batch: int, steps: int, seed: int) -> dict:
    from jax_env.batch import BatchEnv

    env = BatchEnv(task, list(range(seed, seed + batch)), backend=backend, solver=solver)
    env.reset()
    rng = np.random.default_rng(seed)
    held = np.zeros((batch, env.act_dim), np.float32)
    resets = 0
    first = []  # the control step (of this measurement) of each divergence
    start = time.perf_counter()
    for t in range(steps):
        out = env.step(actions(policy, rng, t, held, batch, env.act_dim))
        nan = out[5]
        resets += int(nan.sum())
        first.extend([t] * int(nan.sum()))
    wall = time.perf_counter() - start
    return {
        "task": task,
        "backend": backend,
        "solver": solver,
        "policy": policy,
        "batch": batch,
        "steps": steps,
        "nan_resets": resets,
        "per_1000_env_steps": 1000.0 * resets / (batch * steps),
        "first_steps": first[:20],
        "wall_s": round(wall, 2),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", default=["walker_walk"])
    p.add_argument("--backends", nargs="+", default=["mjx"], help="mjx, warp, cpu")
    p.add_argument("--solvers", nargs="+", default=["fast", "dm_control"], help="fast, dm_control (mjx/warp only)")
    p.add_argument("--policies", nargs="+", default=list(POLICIES), choices=POLICIES)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="JSON lines, one row per measurement (the file is replaced)")
    args = p.parse_args(argv)
    if args.out:
        open(args.out, "w").close()
    rows = []
    for task in args.tasks:
        for backend in args.backends:
            # the cpu backend is dm_control's own suite: its solver is dm_control's
            for solver in ["dm_control"] if backend == "cpu" else args.solvers:
                for policy in args.policies:
                    row = measure(task, backend, solver, policy, args.batch, args.steps, args.seed)
                    rows.append(row)
                    print(json.dumps(row), flush=True)
                    if args.out:
                        with open(args.out, "a") as f:
                            f.write(json.dumps(row) + "\n")
    print("\n| task | backend | solver | policy | env steps | nan resets | per 1000 env steps |", file=sys.stderr)
    print("|---|---|---|---|---:|---:|---:|", file=sys.stderr)
    for r in rows:
        print(f"| {r['task']} | {r['backend']} | {r['solver']} | {r['policy']} | {r['batch'] * r['steps']:,} | {r['nan_resets']} | {r['per_1000_env_steps']:.3f} |", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
