"""OQ variants inserted alone into the shipped DOB-net (no finetuning), 200 validation episodes:
code width 64 vs 128, raw vs standardized training data (the scaling folded into the first and last layers).

    python benchmarks/oq_variants.py
"""
import torch
torch.set_num_threads(1)
from torchrl_a2.modules import load_dobnet, observation_quantizer
from torchrl_a2.pretrained import pretrained_path
from torchrl_a2.quantized import QuantizedDOBNet
from torchrl_a2.evaluation import evaluate
from torchrl_a2.training.qbn import collect_rollout_data, train_quantizer
net, _ = load_dobnet(pretrained_path("dobnet"))
data = collect_rollout_data(net.policy, 400, 20000, keys=("observation",))
x = data[:]["observation"]
mean, std = x.mean(0), x.std(0)
def fold(oq):
    # standardized training: fold (x - mean) / std into the first layer and the inverse into the last
    first = oq.encoder[0]; last = [m for m in oq.decoder if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        first.bias -= (first.weight * (mean / std)).sum(1); first.weight /= std
        last.weight *= std.unsqueeze(1); last.bias.mul_(std).add_(mean)
for name, width, standardize in [("64 raw", 64, False), ("128 raw", 128, False), ("64 standardized", 64, True)]:
    oq = observation_quantizer(6, width, seed=0)
    train_quantizer(oq, (x - mean) / std if standardize else x, "observation", steps=3000, progress=False)
    if standardize:
        fold(oq)
    s = evaluate(QuantizedDOBNet(net, oq, None).policy, episodes=200, seed=10000).summary()
    print(name, round(s["regulation_error"]["mean"], 3), round(s["reward"]["mean"], 1), flush=True)
