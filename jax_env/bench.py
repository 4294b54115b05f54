"""Environment throughput: our batched control step (jitted, with the copy of every output to host numpy,
as the Rust trainer receives it) beside raw ``mjx.step`` on the same batch, compile times, dm_control's
own CPU stepping (one environment, one thread), and the ``cpu`` backend's batch on ``--cpu-threads`` cores
(``env.threads``; 0 = one per core on 8 or more) at the same batch sizes up to ``--cpu-max-batch``: where MJX overtakes it is
the crossover ``env.mjx_min_batch`` stands for. ``--backends`` picks ``mjx`` and/or ``warp`` (MuJoCo Warp
through MJX, whose raw step is then ``mjx.step`` on the Warp model).

    python -m jax_env.bench --tasks walker_walk cheetah_run --batches 15 64 256 1024 8192 --out results.json
    python -m jax_env.bench --tasks walker_walk --backends mjx warp
    python -m jax_env.bench --skip-mjx --batches 15 64 256    # the cpu rows alone (no JAX compile)

Prints a markdown table. Timings are wall-clock over ``--steps`` calls after two warm-up calls (the second
call of a jitted MJX step used to recompile: mujoco#2306).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def _time(fn, steps):
    fn()
    fn()
    t0 = time.perf_counter()
    for _ in range(steps):
        fn()
    return (time.perf_counter() - t0) / steps


def bench_task(name, batches, steps, solver, backend="mjx", compile_only=False):
    """Our control step and raw ``mjx.step`` per batch size; ``compile_only`` builds and compiles both
    (filling JAX's persistent compilation cache, jax_env/compile_cache.py) and records only the compile
    times, so that several processes can compile side by side before one measures alone."""
    import jax
    from mujoco import mjx

    from jax_env.batch import BatchEnv

    rows = []
    for b in batches:
        t0 = time.perf_counter()
        env = BatchEnv(name, list(range(b)), backend=backend, solver=solver)
        task = env._impl.task
        rng = np.random.default_rng(0)
        actions = rng.uniform(-1, 1, size=(b, task.act_dim)).astype(np.float32)
        env.reset()
        env.step(actions)
        compile_s = time.perf_counter() - t0
        ours = None if compile_only else _time(lambda: env.step(actions), steps)

        # raw mjx.step: one physics step on the same batch (the backend's model), outputs left on the device
        data = env._impl.state.data
        raw_step = jax.jit(jax.vmap(lambda d: mjx.step(task.mx, d)))
        t0 = time.perf_counter()
        jax.block_until_ready(raw_step(data))
        raw_compile = time.perf_counter() - t0
        if compile_only:
            rows.append(dict(task=name, backend=backend, batch=b, solver=solver, compile_s=compile_s, raw_compile_s=raw_compile))
            print(json.dumps(rows[-1]), flush=True)
            continue

        def raw():
            jax.block_until_ready(raw_step(data))

        raw_s = _time(raw, steps)
        control = b / ours
        physics_raw = b / raw_s
        rows.append(
            dict(
                task=name,
                backend=backend,
                batch=b,
                solver=solver,
                n_substeps=task.n_substeps,
                matmul_precision=str(jax.config.jax_default_matmul_precision),
                control_steps_per_s=control,
                physics_steps_per_s_ours=control * task.n_substeps,
                raw_mjx_physics_steps_per_s=physics_raw,
                ours_over_raw=control * task.n_substeps / physics_raw,
                compile_s=compile_s,
                raw_compile_s=raw_compile,
            )
        )
        print(json.dumps(rows[-1]), flush=True)
    return rows


def bench_cpu(name, b, threads, steps, min_s=2.0):
    """The ``cpu`` backend's ``BatchEnv.step`` on ``b`` environments over ``threads`` cores: control
    steps/s over at least ``steps`` calls and ``min_s`` seconds, after two warm-up calls."""
    from jax_env.batch import BatchEnv

    t0 = time.perf_counter()
    env = BatchEnv(name, list(range(b)), backend="cpu", threads=threads)
    env.reset()
    start_s = time.perf_counter() - t0
    actions = np.random.default_rng(0).uniform(-1, 1, size=(4, b, env.act_dim)).astype(np.float32)
    env.step(actions[0])
    env.step(actions[1])
    n, t0 = 0, time.perf_counter()
    while n < steps or time.perf_counter() - t0 < min_s:
        env.step(actions[n % 4])
        n += 1
    rate = b * n / (time.perf_counter() - t0)
    workers = env._impl.workers
    if env._impl.pool is not None:
        env._impl.pool.close()
    return dict(task=name, batch=b, threads=workers, cpu_control_steps_per_s=rate, start_s=start_s)


def bench_dm_control(name, steps):
    from dm_control import suite

    from jax_env.registry import DM_CONTROL_NAMES

    domain, task = DM_CONTROL_NAMES[name]
    env = suite.load(domain, task, task_kwargs={"random": 0})
    env.reset()
    a = np.zeros(env.action_spec().shape)
    t0 = time.perf_counter()
    for i in range(steps):
        ts = env.step(a)
        if ts.last():
            env.reset()
    return steps / (time.perf_counter() - t0)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", nargs="+", default=["walker_walk", "cheetah_run"])
    ap.add_argument("--batches", nargs="+", type=int, default=[64, 1024, 8192])
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--solver", default="fast")
    ap.add_argument("--backends", nargs="+", default=["mjx"], choices=["mjx", "warp"])
    ap.add_argument("--dm-steps", type=int, default=2000)
    ap.add_argument("--cpu-threads", nargs="+", type=int, default=[1, 0], help="env.threads of the cpu rows (0 = one per core on a machine with 8 or more, 1 = the serial loop)")
    ap.add_argument("--cpu-max-batch", type=int, default=1024, help="largest batch the cpu rows run")
    ap.add_argument(
        "--cpu-serial-max-batch",
        type=int,
        default=None,
        help="largest batch of the serial (env.threads = 1) cpu rows (building 1024 dm_control environments in one process takes ~90 s)",
    )
    ap.add_argument(
        "--compile-only",
        action="store_true",
        help="build and compile each task and batch (ours and raw mjx.step), print the compile times, measure nothing",
    )
    ap.add_argument("--skip-mjx", action="store_true", help="only the dm_control and cpu rows")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.compile_only and args.skip_mjx:
        ap.error("--compile-only compiles the MJX programs, which --skip-mjx leaves out: nothing to do")
    rows, dm, cpu = [], {}, []
    for name in args.tasks:
        if not args.skip_mjx:
            for backend in args.backends:
                rows += bench_task(name, args.batches, args.steps, args.solver, backend, args.compile_only)
        if args.compile_only:
            continue
        dm[name] = bench_dm_control(name, args.dm_steps)
        print(json.dumps(dict(task=name, dm_control_cpu_control_steps_per_s=dm[name])), flush=True)
        for b in (b for b in args.batches if b <= args.cpu_max_batch):
            for threads in args.cpu_threads:
                if threads == 1 and args.cpu_serial_max_batch is not None and b > args.cpu_serial_max_batch:
                    continue
                cpu.append(bench_cpu(name, b, threads, args.steps))
                print(json.dumps(cpu[-1]), flush=True)
    if args.compile_only:
        _save(args.out, dict(rows=rows))
        return
    print(f"\n{len(os.sched_getaffinity(0))} CPU cores\n")
    print("| task | B | cpu backend threads | cpu control steps/s | x one dm_control env | start s | mjx control steps/s (same B) |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    mjx = {(r["task"], r["batch"]): r["control_steps_per_s"] for r in rows}
    for c in cpu:
        m = mjx.get((c["task"], c["batch"]))
        print(
            f"| {c['task']} | {c['batch']} | {c['threads']} | {c['cpu_control_steps_per_s']:,.0f} | "
            f"{c['cpu_control_steps_per_s'] / dm[c['task']]:.2f} | {c['start_s']:.1f} | {'—' if m is None else f'{m:,.0f}'} |"
        )
    if args.skip_mjx:
        _save(args.out, dict(device="cpu", rows=rows, dm_control=dm, cpu=cpu))
        return
    import jax

    device = str(jax.devices()[0])
    if "warp" in args.backends:
        from jax_env.warp_impl import require_warp

        require_warp()
        import warp

        # MJX runs Warp on the CUDA device JAX has, else on the CPU (mujoco.mjx._src.io._resolve_device)
        device += f"; warp {warp.config.version} kernels on {'cuda' if jax.default_backend() == 'gpu' else 'cpu'}"
    print(f"\ndevice: {device}\n")
    print("| task | backend | B | control steps/s (ours, to host) | physics steps/s (ours) | raw mjx.step physics steps/s | ours/raw | compile s (ours / raw) | dm_control CPU control steps/s |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['task']} | {r['backend']} | {r['batch']} | {r['control_steps_per_s']:,.0f} | {r['physics_steps_per_s_ours']:,.0f} | "
            f"{r['raw_mjx_physics_steps_per_s']:,.0f} | {r['ours_over_raw']:.2f} | {r['compile_s']:.1f} / {r['raw_compile_s']:.1f} | "
            f"{dm[r['task']]:,.0f} |"
        )
    _save(args.out, dict(device=device, rows=rows, dm_control=dm, cpu=cpu))


def _save(path, results):
    if path:
        with open(path, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
