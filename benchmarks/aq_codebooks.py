"""What 81 action vectors cost the closed loop, and what AQ's Lloyd rounds recover.

    python benchmarks/aq_codebooks.py --episodes 1000 --json benchmarks/results/aq_codebooks.json

Every row runs on the same fixed-seed episodes. Two controllers have their action replaced by the
nearest vector of a codebook at every step: the continuous DOB-net and the privileged teacher
(which replans every step, so it shows what a codebook costs a controller that corrects for it).
Codebooks: uniform grids of 3, 4 and 5 levels per axis, k-means on the DOB-net's actions (81
centroids), and the decoded codes of AQs trained by the quantize recipe with and without
``refine_codebook``. The last rows insert those AQs as they are (their encoder picks the code).
"""
import argparse
import itertools
import json
import time

import torch
from tensordict.nn import TensorDictModuleBase

from torchrl_a2.core.checkpoint import atomic_write_json
from torchrl_a2.evaluation import evaluate
from torchrl_a2.modules import load_dobnet
from torchrl_a2.presets import load_preset
from torchrl_a2.core.pretrained import pretrained_path
from torchrl_a2.modules.quantized import QuantizedDOBNet
from torchrl_a2.training.qbn import collect_rollout_data, ternary_codes
from torchrl_a2.training.quantize import QuantizeConfig, make_action_quantizer, train_qbn
from torchrl_a2.controllers.teacher import TeacherPolicy


class NearestAction(TensorDictModuleBase):
    """Runs ``policy`` and replaces its action by the nearest row of ``codebook`` [K, 3]."""

    def __init__(self, policy, codebook: torch.Tensor):
        super().__init__()
        self.policy, self.codebook = policy, codebook
        self.in_keys, self.out_keys = policy.in_keys, policy.out_keys

    def forward(self, tensordict):
        tensordict = self.policy(tensordict)
        action = tensordict["action"]
        tensordict.set("action", self.codebook[torch.cdist(action, self.codebook).argmin(-1)])
        return tensordict


def grid(levels: int, bound: float = 2.0) -> torch.Tensor:
    axis = torch.linspace(-bound, bound, levels).tolist()
    return torch.tensor(list(itertools.product(axis, repeat=3)))


def kmeans(x: torch.Tensor, k: int, iterations: int = 100, seed: int = 0) -> torch.Tensor:
    centres = x[torch.randperm(len(x), generator=torch.Generator().manual_seed(seed))[:k]].clone()
    for _ in range(iterations):
        cell = torch.cdist(x, centres).argmin(-1)
        for j in range(k):
            if (cell == j).any():
                centres[j] = x[cell == j].mean(0)
    return centres


def decoded_codes(aq) -> torch.Tensor:
    with torch.no_grad():
        return aq.decode(ternary_codes(aq.code_width))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json")
    a = p.parse_args()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    net, _ = load_dobnet(pretrained_path("dobnet"))
    cfg = QuantizeConfig.from_dict(load_preset("paper")["quantize"])
    data = collect_rollout_data(net.policy, cfg.collect_episodes, cfg.collect_seed, keys=("action",))
    actions = data[:]["action"]
    aqs, mse = {}, {}
    for refined in (False, True):
        aq = make_action_quantizer(cfg)
        name = "AQ, Lloyd rounds" if refined else "AQ, straight-through only"
        mse[name] = train_qbn(aq, data, "action", cfg, seed=cfg.seed, progress=False,
                              refine_rounds=cfg.action_refine_rounds if refined else 0)
        aqs[name] = aq
    books = {"grid 3 levels (27)": grid(3), "grid 4 levels (64)": grid(4), "grid 5 levels (125)": grid(5),
             "k-means (81)": kmeans(actions, 81), **{name: decoded_codes(aq) for name, aq in aqs.items()}}
    for name, book in books.items():
        if name not in mse:
            mse[name] = (actions - book[torch.cdist(actions, book).argmin(-1)]).pow(2).mean().item()

    def row(result):
        return {"R": result.regulation_error.mean().item(), "reward": result.reward.mean().item()}

    rows = {"DOB-net": row(evaluate(net.policy, episodes=a.episodes, seed=a.seed)),
            "teacher": row(evaluate(lambda env: TeacherPolicy(env), episodes=a.episodes, seed=a.seed))}
    for name, book in books.items():
        rows[f"DOB-net, nearest of {name}"] = row(evaluate(NearestAction(net.policy, book), episodes=a.episodes,
                                                            seed=a.seed))
        rows[f"teacher, nearest of {name}"] = row(evaluate(lambda env, b=book: NearestAction(TeacherPolicy(env), b),
                                                           episodes=a.episodes, seed=a.seed))
    for name, aq in aqs.items():
        rows[f"DOB-net, {name} inserted"] = row(evaluate(QuantizedDOBNet(net, None, aq).policy,
                                                          episodes=a.episodes, seed=a.seed))
    print("| codebook | MSE on the DOB-net's actions |\n| --- | ---: |")
    for name, value in mse.items():
        print(f"| {name} | {value:.4f} |")
    print("\n| controller | mean R | mean reward |\n| --- | ---: | ---: |")
    for name, r in rows.items():
        print(f"| {name} | {r['R']:.3f} | {r['reward']:.1f} |")
    out = {"episodes": a.episodes, "seed": a.seed, "codebook_mse": mse, "rows": rows,
           "seconds": time.perf_counter() - t0}
    if a.json:
        atomic_write_json(a.json, out)
    print(json.dumps({"seconds": out["seconds"]}))


if __name__ == "__main__":
    main()
