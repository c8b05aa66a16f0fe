"""Quantization quality on 1000 fixed-seed episodes, every net on the same episodes, and the AQ
code-width study of the paper (3, 4, 5).

    python benchmarks/bench_quantization.py --quantize-dir runs/paper/quantize --episodes 1000 \
        --widths 3 4 5 --finetune 5 --json benchmarks/results/quantization.json

``--quantize-dir`` is the output of ``torchrl-a2 quantize`` (its OQ, AQ, finetuned net and HQs); without
it the shipped quantized net is measured and the width study is skipped.
"""
import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from torchrl_a2.core.checkpoint import atomic_write_json
from torchrl_a2.evaluation import evaluate
from torchrl_a2.modules import load_dobnet
from torchrl_a2.presets import load_preset
from torchrl_a2.core.pretrained import pretrained_path
from torchrl_a2.modules.quantized import QuantizedDOBNet, load_quantized
from torchrl_a2.training import ImitationConfig, imitate
from torchrl_a2.training.qbn import collect_rollout_data
from torchrl_a2.modules import load_quantizer
from torchrl_a2.training.quantize import QuantizeConfig, make_action_quantizer, train_qbn


def summary(policy, episodes, seed):
    s = evaluate(policy, episodes=episodes, seed=seed).summary()
    return {"R": s["regulation_error"]["mean"], "R_median": s["regulation_error"]["median"],
            "reward": s["reward"]["mean"], "reward_median": s["reward"]["median"]}


def distinct_codes(qnet, episodes=400, seed=30000):
    res = evaluate(qnet.policy, episodes=episodes, seed=seed, return_trajectories=True)
    return {k: int(torch.unique(res.rollout[k].flatten(0, 1), dim=0).shape[0])
            for k in ("observation_code", "hidden_code", "action_code")}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--quantize-dir")
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--widths", type=int, nargs="*", default=[3, 4, 5])
    p.add_argument("--finetune", type=int, default=0, help="imitation rounds per AQ width (0: inserted as-is only)")
    p.add_argument("--skip-nets", action="store_true", help="only the AQ width study (oq.pt of --quantize-dir, --source net)")
    p.add_argument("--source", help="the DOB-net checkpoint quantized (with --skip-nets)")
    p.add_argument("--preset", default="paper", help="the quantize recipe of the width study's AQs (with --skip-nets; "
                   "otherwise the run's own recipe)")
    p.add_argument("--json")
    a = p.parse_args()
    torch.set_num_threads(1)
    rows, t0 = {}, time.perf_counter()
    if a.quantize_dir and a.skip_nets:
        q = Path(a.quantize_dir)
        payload = {"source_checkpoint": a.source, "recipe": load_preset(a.preset)["quantize"]}
        net, _ = load_dobnet(payload["source_checkpoint"])
        rows["continuous"] = summary(net.policy, a.episodes, a.seed)
        full = None
    elif a.quantize_dir:
        q = Path(a.quantize_dir)
        full, payload = load_quantized(q / "quantized_dobnet.pt")
        net, _ = load_dobnet(payload["source_checkpoint"])
        oq, aq = load_quantizer(q / "oq.pt")[0], load_quantizer(q / "aq.pt")[0]
        finetuned, _ = load_quantized(q / "finetuned_oq_aq.pt")
        rows["continuous"] = summary(net.policy, a.episodes, a.seed)
        rows["OQ only, inserted"] = summary(QuantizedDOBNet(net, oq, None).policy, a.episodes, a.seed)
        rows["AQ only, inserted"] = summary(QuantizedDOBNet(net, None, aq).policy, a.episodes, a.seed)
        rows["OQ+AQ inserted (before finetuning)"] = summary(QuantizedDOBNet(net, oq, aq).policy, a.episodes, a.seed)
        rows["OQ+AQ finetuned"] = summary(finetuned.policy, a.episodes, a.seed)
        # runs made before the fitted HQ recorded hidden_loss and trained the two QBN HQs
        for kind in payload["recipe"].get("hidden_quantizers", ["recursive", "mse"]):
            hq = load_quantizer(q / f"hq_{kind}.pt")[0]
            label = "balanced ternary" if kind == "balanced_ternary" else f"QBN, {kind} loss"
            rows[f"HQ ({label}) inserted as-is"] = summary(finetuned.with_hidden(hq).policy, a.episodes, a.seed)
        rows["fully quantized (shipped)"] = summary(full.policy, a.episodes, a.seed)
    else:
        full, payload = load_quantized(pretrained_path("quantized"))
        net, _ = load_dobnet(pretrained_path("dobnet"))
        rows["continuous"] = summary(net.policy, a.episodes, a.seed)
        rows["OQ+AQ (shipped, finetuned)"] = summary(full.with_hidden(None).policy, a.episodes, a.seed)
        rows["full (shipped)"] = summary(full.policy, a.episodes, a.seed)
    c = rows["continuous"]
    print("| net | mean R | R vs continuous | mean reward | reward vs continuous |\n| --- | ---: | ---: | ---: | ---: |")
    for name, r in rows.items():
        print(f"| {name} | {r['R']:.3f} | {100 * (r['R'] / c['R'] - 1):+.1f}% | {r['reward']:.1f} "
              f"| {100 * (r['reward'] / c['reward'] - 1):+.1f}% cost |")
    codes = distinct_codes(full) if full is not None else {}
    print("distinct codes in 400 episodes:", codes)
    widths = {}
    if a.quantize_dir and a.widths:
        cfg = QuantizeConfig.from_dict(payload["recipe"])  # the AQ recipe of the run, at each code width
        data = collect_rollout_data(net.policy, cfg.collect_episodes, cfg.collect_seed, keys=("action",))
        for e in a.widths:
            aq_e = make_action_quantizer(cfg, e)
            mse = train_qbn(aq_e, data, "action", cfg, seed=cfg.seed, progress=False,
                            refine_rounds=cfg.action_refine_rounds)
            base, _ = load_dobnet(payload["source_checkpoint"])
            teacher, _ = load_dobnet(payload["source_checkpoint"])
            qn = QuantizedDOBNet(base, load_quantizer(q / "oq.pt")[0], aq_e)
            row = {"code_width": e, "actions": 3 ** e, "train_mse": mse, "inserted": summary(qn.policy, a.episodes, a.seed)}
            if a.finetune:
                with tempfile.TemporaryDirectory() as d:
                    # the quantize recipe's step three, with --finetune rounds
                    stages = cfg.finetune
                    first = stages[0] if isinstance(stages, list) else stages
                    recipe = {k: v for k, v in first.items() if k != "method"}
                    recipe.update(rounds=a.finetune, eval_every=a.finetune)
                    imitate(qn, teacher, d, ImitationConfig(**recipe), logger=None, progress=False, name="finetune")
                row["finetuned"] = summary(qn.policy, a.episodes, a.seed)
            widths[e] = row
        print("\n| AQ code width | actions | train MSE | R inserted | reward inserted |"
              + (" R finetuned | reward finetuned |" if a.finetune else "")
              + "\n| ---: | ---: | ---: | ---: | ---: |" + (" ---: | ---: |" if a.finetune else ""))
        for e, r in widths.items():
            line = f"| {e} | {r['actions']} | {r['train_mse']:.4f} | {r['inserted']['R']:.3f} | {r['inserted']['reward']:.1f} |"
            if a.finetune:
                line += f" {r['finetuned']['R']:.3f} | {r['finetuned']['reward']:.1f} |"
            print(line)
    out = {"episodes": a.episodes, "seed": a.seed, "nets": rows, "distinct_codes_400": codes, "aq_widths": widths,
           "seconds": time.perf_counter() - t0}
    if a.json:
        atomic_write_json(a.json, out)
    print(json.dumps({"seconds": out["seconds"]}))


if __name__ == "__main__":
    main()
