"""Steps two to four on the shipped DOB-net: OQ fitted and AQ trained on its rollouts, inserted, the
quantized net finetuned by imitating the continuous net on its own trajectories (DAgger), then HQ
inside the recurrence (with the paper's trained HQ, the same finetuning once more).

    python examples/quantize_dobnet.py --episodes 50 --steps 300 --rounds 3
    python examples/quantize_dobnet.py --trained-oq-hq   # the paper's trained QBNs for OQ and HQ
"""
import argparse
import copy

import torch

from torchrl_a2.evaluation import evaluate
from torchrl_a2.modules import action_quantizer, hidden_quantizer, observation_quantizer
from torchrl_a2.core.pretrained import load_pretrained
from torchrl_a2.modules.quantized import QuantizedDOBNet, save_quantized
from torchrl_a2.training import ImitationConfig, imitate
from torchrl_a2.training.qbn import collect_rollout_data, fit_balanced_ternary, refine_codebook, train_quantizer

parser = argparse.ArgumentParser()
parser.add_argument("--out", default="runs/quantize_dobnet", help="directory the quantized net and its finetuning state go to")
parser.add_argument("--episodes", type=int, default=50, help="episodes recorded for the quantizers (paper: 400)")
parser.add_argument("--eval-episodes", type=int, default=100, help="fixed-seed episodes each net is measured on")
parser.add_argument("--imitation-episodes", type=int, default=64, help="closed-loop episodes per imitation round")
parser.add_argument("--updates", type=int, default=20, help="gradient updates per imitation round")
parser.add_argument("--steps", type=int, default=300, help="gradient steps per quantizer")
parser.add_argument("--rounds", type=int, default=3, help="imitation rounds (the preset: 10)")
parser.add_argument("--trained-oq-hq", action="store_true", help="QBNs trained by straight-through gradients for OQ "
                    "and HQ (the paper's) instead of the fitted balanced-ternary quantizers")
args = parser.parse_args()
torch.set_num_threads(1)

net = load_pretrained("dobnet")
teacher = copy.deepcopy(net)  # the continuous net, kept as it is: the finetuning imitates it
show = lambda name, policy: print(name, evaluate(policy, episodes=args.eval_episodes, seed=0).summary()["regulation_error"]["mean"])  # noqa: E731
show("continuous DOB-net   R", net.policy)

# Step two: observations and actions of the continuous net, then the two autoencoders.
data = collect_rollout_data(net.policy, args.episodes, seed=1, keys=("observation", "action"))
if args.trained_oq_hq:
    oq = observation_quantizer(6, 128, seed=0)
    train_quantizer(oq, data, "observation", steps=args.steps, lr_min=1e-5, standardize=True)
else:  # principal axes in balanced-ternary digits: near lossless, nothing to train
    oq, _ = fit_balanced_ternary(data, "observation", 64, "observation")
aq = action_quantizer(3, 4, encoder_cells=(128, 128), decoder_cells=(128, 128), seed=0)
train_quantizer(aq, data, "action", steps=args.steps, lr_min=1e-5)
refine_codebook(aq, data, "action", rounds=3, steps=args.steps)  # Lloyd rounds: codes to their cells' centroids
qnet = QuantizedDOBNet(net, oq, aq)
show("OQ + AQ inserted     R", qnet.policy)

# Step three: finetune the quantized net to act (and keep the GRU state) as the continuous net would,
# on the quantized net's own closed-loop trajectories.
finetune = ImitationConfig(rounds=args.rounds, episodes_per_round=args.imitation_episodes,
                           updates_per_round=args.updates, batch_size=min(32, args.imitation_episodes),
                           eval_every=args.rounds, eval_episodes=min(50, args.eval_episodes))
imitate(qnet, teacher, args.out, finetune, name="finetune")
show("OQ + AQ finetuned    R", qnet.policy)

# Step four: hidden states of the quantized net, HQ inserted in the recurrence (the closed loop needs
# its MSE below about 1e-5: 5 fitted digits per GRU unit, 640 for the shipped net's 128).
hidden = collect_rollout_data(qnet.policy, args.episodes, seed=2, keys=("hidden",))
if args.trained_oq_hq:  # the paper's recursive loss
    hq = hidden_quantizer(net.config.hidden_size, 256, encoder_cells=(256, 256), decoder_cells=(256, 256), seed=0)
    train_quantizer(hq, hidden, "hidden", steps=args.steps, lr_min=1e-5, loss="recursive", eta=10.0)
else:
    hq, _ = fit_balanced_ternary(hidden, "hidden", 5 * net.config.hidden_size, "hidden")
full = qnet.with_hidden(hq)
show("HQ inserted          R", full.policy)
if args.trained_oq_hq:  # a trained HQ needs the net to adapt to it; the fitted one does not
    imitate(full, teacher, args.out, finetune, name="finetune_full")  # HQ inside the recurrence now
show("fully quantized      R", full.policy)
save_quantized(f"{args.out}/quantized_dobnet.pt", full)
