"""Per arm and session: mean over seeds of reward_diag.csv's accuracies, and the final-evaluation outcome.

Usage: python3 summarize.py RUNS_DIR [RUNS_DIR ...]   (plain python 3, no packages)
A run is at the goal when the last row of its eval.csv has final_distance < 1.
"""
import csv, sys, os, statistics as st
from collections import defaultdict

def rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))

arms = defaultdict(list)
for root in sys.argv[1:]:
    for d in sorted(os.listdir(root)):
        p = os.path.join(root, d)
        if not os.path.exists(os.path.join(p, "reward_diag.csv")):
            continue
        parts = d.split("__")
        arm = parts[1] + ("/" + parts[4].split("-", 1)[1] if len(parts) > 4 else "")
        arms[(os.path.basename(root.rstrip("/")), arm)].append(p)

def mean(v):
    v = [x for x in v if x == x]
    return st.mean(v) if v else float("nan")

for (root, arm), dirs in sorted(arms.items()):
    diag = [rows(os.path.join(p, "reward_diag.csv")) for p in dirs]
    ev = [rows(os.path.join(p, "eval.csv"))[-1] for p in dirs]
    sess = [rows(os.path.join(p, "sessions.csv")) for p in dirs]
    goal = [float(e["final_distance"]) < 1 for e in ev]
    ret = [float(e["true_episode_reward"]) for e in ev]
    print(f"\n{root} {arm}: {len(dirs)} seeds, at goal {sum(goal)}/{len(dirs)}, final return {mean(ret):.1f}")
    print("session  recent_acc  replay_acc  | recent_acc goal/miss  replay_acc goal/miss | reward iters | query gap")
    for s in range(len(diag[0])):
        g = lambda k, sel=None: [float(d[s][k]) if d[s][k] else float("nan") for d, ok in zip(diag, goal) if sel is None or ok == sel]
        it = [float(x[s]["reward_iterations"]) for x in sess]
        gap = [float(d[s]["query_return_gap"]) for d in diag if d[s].get("query_return_gap")]
        print(f"{s+1:>7}  {mean(g('recent_accuracy')):10.3f}  {mean(g('replay_accuracy')):10.3f}  | "
              f"{mean(g('recent_accuracy', True)):.3f}/{mean(g('recent_accuracy', False)):.3f}          "
              f"{mean(g('replay_accuracy', True)):.3f}/{mean(g('replay_accuracy', False)):.3f}       | {mean(it):12.1f} | {mean(gap):.2f}")
