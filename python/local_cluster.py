"""A Ray cluster on this machine, for the tests of `qpa sweep --ray` and for trying it out.

    python python/local_cluster.py --workers 2 --cpus-per-worker 1

starts a head node (no CPUs of its own, so every task lands on a worker node) and N worker nodes, prints
`address HOST:PORT` and one `node NODE_ID` line per worker node, then waits. The cluster is shut down, and all its processes
with it, when stdin closes (the parent went away), on SIGTERM/SIGINT, or when a line `exit` is read. A line
`remove-node NODE_ID` kills that worker node (its raylet and workers die, as when a machine is lost) and
answers `removed NODE_ID`.
"""

import argparse
import signal
import sys

from ray.cluster_utils import Cluster


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--cpus-per-worker", type=int, default=1)
    a = p.parse_args()
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0, "num_gpus": 0, "include_dashboard": False})
    nodes = []

    def stop(*_):
        cluster.shutdown()
        sys.exit(0)

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    try:
        for _ in range(a.workers):
            nodes.append(cluster.add_node(num_cpus=a.cpus_per_worker, num_gpus=0))
        cluster.wait_for_nodes()
        print(f"address {cluster.address}", flush=True)
        for n in nodes:
            print(f"node {n.node_id}", flush=True)
        for line in sys.stdin:
            cmd = line.split()
            if cmd[:1] == ["exit"]:
                break
            if cmd[:1] == ["remove-node"]:
                node = next(n for n in nodes if n.node_id == cmd[1])
                cluster.remove_node(node, allow_graceful=False)
                print(f"removed {cmd[1]}", flush=True)
    finally:
        cluster.shutdown()


if __name__ == "__main__":
    main()
