"""Each arm's final evaluation as a figure: every seed's return (a dot), the mean and its 95 % interval
(Student's t over the seeds), and the seeds at the goal; an SVG written with the standard library alone.

    python results/nav2d-8-qpa-ablation-cpu-2026-12-24/figure.py RUNS_DIR OUT.svg [ARM...]

RUNS_DIR as summarize.py reads it (one folder per arm, one per run inside with eval.csv).
"""

import math
import os
import random
import sys

sys.path.insert(0, os.path.dirname(__file__))
from summarize import arm_dirs, final_rows  # noqa: E402

# two-sided 95 % quantiles of Student's t by degrees of freedom (29 for 30 seeds), then the normal's
T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 9: 2.262, 19: 2.093, 29: 2.045}


def t95(df):
    return T95.get(df, 1.96 if df > 29 else T95[max(k for k in T95 if k <= df)])


def svg(arms, title):
    """`arms`: (name, returns, at the goal) each; one row an arm, returns along x."""
    row_h, left, right, top = 34, 290, 60, 60
    width, height = 1000, top + row_h * len(arms) + 60
    lo = min(min(r) for _, r, _ in arms)
    hi = max(max(r) for _, r, _ in arms)
    lo, hi = math.floor(lo / 50) * 50, math.ceil(hi / 50) * 50
    x = lambda v: left + (v - lo) / (hi - lo) * (width - left - right)  # noqa: E731
    out = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" font-family="sans-serif" font-size="13">',
        f'<rect width="{width}" height="{height}" fill="white"/>',
        f'<text x="{width / 2}" y="24" text-anchor="middle" font-size="17">{title}</text>',
    ]
    for v in range(int(lo), int(hi) + 1, 50):
        out.append(f'<line x1="{x(v):.1f}" y1="{top - 10}" x2="{x(v):.1f}" y2="{height - 45}" stroke="#ddd"/>')
        out.append(f'<text x="{x(v):.1f}" y="{height - 28}" text-anchor="middle">{v}</text>')
    out.append(f'<text x="{(left + width - right) / 2}" y="{height - 8}" text-anchor="middle">final evaluation return '
               "(dots: seeds; bar: mean and its 95 % interval)</text>")
    rng = random.Random(0)
    for i, (name, ret, goal) in enumerate(arms):
        y = top + row_h * i + row_h / 2
        n = len(ret)
        mean = sum(ret) / n
        se = math.sqrt(sum((v - mean) ** 2 for v in ret) / (n - 1) / n) if n > 1 else 0.0
        half = t95(n - 1) * se
        out.append(f'<text x="{left - 10}" y="{y + 4:.1f}" text-anchor="end">{name} ({goal}/{n} at the goal)</text>')
        for v in ret:
            out.append(f'<circle cx="{x(v):.1f}" cy="{y + rng.uniform(-7, 7):.1f}" r="2.6" fill="#4a7ab8" fill-opacity="0.55"/>')
        out.append(f'<line x1="{x(mean - half):.1f}" y1="{y:.1f}" x2="{x(mean + half):.1f}" y2="{y:.1f}" stroke="black" stroke-width="2.5"/>')
        out.append(f'<rect x="{x(mean) - 4:.1f}" y="{y - 8:.1f}" width="8" height="16" fill="#c0392b"/>')
    out.append("</svg>")
    return "\n".join(out) + "\n"


def main(argv):
    root, path, names = argv[0], argv[1], argv[2:]
    arms = []
    for arm, d in arm_dirs([root, *names]):
        rows = list(final_rows(d))
        if rows:
            ret = [float(r["true_episode_reward"]) for r in rows]
            arms.append((arm, ret, sum(float(r["final_distance"]) == 0 for r in rows)))
    with open(path, "w") as f:
        f.write(svg(arms, "nav2d-8: final evaluation of each arm, 30 seeds"))


if __name__ == "__main__":
    main(sys.argv[1:])
