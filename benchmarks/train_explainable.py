"""Trains a quantized DOB-net with coarse codes learned in the closed loop, from the shipped nets.

The shipped continuous DOB-net and the shipped AQ (81 actions), with coarse OQ and HQ learned in the
closed loop (:func:`torchrl_a2.training.train_coarse_codes`: pretrained quantizers, then
backpropagation through the dynamics from fine to coarse). ``--observation-code`` and
``--hidden-code`` are the code budget. About 25 minutes on one CPU thread at the defaults.

    python benchmarks/train_explainable.py --out runs/explainable
    # -> runs/explainable/explainable_dobnet.pt
"""
import argparse
import json
from pathlib import Path

import torch

from torchrl_a2.modules import load_dobnet
from torchrl_a2.core.pretrained import load_pretrained
from torchrl_a2.modules.quantized import save_quantized
from torchrl_a2.training.coarse import CoarseCodeConfig, train_coarse_codes

torch.set_num_threads(1)
parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--out", required=True)
parser.add_argument("--dobnet", default=None, help="DOB-net checkpoint to start from (default: the shipped one)")
parser.add_argument("--observation-code", type=int, default=CoarseCodeConfig.observation_code)
parser.add_argument("--hidden-code", type=int, default=CoarseCodeConfig.hidden_code)
parser.add_argument("--iterations", type=int, default=CoarseCodeConfig.iterations)
parser.add_argument("--seed", type=int, default=0)
parser.add_argument("--no-progress", action="store_true")
args = parser.parse_args()

net = load_pretrained("dobnet") if args.dobnet is None else load_dobnet(args.dobnet)[0]
action_quantizer = load_pretrained("quantized").aq
config = CoarseCodeConfig(observation_code=args.observation_code, hidden_code=args.hidden_code,
                          iterations=args.iterations, seed=args.seed)
qnet, summary = train_coarse_codes(net, action_quantizer, args.out, config, progress=not args.no_progress)
path = Path(args.out) / "explainable_dobnet.pt"
save_quantized(path, qnet, metrics={"training": summary}, recipe={"coarse": {**config.__dict__}},
               source_checkpoint=f"{args.dobnet or 'shipped dobnet.pt'} + the shipped quantized net's AQ")
print(json.dumps(summary))
print(f"wrote {path}")
