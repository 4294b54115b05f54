"""Does the walker's physics itself diverge at a solver setting, without MJX? C MuJoCo in float64.

Companion of ``bench/divergence.py`` (MJX, float32, on a GPU): the same walker model (dm_control's XML with
the solver's iteration counts overridden as jax_env's ``load_model`` does), the same five action policies
held over each control step's substeps, every environment started from a dm_control-like reset (each
limited joint uniform in its range). ``mujoco.rollout`` steps the batch on all cores. MuJoCo resets an
environment whose accelerations go bad (``mjWARN_BADQACC``: NaN, Inf or huge), which shows in the state as
its time going back to 0; those are counted.

    python bench/divergence_c.py --solvers 2/5 4/8 dm_control --batch 1024 --steps 1000 --out div_c.jsonl
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from divergence import POLICIES, actions  # noqa: E402


def model(solver: str):
    from jax_env.base import Solver, dm_control_asset, load_model

    if solver == "dm_control":
        return load_model(*dm_control_asset("walker"), None)
    try:
        iters, ls = (int(x) for x in solver.split("/"))
    except ValueError:
        raise SystemExit(f"--solvers: {solver!r} is neither dm_control nor ITERATIONS/LS_ITERATIONS (e.g. 2/5)")
    return load_model(*dm_control_asset("walker"), Solver(iterations=iters, ls_iterations=ls))


def measure(solver: str, policy: str, batch: int, steps: int, seed: int, substeps: int = 10, chunk: int = 100) -> dict:
    import mujoco
    from mujoco import rollout

    m = model(solver)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(seed)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.zeros((batch, mujoco.mj_stateSize(m, spec)))
    for b in range(batch):
        mujoco.mj_resetData(m, d)
        for j in np.nonzero(m.jnt_limited)[0]:
            d.qpos[m.jnt_qposadr[j]] = rng.uniform(*m.jnt_range[j])
        mujoco.mj_forward(m, d)
        mujoco.mj_getState(m, d, state[b], spec)
    datas = [mujoco.MjData(m) for _ in range(os.cpu_count() or 1)]
    held = np.zeros((batch, m.nu), np.float32)
    resets, first = 0, []
    start = time.perf_counter()
    for c0 in range(0, steps, chunk):
        n = min(chunk, steps - c0)
        ctrl = np.stack([actions(policy, rng, c0 + t, held, batch, m.nu).copy() for t in range(n)], axis=1)
        out, _ = rollout.rollout(m, datas, state, np.repeat(ctrl.astype(np.float64), substeps, axis=1))
        time_now = out[:, :, 0]
        time_before = np.concatenate([state[:, :1], time_now[:, :-1]], axis=1)
        bad = (time_now < time_before - 1e-9) | ~np.isfinite(out).all(axis=2)
        resets += int(bad.sum())
        for b, k in zip(*np.nonzero(bad)):
            first.append(c0 + int(k) // substeps)
        state = out[:, -1].copy()
    return {
        "task": "walker_walk",
        "backend": "c_mujoco_float64",
        "solver": solver,
        "policy": policy,
        "batch": batch,
        "steps": steps,
        "bad_qacc_resets": resets,
        "per_1000_env_steps": 1000.0 * resets / (batch * steps),
        "first_steps": sorted(first)[:20],
        "wall_s": round(time.perf_counter() - start, 2),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--solvers", nargs="+", default=["2/5", "4/8", "dm_control"], help="ITERATIONS/LS_ITERATIONS or dm_control")
    p.add_argument("--policies", nargs="+", default=list(POLICIES), choices=POLICIES)
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--steps", type=int, default=1000, help="control steps per environment (10 physics steps each)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="JSON lines, one row per measurement (the file is replaced)")
    args = p.parse_args(argv)
    for s in args.solvers:
        model(s)  # a bad --solvers value fails before anything runs
    if args.out:
        open(args.out, "w").close()
    for solver in args.solvers:
        for policy in args.policies:
            row = measure(solver, policy, args.batch, args.steps, args.seed)
            print(json.dumps(row), flush=True)
            if args.out:
                with open(args.out, "a") as f:
                    f.write(json.dumps(row) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
