"""How precise HQ must be: the step-three net with noise, or each HQ, inside its recurrence.

    python benchmarks/hq_sensitivity.py --quantize-dir runs/paper/quantize --episodes 1000 \
        --json benchmarks/results/hq_sensitivity.json

The OQ + AQ net after step three (``finetuned_oq_aq.pt``) runs the differentiable closed loop
(``closed_loop_norms``, the dynamics of the env) on fixed-seed episodes, its GRU state replaced
at every step by (a) the state plus Gaussian noise of a given std, (b) a BalancedTernaryQuantizer fitted
to the net's closed-loop states at several code widths, (c) the run's trained HQs. The rows give
mean R over t = 150..200 and the MSE of each replacement on the fitted states, all on
``evaluate``'s episodes (its first chunk: up to 1000 episodes).
"""
import argparse
import json
import time
from pathlib import Path

import torch
from torch import nn

from torchrl_a2.core.checkpoint import atomic_write_json
from torchrl_a2.envs import PlatformConfig
from torchrl_a2.evaluation import evaluation_episodes
from torchrl_a2.modules import BalancedTernaryQuantizer
from torchrl_a2.modules.quantized import load_quantized
from torchrl_a2.training.backprop import closed_loop_norms
from torchrl_a2.modules import load_quantizer
from torchrl_a2.training.quantize import closed_loop_hidden


class GaussianNoise(nn.Module):
    """Adds noise of std ``std`` (HQ's call signature: returns ``(state, None)``)."""

    def __init__(self, std: float):
        super().__init__()
        self.std = std

    def forward(self, x):
        return x + self.std * torch.randn_like(x), None


def regulation(qnet, episodes: int, seed: int, platform: PlatformConfig) -> dict:
    env = evaluation_episodes(episodes, seed, platform)
    td = env.reset()
    with torch.no_grad():
        norms = closed_loop_norms(lambda o, p, s: qnet.step(o, p, s), td["observation"], env.disturbance_params, platform)
    return {"R": norms[:, 150:201].max(1).values.mean().item(), "reward": -norms[:, 1:].sum(1).mean().item()}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--quantize-dir", required=True)
    p.add_argument("--episodes", type=int, default=1000, help="at most 1000: evaluate's first chunk")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise", type=float, nargs="*", default=[0.003, 0.01, 0.02, 0.05])
    p.add_argument("--widths", type=int, nargs="*", default=[128, 256, 384, 512, 640, 768])
    p.add_argument("--json")
    a = p.parse_args()
    if not 1 <= a.episodes <= 1000:
        p.error(f"--episodes must be in [1, 1000] (the episodes of evaluate's first chunk), got {a.episodes}")
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    q = Path(a.quantize_dir)
    platform = PlatformConfig()
    net, _ = load_quantized(q / "finetuned_oq_aq.pt")
    states = closed_loop_hidden(net, 300, 20001, platform)  # the fit data (episodes apart from the evaluation's)
    rows = {"no HQ": {**regulation(net, a.episodes, a.seed, platform), "mse": 0.0}}
    for std in a.noise:
        torch.manual_seed(a.seed)
        rows[f"Gaussian noise, std {std}"] = {**regulation(net.with_hidden(GaussianNoise(std)), a.episodes, a.seed,
                                                           platform), "mse": std ** 2}
    for width in a.widths:
        hq = BalancedTernaryQuantizer.fit(states, width, "hidden")
        with torch.no_grad():
            mse = (hq(states)[0] - states).pow(2).mean().item()
        rows[f"balanced ternary, {width} digits ({len(hq.digits)} axes kept)"] = {
            **regulation(net.with_hidden(hq), a.episodes, a.seed, platform), "mse": mse}
    for path in sorted(q.glob("hq_*.pt")):
        hq = load_quantizer(path)[0]
        with torch.no_grad():
            mse = (hq(states)[0] - states).pow(2).mean().item()
        rows[f"{path.name} ({type(hq).__name__}, code {hq.code_width})"] = {
            **regulation(net.with_hidden(hq), a.episodes, a.seed, platform), "mse": mse}
    print("| GRU state replaced by | MSE on the net's states | mean R | mean reward |\n| --- | ---: | ---: | ---: |")
    for name, r in rows.items():
        print(f"| {name} | {r['mse']:.2e} | {r['R']:.3f} | {r['reward']:.1f} |")
    out = {"episodes": a.episodes, "seed": a.seed, "rows": rows, "seconds": time.perf_counter() - t0}
    if a.json:
        atomic_write_json(a.json, out)
    print(json.dumps({"seconds": out["seconds"]}))


if __name__ == "__main__":
    main()
