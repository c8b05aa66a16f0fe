"""Train a per-axis hybrid Moore machine network (`HybridMooreNet`) by imitating the shipped DOB-net.

One machine, shared by the three axes, chooses each axis's mode (saturated low, linear, saturated
high) from a balanced-ternary code of the axis's position, velocity and disturbance-observer
estimate and its ``--state-units`` ternary state units; in the linear mode an affine law (5 numbers,
started from the least-squares fit to the DOB-net's linear steps) acts. Trained by DAgger on the
differentiable closed loop (`torchrl_a2.training.imitate_axis_machine`), then, with ``--init`` and
``--task-weight``, finetuned with the task loss through the dynamics. The best of the evaluations
every ``--eval-every`` iterations (``--eval-episodes`` episodes of seed 10000) is saved:

    python benchmarks/train_hybrid_machine.py --out runs/hybrid8m3 --mode-weight 3   # stage 1, imitation
    python benchmarks/train_hybrid_machine.py --out runs/hybrid8m3t --init runs/hybrid8m3/hybrid_machine.pt \\
        --task-weight 0.3 --mode-weight 3 --lr 1e-4 --lr-min 1e-5 --iterations 400 --eval-every 50 \\
        --eval-episodes 500 --seed 21                                                # stage 2: the shipped net
"""
import argparse
import json
from dataclasses import asdict
from pathlib import Path

import torch

from torchrl_a2.modules import HybridMooreNet, HybridMooreNetConfig, load_hybrid_machine, save_hybrid_machine
from torchrl_a2.core.pretrained import load_pretrained
from torchrl_a2.training import AxisImitationConfig, fit_hybrid_machine_inputs, imitate_axis_machine

torch.set_num_threads(1)
parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--out", required=True, help="run directory (resumes an interrupted run)")
parser.add_argument("--state-units", type=int, default=8)
parser.add_argument("--observation-digits", type=int, default=9, help="digits of the per-axis [q, v, d_hat] code")
parser.add_argument("--iterations", type=int, default=1000, help="the shipped net's stage 1 ran 1000")
parser.add_argument("--seed", type=int, default=0)
parser.add_argument("--episodes", type=int, default=64, help="episodes an iteration")
parser.add_argument("--lr", type=float, default=1e-3, help="initial learning rate (cosine down to --lr-min)")
parser.add_argument("--lr-min", type=float, default=5e-5)
parser.add_argument("--eval-every", type=int, default=100, help="iterations between validation evaluations")
parser.add_argument("--eval-episodes", type=int, default=200, help="validation episodes (seed 10000)")
parser.add_argument("--task-weight", type=float, default=0.0,
                    help="weight of the task loss (through the dynamics) beside the imitation loss")
parser.add_argument("--mode-weight", type=float, default=1.0,
                    help="weight of the mode's cross-entropy against the DOB-net's regime")
parser.add_argument("--init", default=None, help="a HybridMooreNet checkpoint to finetune")
args = parser.parse_args()

teacher = load_pretrained("dobnet")
if args.init:
    net, _ = load_hybrid_machine(args.init)
else:
    oq, scale, law = fit_hybrid_machine_inputs(teacher, code_width=args.observation_digits)
    torch.manual_seed(args.seed)
    net = HybridMooreNet(oq, scale, law, HybridMooreNetConfig(state_units=args.state_units))
config = AxisImitationConfig(iterations=args.iterations, seed=args.seed, episodes=args.episodes, lr=args.lr,
                             lr_min=args.lr_min, eval_every=args.eval_every,
                             eval_episodes=args.eval_episodes, task_weight=args.task_weight,
                             mode_weight=args.mode_weight)
best = imitate_axis_machine(net, teacher, args.out, config, name="hybrid_imitation")
recipe = {"recipe": "imitate_axis_machine", "config": asdict(config), "init": args.init,
          "observation_digits": list(net.oq.digits), "teacher": "load_pretrained('dobnet')"}
save_hybrid_machine(Path(args.out) / "hybrid_machine.pt", net, recipe=recipe,
                    metrics={"validation": {k: v for k, v in best.items() if k != "history"}})
print(json.dumps({k: v for k, v in best.items() if k != "history"}))
