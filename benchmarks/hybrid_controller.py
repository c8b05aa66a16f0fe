"""The hybrid controller read off the shipped DOB-net, on the 1000 headline episodes, and what limits it.

Fits the controller as the pipeline's hybrid stage does (``HybridConfig()`` defaults), then runs on the
same 1000 episodes of seed 0: the hybrid controller, the continuous and quantized DOB-nets, DOB+PD,
DOB+PD with lead (tuned) and saturated PD. What limits it, measured by swapping each part for the
network's own (the network runs alongside, reading the same observations and previous actions):

* ``network switching, fitted laws``: each axis's mode is the network's, the action the fitted law's;
* ``fitted switching, network's law``: the fitted guards choose the mode; in the linear mode the
  action is the network's, in a saturated mode the saturation;
* ``network, saturations snapped``: the network's modes and its action in the linear mode, with
  the saturated modes' actions snapped to the bound (what the saturation law alone costs).

    python benchmarks/hybrid_controller.py --json benchmarks/results/hybrid_controller.json
"""
import argparse
import json
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictModuleBase

from torchrl_a2.controllers import make_reference
from torchrl_a2.controllers.hybrid import HIGH, LINEAR, LOW, axis_modes
from torchrl_a2.evaluation import evaluate
from torchrl_a2.explain.fitted_hybrid import HybridConfig, fit_hybrid
from torchrl_a2.core.pretrained import load_pretrained

torch.set_num_threads(1)
parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--episodes", type=int, default=1000)
parser.add_argument("--seed", type=int, default=0)
parser.add_argument("--json", default=None)
args = parser.parse_args()


class Swapped(TensorDictModuleBase):
    """The hybrid controller with its switching, its linear law, or neither, replaced by the network's."""

    def __init__(self, net, ctrl, network_mode: bool, network_law: bool):
        super().__init__()
        self.net_policy, self.ctrl = net.policy, ctrl
        self.network_mode, self.network_law = network_mode, network_law
        self.in_keys = sorted(set(self.net_policy.in_keys) | set(ctrl.in_keys), key=str)
        self.out_keys = sorted(set(self.net_policy.out_keys) | set(ctrl.out_keys), key=str)

    def forward(self, td):
        td = self.net_policy(td)
        net_action = td.get("action").clamp(-self.ctrl.bound, self.ctrl.bound)
        features, prev_mode = self.ctrl.read(td)
        mode = axis_modes(net_action, self.ctrl.bound) if self.network_mode else self.ctrl.switch(features, prev_mode)
        if self.network_law:
            full = torch.full_like(net_action, self.ctrl.bound)
            action = torch.where(mode == HIGH, full, torch.where(mode == LOW, -full, net_action))
        else:
            action = self.ctrl.feedback(features, mode)
        return self.ctrl.write(td, features, mode, action)


net, qnet = load_pretrained("dobnet"), load_pretrained("quantized")
t = time.perf_counter()
ctrl, fit = fit_hybrid(net, HybridConfig())
fit_s = time.perf_counter() - t
policies = {
    "hybrid controller": ctrl,
    "network switching, fitted laws": Swapped(net, ctrl, network_mode=True, network_law=False),
    "fitted switching, network's law": Swapped(net, ctrl, network_mode=False, network_law=True),
    "network, saturations snapped": Swapped(net, ctrl, network_mode=True, network_law=True),
    "DOB-net (continuous)": net.policy, "quantized DOB-net": qnet.policy,
    "DOB + PD with lead (tuned)": make_reference("dob-pd-lead"), "DOB + PD": make_reference("dob-pd"),
    "saturated PD": make_reference("pd"),
}
rows = {}
for name, policy in policies.items():
    t = time.perf_counter()
    res = evaluate(policy, episodes=args.episodes, seed=args.seed, return_trajectories=name == "hybrid controller")
    rows[name] = {**res.summary(), "seconds": time.perf_counter() - t}
    if res.rollout is not None:
        modes = res.rollout["mode"]
        rows[name]["switches_per_episode"] = float((modes[:, 1:] != modes[:, :-1]).sum((1, 2)).double().mean())
        rows[name]["linear_fraction"] = float((modes == LINEAR).double().mean())
    r = rows[name]["regulation_error"]
    print(f"{name}: R {r['mean']:.3f} (median {r['median']:.3f}), reward {rows[name]['reward']['mean']:.1f}", flush=True)
net_R = rows["DOB-net (continuous)"]["regulation_error"]["mean"]
print(f"\n| policy | mean R | median R | mean reward | R / network's |")
print("| --- | ---: | ---: | ---: | ---: |")
for name, s in rows.items():
    print(f"| {name} | {s['regulation_error']['mean']:.3f} | {s['regulation_error']['median']:.3f} | "
          f"{s['reward']['mean']:.1f} | {s['regulation_error']['mean'] / net_R:.2f} |")
print(f"\nfit: {fit_s:.1f} s, validation R per round {[round(x['validation_R'], 3) for x in fit['rounds']]}, "
      f"parameters {ctrl.parameter_count()} against the network's {sum(p.numel() for p in net.policy.parameters())}")
if args.json:
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps({"episodes": args.episodes, "seed": args.seed, "policies": rows,
                                           "fit": fit, "fit_s": fit_s, "parameters": ctrl.parameter_count()},
                                          indent=1))
