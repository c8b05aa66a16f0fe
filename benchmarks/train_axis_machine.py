"""Train a per-axis Moore machine network (`AxisMooreNet`) by imitating the shipped continuous DOB-net.

One machine, shared by the three axes: a balanced-ternary code of the axis's position and velocity
(fitted on the DOB-net's closed loop), ``--state-units`` ternary state units, an action of
``3 ** --action-digits`` levels. Trained by DAgger on the differentiable closed loop
(`torchrl_a2.training.imitate_axis_machine`); the best of the evaluations every 100 iterations
(200 episodes of seed 10000, through the TorchRL env) is saved.

    python benchmarks/train_axis_machine.py --out runs/axis                  # the shipped one: ~30 min, one thread
    python benchmarks/train_axis_machine.py --out runs/axis8 --observation-digits 8 --action-digits 2
    python benchmarks/axis_machine_study.py --checkpoint runs/axis/axis_machine.pt --json ...
"""
import argparse
import json
from dataclasses import asdict
from pathlib import Path

import torch

from torchrl_a2.modules import AxisMooreNet, AxisMooreNetConfig, save_axis_machine
from torchrl_a2.pretrained import load_pretrained
from torchrl_a2.training import AxisImitationConfig, fit_axis_observation_quantizer, imitate_axis_machine

torch.set_num_threads(1)
parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--out", required=True, help="run directory (resumes an interrupted run)")
parser.add_argument("--state-units", type=int, default=8)
parser.add_argument("--observation-digits", type=int, default=10, help="digits of the per-axis observation code")
parser.add_argument("--action-digits", type=int, default=3, help="digits of the action code (3 ** digits levels)")
parser.add_argument("--iterations", type=int, default=1500)
parser.add_argument("--seed", type=int, default=0)
args = parser.parse_args()

teacher = load_pretrained("dobnet")
oq = fit_axis_observation_quantizer(teacher, code_width=args.observation_digits)
torch.manual_seed(args.seed)
net = AxisMooreNet(oq, AxisMooreNetConfig(state_units=args.state_units, action_digits=args.action_digits))
config = AxisImitationConfig(iterations=args.iterations, seed=args.seed)
best = imitate_axis_machine(net, teacher, args.out, config)
recipe = {"recipe": "imitate_axis_machine", "config": asdict(config),
          "observation_digits": list(oq.digits), "teacher": "load_pretrained('dobnet')"}
save_axis_machine(Path(args.out) / "axis_machine.pt", net, recipe=recipe,
                  metrics={"validation": {k: v for k, v in best.items() if k != "history"}})
print(json.dumps({k: v for k, v in best.items() if k != "history"}))
