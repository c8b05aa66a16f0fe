"""Scale benchmark of Moore machine extraction: build + minimize + verify.

The data is a planted machine of the A² paper's size (``synthetic_machine_data`` defaults:
100 logical states, 80 actions, 400 episodes x 200 steps, about 17,000 raw hidden codes and
16,000 raw observation codes, each raw code seen about 5 times). Scale ``k`` multiplies the
episodes and the raw code pools by ``k`` (the planted machine stays the same). Each scale
runs in a fresh process so that its peak memory (``ru_maxrss``) is its own.

    python benchmarks/bench_minimize.py --scales 1 4 16
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time


def run_scale(scale: int, seed: int, time_limit: float) -> dict:
    import torch

    from torchrl_a2.analysis import MooreMachine, minimize, synthetic_machine_data

    torch.set_num_threads(1)
    started = time.perf_counter()
    synth = synthetic_machine_data(n_episodes=400 * scale, hidden_codes_per_state=290 * scale,
                                   observation_codes_per_symbol=1750 * scale, seed=seed)
    generate_s = time.perf_counter() - started
    t0 = time.perf_counter()
    machine = MooreMachine.from_rollouts(synth.data)
    t1 = time.perf_counter()
    reduced = minimize(machine, time_limit=time_limit)
    t2 = time.perf_counter()
    report = reduced.verify(synth.data)
    t3 = time.perf_counter()
    return {
        "scale": scale, "episodes": synth.data.batch_size[0], "steps": synth.data.batch_size[1],
        "raw_states": machine.n_states, "raw_observations": machine.n_observations,
        "actions": machine.n_actions, "transitions": machine.n_transitions, "planted": synth.n_states,
        "generate_s": generate_s, "build_s": t1 - t0, "minimize_s": t2 - t1, "verify_s": t3 - t2,
        "total_s": t3 - t0, "peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "greedy": reduced.stats["greedy_states"], "states": reduced.n_states,
        "lower_bound": reduced.lower_bound, "proven_minimal": reduced.proven_minimal,
        "observation_groups": reduced.n_observations, "observation_lower_bound": reduced.observation_lower_bound,
        "verified": report.ok, "sat": reduced.stats.get("sat", []),
        "stages": {k[len("seconds_"):]: v for k, v in reduced.stats.items() if k.startswith("seconds_")},
    }


COLUMNS = [("scale", "{}x"), ("raw_states", "{}"), ("raw_observations", "{}"), ("transitions", "{}"),
           ("build_s", "{:.1f}"), ("minimize_s", "{:.1f}"), ("verify_s", "{:.1f}"), ("total_s", "{:.1f}"),
           ("peak_mib", "{:.0f}"), ("greedy", "{}"), ("states", "{}"), ("lower_bound", "{}"),
           ("proven_minimal", "{}"), ("observation_groups", "{}"), ("observation_lower_bound", "{}"),
           ("verified", "{}")]
HEADERS = ["scale", "raw states", "raw obs", "transitions", "build s", "minimize s", "verify s", "total s",
           "peak MiB", "greedy", "states", "lower bound", "proven", "obs groups", "obs LB", "verified"]


def stage_table(rows: list[dict]) -> str:
    names = ["incompatibility", "clique", "greedy", "sat", "observations"]
    lines = ["| scale | " + " | ".join(f"{n} s" for n in names) + " | SAT answers |", "|" + "---|" * (len(names) + 2)]
    for row in rows:
        if "error" in row:
            continue
        sat = ", ".join(f"k={a['gap']}: {a['status']}" for a in row["sat"]) or "not needed"
        lines.append(f"| {row['scale']}x | " + " | ".join(f"{row['stages'].get(n, 0.0):.1f}" for n in names)
                     + f" | {sat} |")
    return "\n".join(lines)


def table(rows: list[dict]) -> str:
    lines = ["| " + " | ".join(HEADERS) + " |", "|" + "---|" * len(HEADERS)]
    for row in rows:
        if "error" in row:
            lines.append(f"| {row['scale']}x | failed: {row['error']} |")
            continue
        lines.append("| " + " | ".join(fmt.format(row[key]) for key, fmt in COLUMNS) + " |")
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scales", type=int, nargs="+", default=[1, 4, 16])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--time-limit", type=float, default=20.0, help="seconds for the exact SAT stage")
    parser.add_argument("--json", help="also write the rows to this JSON file")
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child is not None:
        print(json.dumps(run_scale(args.child, args.seed, args.time_limit)))
        return
    rows = []
    for scale in args.scales:
        cmd = [sys.executable, __file__, "--child", str(scale), "--seed", str(args.seed),
               "--time-limit", str(args.time_limit)]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            rows.append({"scale": scale, "error": done.stderr.strip().splitlines()[-1:]})
        else:
            rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
        print(f"scale {scale}x done", file=sys.stderr, flush=True)
    print(table(rows))
    print()
    print(stage_table(rows))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
