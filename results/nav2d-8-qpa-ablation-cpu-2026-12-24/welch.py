"""Welch's t-test of two arms' final evaluation returns (runs that reached the last step).

    python results/nav2d-8-qpa-ablation-cpu-2026-12-24/welch.py RUNS_DIR ARM_A ARM_B

Prints the difference of the means (A − B), its standard error, t, the Welch–Satterthwaite degrees of freedom
and the two-sided p-value (Student's t with scipy where it is installed, else the normal approximation).
"""

import math
import os
import sys

from summarize import final_rows


def finals(arm_dir, last_step=6500):
    return [float(r["true_episode_reward"]) for r in final_rows(arm_dir) if int(r["step"]) >= last_step]


def welch(a, b):
    ma, mb = sum(a) / len(a), sum(b) / len(b)
    va = sum((x - ma) ** 2 for x in a) / (len(a) - 1)
    vb = sum((x - mb) ** 2 for x in b) / (len(b) - 1)
    sa, sb = va / len(a), vb / len(b)
    se = math.sqrt(sa + sb)
    t = (ma - mb) / se
    df = (sa + sb) ** 2 / (sa**2 / (len(a) - 1) + sb**2 / (len(b) - 1))
    try:
        from scipy import stats

        p = 2 * stats.t.sf(abs(t), df)
    except ImportError:
        p = math.erfc(abs(t) / math.sqrt(2))
    return ma - mb, se, t, df, p


def main(argv):
    root, a, b = argv
    xa, xb = finals(os.path.join(root, a)), finals(os.path.join(root, b))
    d, se, t, df, p = welch(xa, xb)
    print(f"{a} ({len(xa)} runs) − {b} ({len(xb)} runs): {d:.2f} ± {se:.2f}, t = {t:.2f}, df = {df:.1f}, p = {p:.3f}")


if __name__ == "__main__":
    main(sys.argv[1:])
