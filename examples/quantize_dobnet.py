"""Steps two to four on the shipped DOB-net: OQ and AQ trained on its rollouts, inserted, the quantized
net finetuned through the dynamics (straight-through gradients), then HQ inside the recurrence.

    python examples/quantize_dobnet.py --episodes 50 --steps 300 --finetune 10
"""
import argparse

import torch

from torchrl_a2.evaluation import evaluate
from torchrl_a2.modules import action_quantizer, hidden_quantizer, observation_quantizer
from torchrl_a2.pretrained import load_pretrained
from torchrl_a2.quantized import QuantizedDOBNet, save_quantized
from torchrl_a2.training import BackpropConfig, backprop_finetune
from torchrl_a2.training.qbn import collect_rollout_data, train_quantizer

parser = argparse.ArgumentParser()
parser.add_argument("--out", default="runs/example_quantize")
parser.add_argument("--episodes", type=int, default=50, help="episodes recorded for the quantizers (paper: 400)")
parser.add_argument("--steps", type=int, default=300, help="gradient steps per quantizer")
parser.add_argument("--finetune", type=int, default=10, help="finetuning iterations")
args = parser.parse_args()
torch.set_num_threads(1)

net, info = load_pretrained("dobnet")
show = lambda name, policy: print(name, evaluate(policy, episodes=100, seed=0).summary()["regulation_error"]["mean"])  # noqa: E731
show("continuous DOB-net   R", net.policy)

# Step two: observations and actions of the continuous net, then the two autoencoders.
data = collect_rollout_data(net.policy, args.episodes, seed=1, keys=("observation", "action"))
oq, aq = observation_quantizer(6, 64, seed=0), action_quantizer(3, 4, seed=0)
train_quantizer(oq, data, "observation", steps=args.steps)
train_quantizer(aq, data, "action", steps=args.steps)
qnet = QuantizedDOBNet(net, oq, aq)
show("OQ + AQ inserted     R", qnet.policy)

# Step three: finetune the whole quantized net through the differentiable dynamics.
backprop_finetune(qnet, args.out, BackpropConfig(iterations=args.finetune, episodes=64, lr=1e-4,
                                                 eval_every=args.finetune), step_fn=qnet.step,
                  policy=qnet.policy, name="finetune")
show("OQ + AQ finetuned    R", qnet.policy)

# Step four: hidden states of the quantized net, HQ with the recursive loss, inserted in the recurrence.
hidden = collect_rollout_data(qnet.policy, args.episodes, seed=2, keys=("hidden",))
hq = hidden_quantizer(net.config.hidden_size, 64, seed=0)
train_quantizer(hq, hidden, "hidden", steps=args.steps, loss="recursive", eta=10.0)
full = qnet.with_hidden(hq)
show("fully quantized      R", full.policy)
save_quantized(f"{args.out}/quantized_dobnet.pt", full)
