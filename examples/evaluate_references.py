"""The classical references in a plain TorchRL loop: rollout, metrics, and a collector.

    python examples/evaluate_references.py --out runs/evaluate_references
"""
import argparse
import json
from pathlib import Path

import torch
from torchrl.collectors import Collector

from torchrl_a2.controllers import DisturbanceObserverPD, SaturatedPD
from torchrl_a2.envs import DisturbedPlatformEnv
from torchrl_a2.evaluation import evaluate, make_policy_env, regulation_error, state_trajectory

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--out", default="runs/evaluate_references", help="directory the summaries are written to")
parser.add_argument("--episodes", type=int, default=1000, help="fixed-seed episodes of the final comparison")
args = parser.parse_args()
torch.set_num_threads(1)

# A batched env of 64 platforms; the DOB keeps its previous velocity as policy state (a primer).
policy = DisturbanceObserverPD()
env = make_policy_env(DisturbedPlatformEnv(batch_size=64, seed=0), policy)
rollout = env.rollout(200, policy, break_when_any_done=False)
R = regulation_error(state_trajectory(rollout))
print(f"DOB + PD on 64 episodes: mean R {R.mean():.3f}")

# The same policy in a TorchRL collector.
collector = Collector(env, policy, frames_per_batch=64 * 50, total_frames=64 * 200)
for batch in collector:
    print("batch", tuple(batch.shape), "mean reward per step", batch["next", "reward"].mean().item())
collector.shutdown()

# evaluate(): identical episodes for every policy with the same seed.
summaries = {}
for name, p in [("saturated PD", SaturatedPD()), ("DOB + PD", DisturbanceObserverPD())]:
    s = summaries[name] = evaluate(p, episodes=args.episodes, seed=0).summary()
    print(f"{name}: mean R {s['regulation_error']['mean']:.3f}, mean reward {s['reward']['mean']:.1f}")
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)
(out / "references.json").write_text(json.dumps(summaries, indent=1))
print("wrote", out / "references.json")
