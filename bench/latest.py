"""latest.csv: the newest figure of each GPU bench row per card, both sides of each ratio from one call.

    python bench/latest.py --out OUT/latest.csv --commit abc1234 OUT        # on the GPU box, after a call
    python bench/latest.py --into bench/results/latest.csv OUT/latest.csv   # here: merge a call's rows in

A call's folder holds `gpu.txt` (nvidia-smi's card name), `torch.json` (bench/torch_sac.py),
`torch_reward.json` (bench/torch_reward.py, optional) and `bench_<device>.md` (`qpa bench --out`; a matmul way
other than the default, `QPA_MATMUL=cublas`, in `bench_<device>_<way>.md`, whose rows' device is `<device>_<way>`).
Rows:

- `sac_update`: run-updates/s of the paper-size SAC update (obs 24, act 6, 1024x2, batch 1024) at each R and
  operand precision, against PyTorch's batched TF32 update at the same R (`torch_tf32_batched`), each side
  reading every update's loss back before the next;
- `sac_update_pipelined`: the same with the updates queued back to back and one read-back at the end
  (`qpa bench --pipelined`, `bench/torch_sac.py --pipelined`), against `torch_tf32_batched_pipelined`;
- `reward_minibatch`: run-minibatches/s, against PyTorch's batched fp32 minibatch (`torch_fp32_batched_per_step`);
- `relabel`: M transitions/s of the whole-buffer relabel, against PyTorch's batched fp32 relabel.

Merging keeps, for each (row, runs, device, precision, card), the row of the newer call: a call's rows
replace the older ones they measure again, and the rest stay.
"""

import argparse
import csv
import json
import os
import re
import sys

COLUMNS = ["row", "runs", "device", "precision", "card", "ours", "unit", "baseline_name", "baseline", "ratio", "commit"]
KEY = ("row", "runs", "device", "precision", "card")

SAC = re.compile(r"^\| SAC update \(obs \d+, act \d+, 1024x2, batch 1024\) \| (\w+) \| (\d+) \| [^|]+\| ([\d.]+) \| (\d+) \|")
SAC_PIPELINED = re.compile(r"^\| SAC update pipelined \(obs \d+, act \d+, 1024x2, batch 1024\) \| (\w+) \| (\d+) \| [^|]+\| ([\d.]+) \| (\d+) \|")
REWARD = re.compile(r"^\| reward minibatch [^|]*\| (\d+) \| [^|]+\| ([\d.]+) \| (\d+) run-minibatches \|")
RELABEL = re.compile(r"^\| relabel \d+ transitions per run \| (\d+) \| [^|]+\| ([\d.]+) \| ([\d.]+) M transitions \|")


def card_name(folder):
    """`H100` / `H200` from nvidia-smi's `NVIDIA H100 80GB HBM3`."""
    try:
        lines = open(os.path.join(folder, "gpu.txt")).read().splitlines()
    except OSError:
        return "unknown"
    name = lines[1].split(",")[0] if len(lines) > 1 else lines[0]
    m = re.search(r"\b([A-Z]+\d+\w*)\b", name.replace("NVIDIA", ""))
    return m.group(1) if m else name.strip()


def load_json(path):
    """The rows of a baseline's JSON file, else of the JSON lines it printed to its `.log` (a run cut by its
    time limit prints its rows as it goes but never writes the file)."""
    try:
        return json.load(open(path))["rows"]
    except (OSError, ValueError, KeyError):
        pass
    rows = []
    try:
        for line in open(os.path.splitext(path)[0] + ".log"):
            if line.startswith("{"):
                try:
                    rows.append(json.loads(line))
                except ValueError:
                    pass
    except OSError:
        pass
    return rows


def call_rows(folder, commit):
    card = card_name(folder)
    trows = load_json(os.path.join(folder, "torch.json"))
    torch = {r["runs"]: r["run_updates_per_s"] for r in trows if r.get("kind") == "batched" and r.get("tf32") and not r.get("bf16")}
    tpipe = {r["runs"]: r["run_updates_per_s"] for r in trows
             if r.get("kind") == "batched_pipelined" and r.get("tf32") and not r.get("bf16")}
    treward = load_json(os.path.join(folder, "torch_reward.json"))
    tmini = {r["runs"]: r["run_minibatches_per_s"] for r in treward if r["workload"] == "reward_minibatch" and r["kind"] == "batched_per_step"}
    trelabel = {r["runs"]: r["m_transitions_per_s"] for r in treward if r["workload"] == "relabel"}
    rows = []

    def add(row, runs, device, precision, ours, unit, baseline_name, baseline):
        ratio = f"{ours / baseline:.2f}" if baseline else ""
        rows.append(dict(row=row, runs=runs, device=device, precision=precision, card=card, ours=f"{ours:.6g}", unit=unit,
                         baseline_name=baseline_name if baseline else "", baseline=f"{baseline:.6g}" if baseline else "",
                         ratio=ratio, commit=commit))

    for name in sorted(os.listdir(folder)):
        m = re.fullmatch(r"bench_(\w+)\.md", name)
        if not m:
            continue
        device = m.group(1)
        for line in open(os.path.join(folder, name)):
            if s := SAC.match(line):
                prec, runs, per_s = s.group(1), int(s.group(2)), float(s.group(4))
                add("sac_update", runs, device, prec, per_s, "run-updates/s", "torch_tf32_batched", torch.get(runs))
            elif s := SAC_PIPELINED.match(line):
                prec, runs, per_s = s.group(1), int(s.group(2)), float(s.group(4))
                add("sac_update_pipelined", runs, device, prec, per_s, "run-updates/s", "torch_tf32_batched_pipelined", tpipe.get(runs))
            elif s := REWARD.match(line):
                runs, per_s = int(s.group(1)), float(s.group(3))
                add("reward_minibatch", runs, device, "f32", per_s, "run-minibatches/s", "torch_fp32_batched_per_step", tmini.get(runs))
            elif s := RELABEL.match(line):
                runs, per_s = int(s.group(1)), float(s.group(3))
                add("relabel", runs, device, "f32", per_s, "M transitions/s", "torch_fp32_batched", trelabel.get(runs))
    for runs, per_s in sorted(torch.items()):
        add("sac_update", runs, "torch", "tf32", per_s, "run-updates/s", "", None)
    for runs, per_s in sorted(tpipe.items()):
        add("sac_update_pipelined", runs, "torch", "tf32", per_s, "run-updates/s", "", None)
    return rows


def read(path):
    try:
        return list(csv.DictReader(open(path)))
    except OSError:
        return []


def write(path, rows):
    rows = sorted(rows, key=lambda r: (r["row"], r["card"], r["device"], r["precision"], int(r["runs"])))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("source", help="a call's output folder, or (with --into) a call's latest.csv")
    ap.add_argument("--out", help="write the call's rows here")
    ap.add_argument("--into", help="merge the call's latest.csv into this one (newer rows win)")
    ap.add_argument("--commit", default="unknown", help="the commit the measured build was made from")
    a = ap.parse_args(argv)
    if a.into:
        new = read(a.source)
        if not new:
            sys.exit(f"latest.py: {a.source} holds no rows")
        keep = {tuple(r[k] for k in KEY): r for r in read(a.into)}
        keep.update({tuple(r[k] for k in KEY): r for r in new})
        write(a.into, list(keep.values()))
        print(f"latest.py: {len(new)} rows merged into {a.into} ({len(keep)} in all)")
        return
    rows = call_rows(a.source, a.commit)
    if not rows:
        sys.exit(f"latest.py: no bench rows in {a.source}")
    write(a.out or os.path.join(a.source, "latest.csv"), rows)
    for r in rows:
        print(",".join(str(r[c]) for c in COLUMNS))


if __name__ == "__main__":
    main()
