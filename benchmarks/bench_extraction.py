"""Extraction memory and time against the number of recorded episodes (issue: scale-out).

Each size runs the extraction stage (``extract_machine`` on the shipped quantized net: record,
build, minimize, verify, key machine, diagrams, the machine as a policy) in a fresh process, one
thread, while a sampler reads the process's memory every 0.1 s from ``/proc/self/status``:

- ``peak_rss``: resident memory at its highest (VmHWM), file-backed pages of the memory-mapped
  records included;
- ``peak_anon``: anonymous memory at its highest (RssAnon): what the process itself holds, the
  bounded quantity.

``--reference DIR`` also runs each size with the package checked out in ``DIR`` (e.g. a
``git worktree`` of an older commit, imported ahead of the installed package) in the same run, for
a ratio.

    python benchmarks/bench_extraction.py --episodes 400 4000 40000 --json benchmarks/results/bench_extraction.json
    python benchmarks/bench_extraction.py --phases RUN/machine/records   # time and peak memory of each phase
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

CHILD = textwrap.dedent("""
    import json, os, sys, threading, time
    root = os.environ.get("BENCH_PACKAGE_ROOT")
    if root:  # the reference checkout: ahead of the editable install's finder, which beats PYTHONPATH
        sys.meta_path[:] = [f for f in sys.meta_path if not getattr(f, "__module__", "").startswith("__editable__")]
        sys.path.insert(0, root)
    import torch
    torch.set_num_threads(1)

    def status():
        out = {}
        for line in open("/proc/self/status"):
            key, _, value = line.partition(":")
            if key in ("VmHWM", "RssAnon"):
                out[key] = int(value.split()[0]) * 1024
        return out

    peak = {"anon": 0}
    stop = threading.Event()
    def sample():
        while not stop.is_set():
            peak["anon"] = max(peak["anon"], status()["RssAnon"])
            time.sleep(0.1)
    threading.Thread(target=sample, daemon=True).start()
    from torchrl_a2.core.pretrained import pretrained_path
    from torchrl_a2.explain.extraction import extract_machine
    episodes, out = int(sys.argv[1]), sys.argv[2]
    t = time.perf_counter()
    import torchrl_a2
    assert not root or torchrl_a2.__file__.startswith(root), torchrl_a2.__file__
    sizes = extract_machine(pretrained_path("quantized"), out, {"episodes": episodes}, progress=False)
    wall = time.perf_counter() - t
    stop.set()
    peak["anon"] = max(peak["anon"], status()["RssAnon"])
    summary = json.load(open(out + "/summary.json"))
    print("RESULT " + json.dumps({"episodes": episodes, "wall_s": wall, "peak_rss": status()["VmHWM"],
                                  "peak_anon": peak["anon"], "timing": summary["timing"], "sizes": sizes,
                                  "distinct_codes": summary["distinct_codes"]}))
""")


def run(episodes: int, package_root: str | None, workdir: Path) -> dict:
    env = dict(os.environ)
    if package_root:
        env["BENCH_PACKAGE_ROOT"] = str(Path(package_root).resolve())
    out = workdir / f"{'reference' if package_root else 'current'}_{episodes}"
    proc = subprocess.run([sys.executable, "-c", CHILD, str(episodes), str(out)], env=env, capture_output=True,
                          text=True)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode or not lines:
        return {"episodes": episodes, "failed": proc.returncode, "stderr": proc.stderr[-2000:]}
    result = json.loads(lines[-1][len("RESULT "):])
    result["disk_bytes"] = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    return result


PHASES = textwrap.dedent("""
    import sys, threading, time
    import torch
    torch.set_num_threads(1)

    def anon():
        for line in open("/proc/self/status"):
            if line.startswith("RssAnon"):
                return int(line.split()[1]) * 1024
    peak = [0]
    def sample():
        while True:
            peak[0] = max(peak[0], anon())
            time.sleep(0.05)
    threading.Thread(target=sample, daemon=True).start()
    from torchrl_a2.analysis import MooreMachine, load_records, minimize
    from torchrl_a2.explain.extraction import distinct_step_codes

    def phase(name, fn):
        peak[0] = anon()
        t = time.perf_counter()
        out = fn()
        print(f"{name:10s} {time.perf_counter() - t:7.1f} s   peak anon {max(peak[0], anon()) / 2 ** 30:6.2f} GiB", flush=True)
        return out
    data = load_records(sys.argv[1])
    mmn = phase("build", lambda: MooreMachine.from_rollouts(data, on_conflict="majority"))
    reduced = phase("minimize", lambda: minimize(mmn, time_limit=20.0))
    phase("verify", lambda: reduced.verify(data))
    phase("distinct", lambda: distinct_step_codes(mmn, data))
""")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, nargs="+", default=[400, 4000, 40000])
    parser.add_argument("--reference", help="a checkout of another commit to run beside (e.g. a git worktree)")
    parser.add_argument("--reference-episodes", type=int, nargs="*", default=None,
                        help="sizes the reference runs (default: all)")
    parser.add_argument("--workdir", help="where the run folders go (default: a temporary folder)")
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--phases", help="instead: each phase's time and peak memory on these records")
    args = parser.parse_args()
    if args.phases:
        subprocess.run([sys.executable, "-c", PHASES, args.phases], check=True)
        return
    workdir = Path(args.workdir or tempfile.mkdtemp(prefix="bench_extraction_"))
    rows = []
    for n in args.episodes:
        for root in ([None] + ([args.reference] if args.reference and (args.reference_episodes is None
                                                                       or n in args.reference_episodes) else [])):
            row = {"code": "reference" if root else "current", **run(n, root, workdir)}
            rows.append(row)
            gib = 2 ** 30
            if "failed" in row:
                print(f"{row['code']:9} {n:6d} episodes: failed ({row['failed']}): {row['stderr'][-300:]}", flush=True)
                continue
            t = row["timing"]
            print(f"{row['code']:9} {n:6d} episodes: {row['wall_s']:7.1f} s (record {t['record_s']:.1f}, build "
                  f"{t['build_s']:.1f}, minimize {t['minimize_s']:.1f}), peak anon {row['peak_anon'] / gib:.2f} GiB, "
                  f"peak RSS {row['peak_rss'] / gib:.2f} GiB, disk {row['disk_bytes'] / gib:.2f} GiB, "
                  f"raw states {row['sizes']['raw_states']}, reduced {row['sizes']['reduced_states']}", flush=True)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
