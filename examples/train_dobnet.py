"""Step one: train a DOB-net (distillation from the privileged teacher, then backprop through the
dynamics) and compare it with the classical references on the same episodes.

    python examples/train_dobnet.py --out runs/train_dobnet --rounds 4 --iterations 20
"""
import argparse

import torch

from torchrl_a2.controllers import DisturbanceObserverPD, SaturatedPD
from torchrl_a2.evaluation import evaluate
from torchrl_a2.modules import DOBNet, DOBNetConfig, save_dobnet
from torchrl_a2.training import BackpropConfig, DistillConfig, backprop_finetune, distill

parser = argparse.ArgumentParser()
parser.add_argument("--out", default="runs/train_dobnet", help="directory the net and its training state go to")
parser.add_argument("--rounds", type=int, default=4, help="DAgger rounds (the shipped net used 60)")
parser.add_argument("--iterations", type=int, default=20, help="backprop iterations (the shipped net used 800)")
parser.add_argument("--episodes", type=int, default=200, help="evaluation episodes")
args = parser.parse_args()
torch.set_num_threads(1)  # one thread per process is much faster on small CPU machines

# The DOB-net: a GRU observer over [observation, prev_action], a bounded controller head, a critic.
net = DOBNet(DOBNetConfig(hidden_size=64, head_cells=(64,)))

# 1. DAgger: the student runs, the teacher (told the future disturbance) labels every state.
distill(net, args.out, DistillConfig(rounds=args.rounds, episodes_per_round=256, updates_per_round=40,
                                     batch_size=64, eval_every=2))

# 2. Backpropagation through the platform's differentiable step function.
backprop_finetune(net, args.out, BackpropConfig(iterations=args.iterations, episodes=128, eval_every=10))
save_dobnet(f"{args.out}/dobnet.pt", net)

# 3. Compare on the same fixed-seed episodes.
for name, policy in [("saturated PD", SaturatedPD()), ("DOB + PD", DisturbanceObserverPD()), ("DOB-net", net.policy)]:
    s = evaluate(policy, episodes=args.episodes, seed=0).summary()
    print(f"{name:>14}: mean R {s['regulation_error']['mean']:.3f}, mean reward {s['reward']['mean']:.1f}")
