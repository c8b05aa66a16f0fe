"""Ray sweep wall time against the same configurations run one after another, on this machine.

Four configurations of the shipped-net pipeline (two extraction seeds x two hybrid seeds, 200
evaluation episodes, 100 recorded); the sweep runs them as Ray tasks on a local cluster of
``--num-cpus`` CPUs, then each runs alone in this process. Both produce the same artifacts.

    python benchmarks/bench_sweep.py --num-cpus 2
"""
import argparse
import json
import tempfile
import time
from pathlib import Path

from torchrl_a2.pipeline.sweep import expand_sweep, run_configuration, run_sweep

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--num-cpus", type=int, default=2)
parser.add_argument("--json", default=None)
args = parser.parse_args()

sweep = {"name": "bench", "base": {"evaluate": {"episodes": 200, "seed": 0}, "extract": {"episodes": 100}},
         "grid": {"extract.seed": [30000, 31000], "hybrid.seed": [40000, 41000]}}
with tempfile.TemporaryDirectory() as tmp:
    t = time.perf_counter()
    summary = json.loads(run_sweep(sweep, Path(tmp) / "sweep", num_cpus=args.num_cpus).read_text())
    ray_s = time.perf_counter() - t  # Ray's start and shutdown included
    t = time.perf_counter()
    rows = [run_configuration(config, str(Path(tmp) / f"alone_{i}")) for i, (_, config) in enumerate(expand_sweep(sweep))]
    sequential_s = time.perf_counter() - t
    same = all(a["R"] == b["R"] for a, b in zip(summary["runs"], rows))
result = {"configurations": len(rows), "num_cpus": args.num_cpus, "ray_s": ray_s, "sequential_s": sequential_s,
          "speedup": sequential_s / ray_s, "same_results": same}
print(json.dumps(result, indent=1))
if args.json:
    Path(args.json).write_text(json.dumps(result, indent=1))
