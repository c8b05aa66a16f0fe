"""Read a hybrid controller off the shipped DOB-net, run it in a TorchRL env, and compare it.

Per axis, three modes (saturated low, linear, saturated high); linear guards switch them, and the
linear mode applies an affine law on position, velocity, the disturbance observer's estimate and
its change. Everything is fitted to the network's closed loop (the network never acts).

    python examples/hybrid_controller.py            # about 30 s
    python examples/hybrid_controller.py --episodes 64 --rounds 1 --eval-episodes 64
"""
import argparse
from pathlib import Path

import torch

from torchrl_a2.controllers import AXIS_MODES, make_reference
from torchrl_a2.envs import DisturbedPlatformEnv
from torchrl_a2.evaluation import evaluate, make_policy_env
from torchrl_a2.explain.fitted_hybrid import HybridConfig, fit_hybrid, load_hybrid, save_hybrid
from torchrl_a2.core.pretrained import load_pretrained

torch.set_num_threads(1)
parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--episodes", type=int, default=400, help="closed-loop episodes of the network to fit on")
parser.add_argument("--rounds", type=int, default=2, help="imitation rounds on the controller's own closed loop")
parser.add_argument("--eval-episodes", type=int, default=1000)
parser.add_argument("--out", default="runs/hybrid_controller", help="directory the controller is written to")
args = parser.parse_args()

# Fit: the network's closed loop, then rounds of imitation on the controller's own.
net = load_pretrained("dobnet")
ctrl, fit = fit_hybrid(net, HybridConfig(episodes=args.episodes, rounds=args.rounds))
print("validation R per round:", [round(r["validation_R"], 3) for r in fit["rounds"]], "kept", fit["kept_round"])

# What it learned: one affine law per axis in the linear mode, the saturation elsewhere.
print("axis | linear-mode gains on position, velocity, estimate, estimate change | offset | R²")
for axis, row in zip("xyz", (r for r in fit["law"] if r["mode"] == "linear")):
    gains = ctrl.law["xyz".index(axis)]
    print(f"{axis} | " + ", ".join(f"{g:+.2f}" for g in gains[:4].tolist()) + f" | {gains[4]:+.2f} | {row['r2']:.2f}")

# A TensorDict policy like any other: it runs in the env and exposes its mode.
env = make_policy_env(DisturbedPlatformEnv(batch_size=4, seed=0), ctrl)
rollout = env.rollout(200, ctrl)
modes = rollout["mode"][0]
print("episode 0, x axis, first 40 modes:", "".join("-=+"[m] for m in modes[:40, 0].tolist()),
      f"({AXIS_MODES[0]} -, {AXIS_MODES[1]} =, {AXIS_MODES[2]} +)")

# Saved without pickled code, loaded back, and compared on the same fixed-seed episodes.
path = Path(args.out) / "controller.pt"
path.parent.mkdir(parents=True, exist_ok=True)
save_hybrid(path, ctrl, fit)
print("wrote", path)
ctrl = load_hybrid(path)
for name, policy in [("hybrid controller", ctrl), ("DOB-net", net.policy),
                     ("DOB + PD with lead (tuned)", make_reference("dob-pd-lead")), ("DOB + PD", make_reference("dob-pd"))]:
    s = evaluate(policy, episodes=args.eval_episodes, seed=0).summary()
    print(f"{name}: mean R {s['regulation_error']['mean']:.3f}, mean reward {s['reward']['mean']:.1f}")
print(f"parameters: hybrid {ctrl.parameter_count()}, network {sum(p.numel() for p in net.policy.parameters())}")
