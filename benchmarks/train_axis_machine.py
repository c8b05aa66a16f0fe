"""Train a per-axis Moore machine network (`AxisMooreNet`) by imitating the shipped continuous DOB-net.

One machine, shared by the three axes: a balanced-ternary code of the axis's position and velocity
(fitted on the DOB-net's closed loop), ``--state-units`` ternary state units, an action of
``3 ** --action-digits`` levels. Trained by DAgger on the differentiable closed loop
(`torchrl_a2.training.imitate_axis_machine`); the best of the evaluations every ``--eval-every``
iterations (``--eval-episodes`` episodes of seed 10000, through the TorchRL env) is saved.
``--init`` finetunes a saved machine instead (its observation code, state units and levels are
kept; the shape options are then ignored), and ``--task-weight`` adds the task loss, the gradient
then running through the dynamics too. The shipped machine is the two stages below:

    python benchmarks/train_axis_machine.py --out runs/axis8                 # stage 1, imitation: ~20 min, one thread
    python benchmarks/train_axis_machine.py --out runs/axis8t --init runs/axis8/axis_machine.pt \
        --task-weight 1 --lr 1e-4 --lr-min 1e-5 --iterations 600 --eval-every 50 --eval-episodes 500 --seed 21
    python benchmarks/axis_machine_study.py --checkpoint runs/axis8t/axis_machine.pt --json ...
"""
import argparse
import json
from dataclasses import asdict
from pathlib import Path

import torch

from torchrl_a2.modules import AxisMooreNet, AxisMooreNetConfig, load_axis_machine, save_axis_machine
from torchrl_a2.core.pretrained import load_pretrained
from torchrl_a2.training import AxisImitationConfig, fit_axis_observation_quantizer, imitate_axis_machine

torch.set_num_threads(1)
parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--out", required=True, help="run directory (resumes an interrupted run)")
parser.add_argument("--state-units", type=int, default=8)
parser.add_argument("--observation-digits", type=int, default=8, help="digits of the per-axis observation code")
parser.add_argument("--action-digits", type=int, default=3, help="digits of the action code (3 ** digits levels)")
parser.add_argument("--iterations", type=int, default=1500)
parser.add_argument("--seed", type=int, default=0)
parser.add_argument("--episodes", type=int, default=64, help="episodes an iteration")
parser.add_argument("--lr", type=float, default=1e-3, help="initial learning rate (cosine down to --lr-min)")
parser.add_argument("--lr-min", type=float, default=5e-5)
parser.add_argument("--eval-every", type=int, default=100, help="iterations between validation evaluations")
parser.add_argument("--eval-episodes", type=int, default=200, help="validation episodes (seed 10000)")
parser.add_argument("--task-weight", type=float, default=0.0,
                    help="weight of the task loss (through the dynamics) beside the imitation loss")
parser.add_argument("--init", default=None, help="an AxisMooreNet checkpoint to finetune")
args = parser.parse_args()

teacher = load_pretrained("dobnet")
if args.init:
    net, _ = load_axis_machine(args.init)
else:
    oq = fit_axis_observation_quantizer(teacher, code_width=args.observation_digits)
    torch.manual_seed(args.seed)
    net = AxisMooreNet(oq, AxisMooreNetConfig(state_units=args.state_units, action_digits=args.action_digits))
config = AxisImitationConfig(iterations=args.iterations, seed=args.seed, episodes=args.episodes, lr=args.lr,
                             lr_min=args.lr_min, eval_every=args.eval_every,
                             eval_episodes=args.eval_episodes, task_weight=args.task_weight)
best = imitate_axis_machine(net, teacher, args.out, config)
recipe = {"recipe": "imitate_axis_machine", "config": asdict(config), "init": args.init,
          "observation_digits": list(net.oq.digits), "teacher": "load_pretrained('dobnet')"}
save_axis_machine(Path(args.out) / "axis_machine.pt", net, recipe=recipe,
                  metrics={"validation": {k: v for k, v in best.items() if k != "history"}})
print(json.dumps({k: v for k, v in best.items() if k != "history"}))
