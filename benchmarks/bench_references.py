"""Quality of the classical references (and shipped nets) on 1000 fixed-seed episodes.
    python benchmarks/bench_references.py [--episodes 1000] [--seed 0] [--policies zero pd dob-pd teacher]
"""
import argparse

from torchrl_a2.pipeline.cli import main as cli_main

if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--policies", nargs="+", default=["zero", "pd", "dob-pd", "teacher"])
    parser.add_argument("--json")
    a = parser.parse_args()
    argv = ["evaluate", "--policy", *a.policies, "--episodes", str(a.episodes), "--seed", str(a.seed)]
    raise SystemExit(cli_main(argv + (["--json", a.json] if a.json else [])))
