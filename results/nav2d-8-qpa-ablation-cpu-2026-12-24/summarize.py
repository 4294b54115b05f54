"""Final evaluation of each arm: mean ± standard error over seeds, and seeds at the goal.

    python results/nav2d-8-qpa-ablation-cpu-2026-12-24/summarize.py RUNS_DIR [ARM...]

RUNS_DIR holds one folder per arm (run.sh's OUT_DIR), each with one folder per run holding eval.csv.
"""

import csv
import math
import os
import sys


def final_rows(arm_dir):
    for run in sorted(os.listdir(arm_dir)):
        path = os.path.join(arm_dir, run, "eval.csv")
        if os.path.isfile(path):
            with open(path) as f:
                rows = list(csv.DictReader(f))
            if rows:
                yield rows[-1]


def arm_dirs(argv):
    """(arm, its folder) for each arm named after RUNS_DIR in `argv` (every folder of RUNS_DIR if none)."""
    root, arms = argv[0], argv[1:] or sorted(os.listdir(argv[0]))
    for arm in arms:
        d = os.path.join(root, arm)
        if os.path.isdir(d):
            yield arm, d


def main(argv):
    print("| arm | runs | final return, mean ± SE | std | at the goal (distance 0) | within 1 | final step |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for arm, d in arm_dirs(argv):
        rows = list(final_rows(d))
        if not rows:
            continue
        ret = [float(r["true_episode_reward"]) for r in rows]
        dist = [float(r["final_distance"]) for r in rows]
        n = len(ret)
        mean = sum(ret) / n
        std = math.sqrt(sum((x - mean) ** 2 for x in ret) / (n - 1)) if n > 1 else float("nan")
        steps = sorted({r["step"] for r in rows})
        print(f"| {arm} | {n} | {mean:.2f} ± {std / math.sqrt(n):.2f} | {std:.2f} | {sum(x == 0 for x in dist)} "
              f"| {sum(x < 1 for x in dist)} | {','.join(steps)} |")


if __name__ == "__main__":
    main(sys.argv[1:])
