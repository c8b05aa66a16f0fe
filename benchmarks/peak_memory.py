"""Peak memory of a command's whole process tree (a pipeline and the stage it forks beside another).

Samples the proportional set size (``Pss`` of ``/proc/PID/smaps_rollup``: shared pages split among
the processes sharing them, so a forked child's copy-on-write pages count once) of the command and
its descendants every ``--every`` seconds, and prints the peak. Linux only.

    python benchmarks/peak_memory.py -- torchrl-a2 pipeline --out /tmp/run --no-progress
"""
from __future__ import annotations

import argparse
import subprocess
import time


def _tree(pid: int) -> list[int]:
    try:
        children = open(f"/proc/{pid}/task/{pid}/children").read().split()
    except OSError:
        return [pid]
    return [pid] + [p for c in children for p in _tree(int(c))]


def _pss_kib(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            return sum(int(line.split()[1]) for line in f if line.startswith("Pss:"))
    except OSError:  # ended between listing and reading
        return 0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--every", type=float, default=0.1, help="seconds between samples")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="the command, after --")
    args = parser.parse_args()
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("give the command after --")
    t = time.perf_counter()
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL)
    peak = 0
    while proc.poll() is None:
        peak = max(peak, sum(_pss_kib(p) for p in _tree(proc.pid)))
        time.sleep(args.every)
    print(f"peak PSS of the process tree {peak / 2**20:.2f} GiB, wall {time.perf_counter() - t:.1f} s, "
          f"exit code {proc.returncode}")


if __name__ == "__main__":
    main()
