"""Tunes DOB+PD with lead on validation episodes, then measures it on the headline episodes.

Grid over the natural frequency omega_n, the damping zeta (kp = omega_n ** 2, kd = 2 zeta omega_n)
and the lead L in steps (d_hat + L (d_hat_t - d_hat_{t-1})), each on the same validation episodes
(seed 10000, disjoint from the headline seed 0); the best mean R is then evaluated, once, on 1000
episodes of seed 0 beside the default DOB+PD. ``torchrl_a2.controllers.TUNED_LEAD_DOB_PD`` holds the
result.

    python benchmarks/tune_dob_pd.py --json benchmarks/results/tune_dob_pd.json
"""
import argparse
import itertools
import json
import time

import torch
from tqdm.auto import tqdm

from torchrl_a2.controllers import DisturbanceObserverPD
from torchrl_a2.envs import PlatformConfig
from torchrl_a2.evaluation import evaluate

torch.set_num_threads(1)
parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--omega", type=float, nargs="+", default=[0.3, 0.4, 0.5, 0.6, 0.7, 0.8])
parser.add_argument("--zeta", type=float, nargs="+", default=[0.5, 0.7, 1.0, 1.3])
parser.add_argument("--lead", type=float, nargs="+", default=[0, 1, 2, 3, 4, 5, 6])
parser.add_argument("--validation-episodes", type=int, default=200)
parser.add_argument("--validation-seed", type=int, default=10_000)
parser.add_argument("--episodes", type=int, default=1000)
parser.add_argument("--json", default=None)
args = parser.parse_args()

platform = PlatformConfig()
t0 = time.perf_counter()
grid = []
for w, z, lead in tqdm(list(itertools.product(args.omega, args.zeta, args.lead)), desc="grid"):
    ctrl = DisturbanceObserverPD(kp=w * w, kd=2 * z * w, lead=lead)
    s = evaluate(ctrl, platform, episodes=args.validation_episodes, seed=args.validation_seed).summary()
    grid.append({"omega_n": w, "zeta": z, "lead": lead, "R": s["regulation_error"]["mean"],
                 "reward": s["reward"]["mean"]})
best = min(grid, key=lambda r: r["R"])
print("best on validation:", best)
headline = {}
for name, ctrl in (("dob-pd", DisturbanceObserverPD()),
                   ("dob-pd-lead", DisturbanceObserverPD(kp=best["omega_n"] ** 2, kd=2 * best["zeta"] * best["omega_n"],
                                                         lead=best["lead"]))):
    s = evaluate(ctrl, platform, episodes=args.episodes, seed=0).summary()
    headline[name] = {"R": s["regulation_error"]["mean"], "reward": s["reward"]["mean"]}
    print(f"{name:12s} R {headline[name]['R']:.3f}  reward {headline[name]['reward']:.1f}  ({args.episodes} episodes, seed 0)")
result = {"best": best, "headline": headline, "grid": grid, "wall_s": time.perf_counter() - t0,
          "validation": {"episodes": args.validation_episodes, "seed": args.validation_seed}}
if args.json:
    with open(args.json, "w") as f:
        json.dump(result, f, indent=1)
