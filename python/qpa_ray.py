"""Ray driver of `qpa sweep --ray ADDRESS`: one Ray task per unfinished group of a prepared sweep.

`qpa sweep --ray` runs this file with `python -c` (the binary embeds it); it can also be run on its own
against a sweep made with `qpa sweep --prepare`:

    python python/qpa_ray.py --address HOST:PORT --dir /shared/sweep --qpa /shared/bin/qpa

Each task runs `qpa sweep --resume DIR --group K` in a subprocess on whichever node Ray picks, asking for
`--num-gpus` GPUs (0 on a CPU cluster). DIR and the qpa binary must be at the same paths on every node
(shared storage, e.g. NFS): the group writes its run directories, checkpoint and log under DIR. A task
whose worker is lost (the node dies, the worker or the qpa process is killed) is retried up to
`--max-retries` times and continues from the group's last checkpoint; a group that fails on its own (bad
config, an environment error: qpa exits with status 1) is not retried, as it would fail the same way.
"""

import argparse
import ctypes
import json
import os
import signal
import subprocess
import sys
import time

import ray


class GroupLost(Exception):
    """The group's qpa process was killed by a signal: worth retrying from its checkpoint."""


def _die_with_parent():
    # The qpa process goes with the Ray worker that started it, so that a retry never finds a stale one
    # still training (the group lock would make the retry wait for it, but not forever).
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def train_group(qpa, sweep_dir, group, device, precision):
    """Train one group (on the node this task landed on); returns what the driver prints."""
    env = dict(os.environ)
    gpus = ray.get_gpu_ids()
    if gpus:
        # Ray sets CUDA_VISIBLE_DEVICES; Vulkan/wgpu ignore it, so name the adapter to qpa too.
        env["QPA_GPU"] = str(int(gpus[0]))
    log = os.path.join(sweep_dir, ".checkpoints", f"group-{group}.log")
    os.makedirs(os.path.dirname(log), exist_ok=True)
    cmd = [qpa, "sweep", "--quiet", "--resume", sweep_dir, "--group", str(group), "--device", device, "--matmul-precision", precision]
    t0 = time.time()
    node = ray.get_runtime_context().get_node_id()
    with open(log, "ab") as err:
        err.write(f"qpa_ray: group {group} attempt on node {node} ({ray.util.get_node_ip_address()}, pid {os.getpid()})\n".encode())
        err.flush()
        proc = subprocess.run(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=err, env=env, preexec_fn=_die_with_parent)
    out = proc.stdout.decode(errors="replace")
    where = f"{ray.util.get_node_ip_address()} pid {os.getpid()}"
    if proc.returncode < 0:
        raise GroupLost(f"group {group} on {where}: qpa killed by signal {-proc.returncode}; log {log}")
    if proc.returncode != 0:
        with open(log, errors="replace") as f:
            tail = f.read()[-2000:]
        raise RuntimeError(f"group {group} on {where} failed (exit {proc.returncode}); log {log}:\n{tail}")
    return {"group": group, "node": where, "seconds": round(time.time() - t0, 2), "stdout": out}


def pending_groups(qpa, sweep_dir):
    text = subprocess.run([qpa, "sweep", "--list-groups", sweep_dir], check=True, stdout=subprocess.PIPE).stdout.decode()
    groups = [json.loads(line) for line in text.splitlines() if line.strip()]
    return groups, [g for g in groups if not g["finished"]]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--address", required=True, help="the Ray cluster: HOST:PORT of the head, or auto")
    p.add_argument("--dir", required=True, help="the prepared sweep directory, on storage every node shares")
    p.add_argument("--qpa", required=True, help="the qpa binary, at the same path on every node")
    p.add_argument("--num-gpus", type=float, default=1.0, help="GPUs per group task (0: CPU only)")
    p.add_argument("--max-retries", type=int, default=3, help="retries of a group whose worker was lost")
    p.add_argument("--device", default="cpu")
    p.add_argument("--matmul-precision", default="f32")
    a = p.parse_args(argv)
    sweep_dir = os.path.abspath(a.dir)
    groups, todo = pending_groups(a.qpa, sweep_dir)
    print(f"qpa_ray: {len(todo)} of {len(groups)} groups to train on {a.address}", file=sys.stderr, flush=True)
    if not todo:
        return 0
    ray.init(address=a.address, log_to_driver=False)
    try:
        task = ray.remote(num_gpus=a.num_gpus, num_cpus=1, max_retries=a.max_retries, retry_exceptions=[GroupLost])(train_group)
        refs = {task.remote(a.qpa, sweep_dir, g["group"], a.device, a.matmul_precision): g["group"] for g in todo}
        failed = []
        waiting = list(refs)
        while waiting:
            done, waiting = ray.wait(waiting, num_returns=1)
            g = refs[done[0]]
            try:
                r = ray.get(done[0])
            except Exception as e:  # noqa: BLE001 - the task's error is reported and the others go on
                failed.append(g)
                print(f"qpa_ray: group {g} failed: {e}", file=sys.stderr, flush=True)
                continue
            sys.stdout.write(r["stdout"])
            print(f"qpa_ray: group {g} finished on {r['node']} in {r['seconds']} s", file=sys.stderr, flush=True)
    finally:
        ray.shutdown()
    if failed:
        print(f"qpa_ray: groups {sorted(failed)} failed", file=sys.stderr, flush=True)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
