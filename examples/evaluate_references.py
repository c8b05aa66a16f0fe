"""The classical references in a plain TorchRL loop: rollout, metrics, and a collector.

    python examples/evaluate_references.py
"""
import torch
from torchrl.collectors import Collector

from torchrl_a2.controllers import DisturbanceObserverPD, SaturatedPD
from torchrl_a2.envs import DisturbedPlatformEnv
from torchrl_a2.evaluation import evaluate, make_policy_env, regulation_error, state_trajectory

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
for name, p in [("saturated PD", SaturatedPD()), ("DOB + PD", DisturbanceObserverPD())]:
    s = evaluate(p, episodes=1000, seed=0).summary()
    print(f"{name}: mean R {s['regulation_error']['mean']:.3f}, mean reward {s['reward']['mean']:.1f}")
