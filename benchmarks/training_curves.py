"""Learning curves (evaluation R against wall time) of training run directories, as one figure.

    python benchmarks/training_curves.py --run distill+backprop=runs/paper/train --run a2c=runs/a2c \
        --out docs/figures/learning_curve.png

Reads the resumable state files (`distill_state.pt`, `backprop_state.pt`, `a2c_state.pt`, ...) whose
`history` holds every periodic evaluation; stages of one run are chained in wall time.
"""
import argparse
import json
from pathlib import Path

from torchrl_a2.core.artifacts import load_torch
from torchrl_a2.report.figures import learning_curve_figure

STAGE_FILES = ("distill", "backprop", "a2c", "ppo")


def curve(run_dir: Path) -> tuple[list[tuple[float, float]], dict]:
    points, offset, totals = [], 0.0, {"frames": 0, "wall_s": 0.0}
    for stage in STAGE_FILES:
        path = run_dir / f"{stage}_state.pt"
        if not path.exists():
            continue
        payload = load_torch(path)  # weights_only: a state file never runs code
        for rec in payload["history"]:
            if "eval_R" in rec:
                points.append(((offset + rec["wall_s"]) / 60.0, rec["eval_R"]))
        offset += payload["elapsed"]
        totals["frames"] += payload["frames"]
        totals[stage] = {"wall_s": payload["elapsed"], "frames": payload["frames"],
                         "last_eval_R": payload["history"][-1].get("eval_R") if payload["history"] else None}
    totals["wall_s"] = offset
    return points, totals


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--run", action="append", required=True, help="NAME=RUN_DIR (repeatable)")
    parser.add_argument("--out", default="docs/figures/learning_curve.png")
    parser.add_argument("--reference", action="append", default=[], help="NAME=VALUE horizontal line")
    args = parser.parse_args()
    curves, totals = {}, {}
    for item in args.run:
        name, path = item.split("=", 1)
        curves[name], totals[name] = curve(Path(path))
    refs = {k: float(v) for k, v in (r.split("=", 1) for r in args.reference)}
    learning_curve_figure(curves, Path(args.out), refs)
    print(json.dumps(totals, indent=2))


if __name__ == "__main__":
    main()
