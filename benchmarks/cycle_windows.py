"""How many episodes converge to a cycle, on every window of recorded episodes, not only the studied 20.

The report counts the episodes that converge to a cycle in the paper's sense (``n_recurrent``) on
the key machine of each axis, built from the first ``--key-episodes`` recorded episodes, as the
paper did. Twenty episodes is a small sample: this builds the key machine of each axis on every
consecutive window of ``--key-episodes`` recorded episodes of a run's machine (``machine/reduced.json``
of a hybrid machine network's run: axis-episode ``a * E + e`` is episode ``e``'s axis ``a``) and
prints the count of each window, its mean and range, and how many windows reach ``--goal``.

    torchrl-a2 pipeline --out runs/demo
    python benchmarks/cycle_windows.py runs/demo/machine/reduced.json --json benchmarks/results/cycle_windows.json
"""
import argparse
import json
from pathlib import Path

import numpy as np

from torchrl_a2.analysis import analyse_cycles, load_machine
from torchrl_a2.explain.hybrid import axis_key_machines

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("machine", help="a hybrid machine network run's machine/reduced.json (three axes)")
parser.add_argument("--key-episodes", type=int, default=20, help="episodes a window (the pipeline studies 20)")
parser.add_argument("--threshold", type=float, default=0.85, help="key-state attention (the pipeline's 0.85)")
parser.add_argument("--goal", type=int, default=14, help="cyclic episodes a window should reach")
parser.add_argument("--json", default=None)
args = parser.parse_args()

reduced = load_machine(args.machine)
if reduced.n_episodes % 3:
    raise SystemExit(f"{args.machine}: {reduced.n_episodes} axis-episodes is not three axes' worth")
episodes = reduced.n_episodes // 3
if not 1 <= args.key_episodes <= episodes:
    raise SystemExit(f"--key-episodes must be in 1..{episodes} (the machine's episodes per axis), got {args.key_episodes}")
windows = [[analyse_cycles(k).n_recurrent for k in
            axis_key_machines(reduced, episodes, args.key_episodes, args.threshold, first=w)]
           for w in range(0, episodes - args.key_episodes + 1, args.key_episodes)]
rows = {}
for a, axis in enumerate("xyz"):
    counts = [w[a] for w in windows]
    rows[axis] = {"per_window": counts, "mean": float(np.mean(counts)), "min": min(counts), "max": max(counts),
                  "windows_reaching_goal": sum(c >= args.goal for c in counts), "windows": len(counts)}
    print(f"{axis}: cyclic episodes of {args.key_episodes} per window {counts}; mean {np.mean(counts):.2f} "
          f"({min(counts)}-{max(counts)}); {rows[axis]['windows_reaching_goal']} of {len(counts)} windows reach "
          f"{args.goal}", flush=True)
if args.json:
    Path(args.json).write_text(json.dumps({"machine": args.machine, "key_episodes": args.key_episodes,
                                           "threshold": args.threshold, "goal": args.goal, "axes": rows}, indent=1))
