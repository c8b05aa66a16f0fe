"""Recording to reduced machine at scale: build, minimize and verify from the run's memmaps.

For each size (recorded steps, episodes of 200 steps) a planted machine as in ``bench_minimize.py``
(``synthetic_machine_data``: 100 logical states, 80 actions, 16 symbols; raw code pools of
``bench_minimize``'s scale 1, 290 hidden codes per state and 1,750 observation codes per symbol) is
recorded as the extract stage records it: its codes as float tensors (what ``record_codes``
returns), through ``compact_records`` (int8 codes) into a ``RecordsWriter`` memmap folder, chunk by
chunk. Then a FRESH process maps the records (``load_records``), builds the machine
(``MooreMachine.from_rollouts``), minimizes it (``minimize``, default work budget) and verifies
every recorded step (``reduced.verify(records)``).

Memory is the peak anonymous memory above the mapped recording: ``RssAnon`` of
``/proc/self/status`` (resident memory less file-backed and shared pages, so the mapped records do
not count), sampled every 10 ms by a thread, minus its value once the records are mapped.
``ru_maxrss`` (which counts the record pages read) is reported beside it.

    python benchmarks/bench_scale.py --steps 200000 2000000 10000000 --runs 3 --json benchmarks/results/scale.json
"""
from __future__ import annotations

import argparse
import json
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

STEPS_PER_EPISODE = 200
WRITE_EPISODES = 2000  # episodes converted and written at a time


def rss_anon_mib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("RssAnon:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no RssAnon in /proc/self/status (Linux only)")


class PeakSampler:
    """The peak of :func:`rss_anon_mib`, sampled every ``interval`` seconds by a daemon thread."""

    def __init__(self, interval: float = 0.01):
        self.peak, self.interval, self._stop = rss_anon_mib(), interval, False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop:
            self.peak = max(self.peak, rss_anon_mib())
            time.sleep(self.interval)

    def stop(self) -> float:
        self._stop = True
        self._thread.join()
        return max(self.peak, rss_anon_mib())


def write_records(path: Path, steps: int, seed: int) -> dict:
    """The planted machine's recording in the extract stage's layout at ``path``."""
    import torch
    from tensordict import TensorDict

    from torchrl_a2.analysis import synthetic_machine_data
    from torchrl_a2.analysis.recording import RecordsWriter, compact_records

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    episodes = steps // STEPS_PER_EPISODE
    synth = synthetic_machine_data(n_episodes=episodes, n_steps=STEPS_PER_EPISODE, hidden_codes_per_state=290,
                                   observation_codes_per_symbol=1750, seed=seed)
    writer = RecordsWriter(path, episodes=episodes)
    for e in range(0, episodes, WRITE_EPISODES):
        part = synth.data[e:e + WRITE_EPISODES]
        # The recorder's output: codes as float tensors, the initial code repeated along time.
        recorded = TensorDict({k: (v.float() if k.endswith("code") else v) for k, v in part.items()},
                              batch_size=part.batch_size)
        writer.write(compact_records(recorded))
    writer.close()
    return {"planted": synth.n_states, "write_s": time.perf_counter() - t0}


def analyse(path: Path) -> dict:
    """Build, minimize and verify from the memmaps at ``path``, in this (fresh) process."""
    import torch

    from torchrl_a2.analysis import MooreMachine, minimize
    from torchrl_a2.analysis.recording import load_records

    torch.set_num_threads(1)
    records = load_records(path)
    base = rss_anon_mib()
    sampler = PeakSampler()
    t0 = time.perf_counter()
    machine = MooreMachine.from_rollouts(records)
    t1 = time.perf_counter()
    reduced = minimize(machine)
    t2 = time.perf_counter()
    report = reduced.verify(records)
    t3 = time.perf_counter()
    peak = sampler.stop()
    return {
        "steps": int(records["mask"].sum()), "episodes": int(records.batch_size[0]),
        "raw_states": machine.n_states, "raw_observations": machine.n_observations,
        "transitions": machine.n_transitions, "constraint_pairs": reduced.stats["constraint_pairs"],
        "build_s": t1 - t0, "minimize_s": t2 - t1, "verify_s": t3 - t2, "total_s": t3 - t0,
        "anon_base_mib": base, "anon_peak_above_mib": peak - base,
        "maxrss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "states": reduced.n_states, "lower_bound": reduced.lower_bound, "proven_minimal": reduced.proven_minimal,
        "observation_groups": reduced.n_observations, "verified": report.ok,
        "verified_transitions": report.n_transitions, "verified_actions": report.n_actions,
        "budget_bound": reduced.stats.get("budget_bound"),
        "stages": {k[len("seconds_"):]: v for k, v in reduced.stats.items() if k.startswith("seconds_")},
    }


def _child(args: list[str]) -> dict:
    done = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} failed: {done.stderr.strip()[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def run_size(steps: int, runs: int, seed: int, workdir: Path) -> dict:
    path = workdir / f"records_{steps}"
    written = _child(["--write", str(path), "--size", str(steps), "--seed", str(seed)])
    results = [_child(["--analyse", str(path)]) for _ in range(runs)]
    shutil.rmtree(path, ignore_errors=True)
    by_total = sorted(results, key=lambda r: r["total_s"])
    row = dict(by_total[len(by_total) // 2])  # the median run (by total time)
    row.update(written, runs=runs, total_s_runs=[r["total_s"] for r in results],
               anon_peak_above_mib_runs=[r["anon_peak_above_mib"] for r in results],
               total_s_median=statistics.median(r["total_s"] for r in results),
               anon_peak_above_mib_max=max(r["anon_peak_above_mib"] for r in results))
    return row


HEADERS = ["steps", "raw states", "raw obs", "transitions", "build s", "minimize s", "verify s", "total s",
           "peak anon above records MiB", "states (lower bound)", "verified", "runs"]


def table(rows: list[dict]) -> str:
    lines = ["| " + " | ".join(HEADERS) + " |", "|" + "---|" * len(HEADERS)]
    for r in rows:
        lines.append(f"| {r['steps']:,} | {r['raw_states']:,} | {r['raw_observations']:,} | {r['transitions']:,} | "
                     f"{r['build_s']:.1f} | {r['minimize_s']:.1f} | {r['verify_s']:.1f} | {r['total_s']:.1f} | "
                     f"{r['anon_peak_above_mib']:.0f} | {r['states']} ({r['lower_bound']}) | {r['verified']} | "
                     f"{r['runs']} |")
    return "\n".join(lines)


def stage_table(rows: list[dict]) -> str:
    names = ["incompatibility", "clique", "greedy", "observations"]
    lines = ["| steps | " + " | ".join(f"{n} s" for n in names) + " |", "|" + "---|" * (len(names) + 1)]
    for r in rows:
        lines.append(f"| {r['steps']:,} | " + " | ".join(f"{r['stages'].get(n, 0.0):.1f}" for n in names) + " |")
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, nargs="+", default=[200_000, 2_000_000, 10_000_000])
    parser.add_argument("--runs", type=int, default=1, help="analyses per size (the median run is reported)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workdir", help="where the records are written (default: a temporary folder)")
    parser.add_argument("--json", help="also write the rows to this JSON file")
    parser.add_argument("--write", help=argparse.SUPPRESS)
    parser.add_argument("--size", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--analyse", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.write:
        print(json.dumps(write_records(Path(args.write), args.size, args.seed)))
        return
    if args.analyse:
        print(json.dumps(analyse(Path(args.analyse))))
        return
    workdir = Path(args.workdir or tempfile.mkdtemp(prefix="bench_scale_"))
    rows = []
    for steps in args.steps:
        rows.append(run_size(steps, args.runs, args.seed, workdir))
        print(f"{steps} steps done: {rows[-1]['total_s']:.1f} s", file=sys.stderr, flush=True)
        if args.json:  # after each size: a long run keeps what it measured
            Path(args.json).write_text(json.dumps(rows, indent=1))
    print(table(rows))
    print()
    print(stage_table(rows))


if __name__ == "__main__":
    main()
