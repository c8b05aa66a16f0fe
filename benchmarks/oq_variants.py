"""OQ variants inserted alone into the shipped DOB-net (no finetuning), 200 validation episodes.

Code width 64 vs 128; the previous recipe (3000 steps on raw values) vs the current one (20000
steps, cosine learning rate, standardized values folded back in afterwards).

    python benchmarks/oq_variants.py [--out benchmarks/results/oq_variants.json]
"""
import argparse

import torch

from torchrl_a2.core.checkpoint import atomic_write_json
from torchrl_a2.evaluation import evaluate
from torchrl_a2.modules import load_dobnet, observation_quantizer
from torchrl_a2.core.pretrained import pretrained_path
from torchrl_a2.modules.quantized import QuantizedDOBNet
from torchrl_a2.training.qbn import collect_rollout_data, train_quantizer

parser = argparse.ArgumentParser()
parser.add_argument("--out", default="benchmarks/results/oq_variants.json")
args = parser.parse_args()
torch.set_num_threads(1)

net, _ = load_dobnet(pretrained_path("dobnet"))
data = collect_rollout_data(net.policy, 400, 20000, keys=("observation",))
x = data[:]["observation"]
continuous = evaluate(net.policy, episodes=200, seed=10_000).summary()["regulation_error"]["mean"]
print(f"continuous: R {continuous:.3f}")
recipes = {"3000 steps, raw": dict(steps=3000, batch_size=256),
           "20000 steps, standardized": dict(steps=20000, batch_size=512, lr_min=1e-5, standardize=True)}
rows = []
for width in (64, 128):
    for name, options in recipes.items():
        oq = observation_quantizer(6, width, seed=0)
        mse = train_quantizer(oq, x, "observation", progress=False, **options)
        s = evaluate(QuantizedDOBNet(net, oq, None).policy, episodes=200, seed=10_000).summary()
        row = {"code_width": width, "recipe": name, "train_mse": mse, "R": s["regulation_error"]["mean"],
               "reward": s["reward"]["mean"]}
        rows.append(row)
        print(f"OQ {width:3d}, {name:26s}: train MSE {mse:.5f}  R {row['R']:.3f}  reward {row['reward']:.1f}",
              flush=True)
atomic_write_json(args.out, {"continuous_R": continuous, "episodes": 200, "seed": 10_000, "rows": rows})
