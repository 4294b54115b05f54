"""How well each run's reward model orders fresh pairs, by whether the run reached the goal.

    python results/nav2d-8-qpa-ablation-cpu-2026-12-24/diag.py RUNS_DIR [ARM...]

For the arms made with `reward.diagnostic_pairs` (reward_diag.csv in each run): after each feedback session
r̂ orders 200 fresh pairs of the run's recent (policy-aligned) segments and 200 of its replay buffer, and the
file keeps the fraction it orders as their true returns do. The table averages them over the runs that end
at the goal (final distance 0) and over the rest, at the first and the last session.
"""

import csv
import os
import sys

from summarize import arm_dirs


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def mean(xs):
    return sum(xs) / len(xs) if xs else float("nan")


def main(argv):
    print("| arm | runs at the goal / not | session | recent pairs ordered right: goal / not | replay pairs: goal / not |")
    print("|---|---|---|---:|---:|")
    for arm, d in arm_dirs(argv):
        groups = {True: [], False: []}
        for run in sorted(os.listdir(d)):
            diag, ev = os.path.join(d, run, "reward_diag.csv"), os.path.join(d, run, "eval.csv")
            if not (os.path.isfile(diag) and os.path.isfile(ev)):
                continue
            final = rows(ev)[-1]
            groups[float(final["final_distance"]) == 0.0].append(rows(diag))
        if not groups[True] and not groups[False]:
            continue
        for label, pick in (("first", 0), ("last", -1)):
            cell = lambda key, g: mean([float(r[pick][key]) for r in groups[g] if r])
            print(
                f"| {arm} | {len(groups[True])} / {len(groups[False])} | {label} | "
                f"{cell('recent_accuracy', True):.3f} / {cell('recent_accuracy', False):.3f} | "
                f"{cell('replay_accuracy', True):.3f} / {cell('replay_accuracy', False):.3f} |"
            )


if __name__ == "__main__":
    main(sys.argv[1:])
