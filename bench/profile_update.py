"""Every GPU kernel of a SAC update, cuBLAS's and graph-replayed ones included, from CUPTI (PyTorch's profiler).

`qpa bench --kernels` sees cubecl's launches only: a cuBLAS GEMM and everything a CUDA graph replays are
invisible to it. CUPTI records every kernel the process runs on the device, whichever library launched it
and whether or not a graph did. This runs `qpa bench`'s SAC row in-process twice under the profiler, with
`--iters A` and `--iters B`, after one unprofiled warm-up call (compilation, tuning), and divides the
difference of the two traces by `B - A`: what one update launches and how long each kernel runs on the
device, with the learner's set-up, the graph's recording and the bench's other rows cancelled out.

    python bench/profile_update.py --runs 15 --precision tf32 --out update_kernels.md [--iters 5,25]

With `--iteration CONFIG` the same for a whole training step instead: two `qpa bench --iteration` trainings
of A and B steady steps (`--steps A,B`), the difference per step, beside the step's wall-clock. With
`--reward` the same for one reward-model minibatch (`qpa bench --no-sac`'s row, 128 pairs of 50 steps,
20 snippet rounds, f32): its two trainings of A and B minibatches each give 2 (B - A) minibatches apart.
"""

import argparse
import collections
import json
import os
import sys
import tempfile
import time

KERNEL_CATS = ("kernel", "gpu_memcpy", "gpu_memset")


def bench_args(runs: int, precision: str, iters: int) -> list[str]:
    return [
        "qpa", "bench", "--device", "cuda", "--runs", str(runs), "--iters", str(iters), "--precision", precision,
        "--no-reward", "--matmul", "256", "--row-cap-s", "600",
    ]


def reward_args(runs: int, iters: int) -> list[str]:
    """`qpa bench`'s reward-model rows alone at R = `runs`: `iters` minibatches twice (warm-up, then timed),
    and a relabel of 1,000 transitions a run (the same in both profiled calls)."""
    return [
        "qpa", "bench", "--device", "cuda", "--runs", str(runs), "--iters", str(iters), "--precision", "f32",
        "--no-sac", "--relabel", "1000", "--matmul", "256",
    ]


def iteration_args(precision: str, steps: int, config: str, sets: list[str], out: str) -> list[str]:
    """`qpa bench --iteration` timing `steps` steady steps of `config`'s first group (its SAC rows after it
    at R = 1, one call each: the same in both profiled calls)."""
    args = [
        "qpa", "bench", "--device", "cuda", "--runs", "1", "--iters", "1", "--precision", precision, "--no-reward",
        "--matmul", "256", "--row-cap-s", "1", "--iteration", config, "--iteration-steps", str(steps), "--out", out,
    ]
    for kv in sets:
        args += ["--iteration-set", kv]
    return args


def iteration_step_ms(md: str) -> float:
    """The iteration row's "per step ms (all runs)" from `qpa bench --out`'s table."""
    with open(md) as f:
        lines = [line for line in f if line.startswith("| ")]
    header = [c.strip() for c in lines[0].strip("|\n").split("|")]
    col = next(i for i, c in enumerate(header) if c.startswith("per step ms"))
    # (the iteration's table comes first: its header, then its row; the separator starts "|-")
    return float(lines[1].strip("|\n").split("|")[col].strip())


def traced(run, what: list[str], timeline: tuple[str, str] | None = None, window_ms: float = 0.0) -> tuple[dict, float]:
    """Per-kernel (launches, device µs) of one `qpa bench` call, and its wall-clock seconds; with `timeline`
    (a device CSV to write, the host step trace the call wrote), the device's work and CUDA API calls of the
    last `window_ms` of the training's steps too (`write_timeline`)."""
    from torch.profiler import ProfilerActivity, profile

    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        with profile(activities=[ProfilerActivity.CUDA]) as prof:
            rc = run(what)
        wall = time.perf_counter() - t0
        if rc:
            sys.exit(f"profile_update: `{' '.join(what)}` exited {rc}")
        path = os.path.join(d, "trace.json")
        prof.export_chrome_trace(path)
        with open(path) as f:
            trace = json.load(f)
    events = trace["traceEvents"]
    if timeline:
        write_timeline(timeline[0], events, float(trace.get("baseTimeNanoseconds", 0)), window_ms, last_step_end(timeline[1]))
    per = collections.defaultdict(lambda: [0, 0.0])
    for e in events:
        if e.get("ph") == "X" and e.get("cat") in KERNEL_CATS:
            k = per[e["name"]]
            k[0] += 1
            k[1] += float(e.get("dur", 0.0))
    return dict(per), wall


API_CATS = ("cuda_runtime", "cuda_driver")


def last_step_end(host_csv: str) -> float:
    """The Unix-epoch nanoseconds at which the host step trace's last `store` (a step's last part) ended."""
    import csv

    with open(host_csv) as f:
        return max(float(r["end_ns"]) for r in csv.DictReader(f) if r["part"] == "store")


def write_timeline(path: str, events: list, base_ns: float, window_ms: float, end_ns: float) -> None:
    """Every kernel, copy and fill on the device in the `window_ms` before `end_ns` (the training's last
    step: the bench's later rows run after it), and the CUDA runtime and driver calls the host made in that
    time (where the profiler records them), one CSV row each: category, name, start and end in Unix-epoch
    nanoseconds (the trace's `ts` over its base), stream or thread. Laid beside the host's step trace
    (QPA_STEP_TRACE) it shows what the device waits for."""
    import csv

    at = lambda e: base_ns + float(e["ts"]) * 1e3  # noqa: E731
    start = end_ns - window_ms * 1e6
    rows = [e for e in events if e.get("ph") == "X" and e.get("cat") in KERNEL_CATS + API_CATS and start <= at(e) <= end_ns]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["cat", "name", "start_ns", "end_ns", "where"])
        for e in sorted(rows, key=at):
            t = at(e)
            where = e.get("args", {}).get("stream", e.get("tid", ""))
            w.writerow([e["cat"], e["name"][:80], f"{t:.0f}", f"{t + float(e.get('dur', 0.0)) * 1e3:.0f}", where])


def short(name: str, width: int = 90) -> str:
    name = name.replace("|", "\\|")
    return name if len(name) <= width else name[: width - 1] + "…"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=15)
    p.add_argument("--precision", default="tf32")
    p.add_argument("--iters", default="5,25", help="the two --iters of the profiled calls, A,B (B > A)")
    p.add_argument("--listed", type=int, default=30, help="kernels listed by name")
    p.add_argument("--out", required=True)
    p.add_argument("--csv", help="also every kernel's row here (kernel, launches, device ms per update)")
    p.add_argument(
        "--iteration",
        metavar="CONFIG",
        help="instead of the SAC rows: the training iteration of CONFIG's first group (qpa bench --iteration), "
        "two profiled trainings of A and B steady steps (--steps), the device's work per step from their difference",
    )
    p.add_argument("--steps", default="100,300", help="with --iteration: the two --iteration-steps, A,B (B > A)")
    p.add_argument("--iteration-set", action="append", default=[], help="with --iteration: qpa bench's --iteration-set")
    p.add_argument(
        "--timeline",
        metavar="PREFIX",
        help="with --iteration: the longer training's last --timeline-ms of device work and CUDA calls in PREFIX.device.csv "
        "and its host step trace (QPA_STEP_TRACE) in PREFIX.host.csv, to lay side by side",
    )
    p.add_argument("--timeline-ms", type=float, default=200.0)
    p.add_argument("--reward", action="store_true", help="instead of the SAC rows: one reward-model minibatch (f32) at --runs")
    a = p.parse_args()
    import torch  # noqa: F401  (CUPTI through PyTorch's profiler; torch's own CUDA context stays idle)

    from qpa._qpa import main as qpa_main

    if a.iteration:
        return iteration(a, qpa_main)
    lo, hi = (int(x) for x in a.iters.split(","))
    if hi <= lo:
        sys.exit(f"profile_update: --iters {a.iters}: B must exceed A")
    if a.reward:
        return reward(a, qpa_main, lo, hi)

    t0 = time.perf_counter()
    rc = qpa_main(bench_args(a.runs, a.precision, 2))
    warm = time.perf_counter() - t0
    if rc:
        sys.exit(f"profile_update: the warm-up call exited {rc}")
    small, wall_lo = traced(qpa_main, bench_args(a.runs, a.precision, lo))
    large, wall_hi = traced(qpa_main, bench_args(a.runs, a.precision, hi))
    n = hi - lo
    rows, total, launches = per_unit(small, large, n)
    graph = os.environ.get("QPA_CUDA_GRAPH", "1") != "0"
    fused = {"0": "as burn ops", "kernel": "one kernel after the product"}.get(os.environ.get("QPA_FUSED_RELU", "lt"), "in the product's epilogue")
    lines = [
        f"# Kernels of one SAC update, R = {a.runs}, {a.precision} operands, paper sizes "
        f"({'CUDA graph' if graph else 'eager'}, bias and ReLU {fused}), from CUPTI\n",
        f"Warm-up call {warm:.1f} s; profiled calls of {lo} and {hi} updates took {wall_lo:.1f} s and {wall_hi:.1f} s "
        f"(the profiler's own cost included). Per update, from their difference: **{launches:.1f} launches, "
        f"{total / 1e3:.3f} ms of device time** (kernels, copies and fills; their sum, not their union).\n",
        "| kernel | launches per update | device ms per update | share |",
        "|---|---:|---:|---:|",
    ]
    write(a, lines, rows, total, "update")


def per_unit(small: dict, large: dict, n: int) -> tuple[list, float, float]:
    """Each kernel's (name, launches, device µs) per unit of work from two traces `n` units apart, most time
    first, with their total device µs and launches."""
    rows = []
    for name in set(small) | set(large):
        c = large.get(name, [0, 0.0])[0] - small.get(name, [0, 0.0])[0]
        t = large.get(name, [0, 0.0])[1] - small.get(name, [0, 0.0])[1]
        if c or abs(t) > 1.0:
            rows.append((name, c / n, t / n))
    rows.sort(key=lambda r: -r[2])
    return rows, sum(r[2] for r in rows), sum(r[1] for r in rows)


def write(a, lines: list[str], rows: list, total: float, unit: str) -> None:
    """The table of `rows` after `lines` into --out (and --csv), and printed."""
    for name, c, t in rows[: a.listed]:
        lines.append(f"| `{short(name)}` | {c:.1f} | {t / 1e3:.3f} | {100 * t / max(total, 1e-9):.1f} % |")
    rest = rows[a.listed :]
    if rest:
        lines.append(
            f"| {len(rest)} other kernels | {sum(r[1] for r in rest):.1f} | {sum(r[2] for r in rest) / 1e3:.3f} | "
            f"{100 * sum(r[2] for r in rest) / max(total, 1e-9):.1f} % |"
        )
    if a.csv:
        import csv

        with open(a.csv, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["kernel", f"launches_per_{unit}", f"device_ms_per_{unit}"])
            w.writerows((name, f"{c:.2f}", f"{t / 1e3:.5f}") for name, c, t in rows)
    text = "\n".join(lines) + "\n"
    with open(a.out, "w") as f:
        f.write(text)
    print(text)


def reward(a, qpa_main, lo: int, hi: int) -> None:
    """--reward: the kernels of one reward-model minibatch at R = --runs."""
    if qpa_main(reward_args(a.runs, 2)):
        sys.exit("profile_update: the warm-up call failed")
    small, wall_lo = traced(qpa_main, reward_args(a.runs, lo))
    large, wall_hi = traced(qpa_main, reward_args(a.runs, hi))
    rows, total, launches = per_unit(small, large, 2 * (hi - lo))
    lines = [
        f"# Kernels of one reward-model minibatch, R = {a.runs} (128 pairs x 50 steps, 20 snippet rounds, 3x256, f32), from CUPTI\n",
        f"Profiled calls of 2 x {lo} and 2 x {hi} minibatches took {wall_lo:.1f} s and {wall_hi:.1f} s (the profiler's cost "
        f"included). Per minibatch, from their difference: **{launches:.1f} launches, {total / 1e3:.3f} ms of device time**.\n",
        "| kernel | launches per minibatch | device ms per minibatch | share |",
        "|---|---:|---:|---:|",
    ]
    write(a, lines, rows, total, "minibatch")


def iteration(a, qpa_main) -> None:
    """--iteration: the device's work in one steady training step (all runs), and what of the step's
    wall-clock it fills."""
    lo, hi = (int(x) for x in a.steps.split(","))
    if hi <= lo:
        sys.exit(f"profile_update: --steps {a.steps}: B must exceed A")
    with tempfile.TemporaryDirectory() as d:
        md = [os.path.join(d, f"iteration_{s}.md") for s in (lo, hi)]
        small, wall_lo = traced(qpa_main, iteration_args(a.precision, lo, a.iteration, a.iteration_set, md[0]))
        if a.timeline:
            os.environ["QPA_STEP_TRACE"] = a.timeline + ".host.csv"
        timeline = (a.timeline + ".device.csv", a.timeline + ".host.csv") if a.timeline else None
        large, wall_hi = traced(qpa_main, iteration_args(a.precision, hi, a.iteration, a.iteration_set, md[1]), timeline, a.timeline_ms)
        os.environ.pop("QPA_STEP_TRACE", None)
        step_ms = [iteration_step_ms(m) for m in md]
    rows, total, launches = per_unit(small, large, hi - lo)
    lines = [
        f"# Kernels of one steady training step of {a.iteration} (all runs), {a.precision} operands, from CUPTI\n",
        f"Two profiled trainings of {lo} and {hi} steady steps after the same warm-up took {wall_lo:.1f} s and "
        f"{wall_hi:.1f} s; their steps took {step_ms[0]:.2f} and {step_ms[1]:.2f} ms each (the profiler's cost "
        f"included). Per step, from their difference: **{launches:.1f} launches, {total / 1e3:.3f} ms of device "
        f"time**, {100 * total / 1e3 / max(step_ms[1], 1e-9):.0f} % of the longer training's step (the rest: the "
        "device waiting for the host).\n",
        "| kernel | launches per step | device ms per step | share |",
        "|---|---:|---:|---:|",
    ]
    write(a, lines, rows, total, "step")


if __name__ == "__main__":
    main()
