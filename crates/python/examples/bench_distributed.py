"""Keyframes per second of terramesh.distributed on Ray's local multi-node cluster (1 CPU per node) with
1 and 2 worker nodes, and the workers' peak memory. Usage:

    python crates/python/examples/bench_distributed.py DATASET_ROOT [--split test] [--points 300] [--clean]
        [--method init|refine] [--batch N] [--nodes 1 2]

(every sequence of the split). Each node's worker process is started (terramesh imported) before the
clock starts, as on a cluster that maps more than one job. Prints one JSON line per run. Nothing leaves
127.0.0.1.
"""

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
os.environ["RAY_USAGE_STATS_ENABLED"] = "0"

import ray  # noqa: E402
from ray.cluster_utils import Cluster  # noqa: E402

from terramesh import distributed  # noqa: E402


def _warm(i: int) -> int:
    import terramesh  # noqa: F401

    time.sleep(0.2)
    return i


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("root", type=Path)
    p.add_argument("--split", default="test")
    p.add_argument("--points", type=int, default=1000)
    p.add_argument("--clean", action="store_true")
    p.add_argument("--nodes", type=int, nargs="+", default=[1, 2])
    p.add_argument("--method", default="init")
    p.add_argument("--batch", type=int, default=None)
    a = p.parse_args()
    seqs = sorted(s for s in (a.root / a.split).iterdir() if s.is_dir())
    local = {"node_ip_address": "127.0.0.1", "num_cpus": 1, "include_dashboard": False}
    for n in a.nodes:
        c = Cluster(initialize_head=True, head_node_args=dict(local, num_cpus=0))
        for _ in range(n):
            c.add_node(**local)
        c.wait_for_nodes()
        ray.init(address=c.address, log_to_driver=False)
        # One worker per node, started and with the native module loaded, before timing.
        warm = ray.remote(num_cpus=1)(_warm)
        ray.get([warm.remote(i) for i in range(4 * n)])
        with tempfile.TemporaryDirectory() as out:
            t = time.perf_counter()
            s = distributed.map_sequences(seqs, out, points=a.points, clean=a.clean, method=a.method, batch=a.batch)
            wall = time.perf_counter() - t
        ray.shutdown()
        c.shutdown()
        kf = s["keyframes"]
        print(json.dumps({"workers": n, "method": a.method, "batch": s["batch"], "keyframes": kf, "wall_s": round(wall, 2), "keyframes_per_s": round(kf / s["seconds"]["keyframes"], 2), "keyframe_phase_s": round(s["seconds"]["keyframes"], 2), "seconds": {k: round(v, 2) for k, v in s["seconds"].items()}, "worker_peak_rss_mib": round(s["worker_peak_rss_mib"], 1), "tiles": s["tiles"]}), flush=True)


if __name__ == "__main__":
    main()
