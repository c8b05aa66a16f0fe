"""The code-budget trade-off: quality against machine size and fidelity, one row per quantized net.

Each rung is a quantized DOB-net checkpoint (``name=path``; ``shipped-quantized`` names the shipped
near-lossless one, ``shipped-coarse`` the shipped coarse one, OQ 12 and HQ 24 units). For each, on the same episodes:

* R and reward of the quantized net on ``--episodes`` (1000) episodes of seed 0;
* the extraction stage on ``--record-episodes`` (400) recorded episodes: distinct hidden,
  observation and action codes, reduced states with their lower bound, observation groups, key
  states, cyclic episodes of 20 by the three definitions (strict, paper, per axis), and the
  fidelity of the reduced machine run as a policy on 100 held-out episodes (seeds disjoint from
  the recorded ones): action agreement, fallback fraction, machine R against the network's;
* ``--fidelity-episodes`` (e.g. ``400 2000 4000``) re-extracts from more recorded episodes and
  measures the fidelity again, for the rungs named in ``--fidelity-rungs``;
* wall time of each part.

Train a rung with ``python benchmarks/train_explainable.py --observation-code O --hidden-code H``.

    python benchmarks/code_budget_study.py --rung shipped-quantized --rung coarse_16_32=runs/c16/explainable_dobnet.pt \\
        --json benchmarks/results/code_budget_study.json --plot docs/figures/code_budget_study.png
"""
import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from torchrl_a2.core.artifacts import atomic_write_text
from torchrl_a2.controllers import make_reference
from torchrl_a2.envs import PlatformConfig
from torchrl_a2.evaluation import evaluate
from torchrl_a2.explain.extraction import extract_machine
from torchrl_a2.core.pretrained import pretrained_path
from torchrl_a2.modules.quantized import load_quantized

torch.set_num_threads(1)
parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--rung", action="append", required=True, help="name=checkpoint, or a shipped name")
parser.add_argument("--episodes", type=int, default=1000)
parser.add_argument("--record-episodes", type=int, default=400)
parser.add_argument("--fidelity-episodes", type=int, nargs="*", default=[])
parser.add_argument("--fidelity-rungs", nargs="*", default=[])
parser.add_argument("--json", required=True)
parser.add_argument("--plot", default=None)
args = parser.parse_args()

SHIPPED = {"shipped-quantized": "quantized", "shipped-coarse": "coarse"}


def checkpoint_of(spec: str) -> tuple[str, Path]:
    if spec in SHIPPED:
        return spec, pretrained_path(SHIPPED[spec])
    name, _, path = spec.partition("=")
    if not path:
        raise SystemExit(f"--rung {spec!r}: expected name=checkpoint or one of {sorted(SHIPPED)}")
    return name, Path(path)


def extraction(path: Path, episodes: int) -> tuple[dict, float]:
    t = time.perf_counter()
    with tempfile.TemporaryDirectory() as out:
        extract_machine(path, out, {"episodes": episodes, "key_episodes": 20, "diagram_episodes": 0}, progress=False)
        summary = json.loads((Path(out) / "summary.json").read_text())
    return summary, time.perf_counter() - t


def growth_entry(fidelity: dict, reduced_states: int, seconds: float) -> dict:
    """One recorded-data size of a rung's fidelity growth."""
    return {**{k: fidelity[k] for k in ("action_agreement", "fallback_fraction", "R", "network_R", "fallback")},
            "reduced_states": reduced_states, "extract_s": seconds}


def save() -> None:
    """After every measurement, atomically: an interrupted study resumes where it stopped."""
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.json, json.dumps({"rungs": results, "references": references}, indent=1))


stored = json.loads(Path(args.json).read_text()) if Path(args.json).exists() else {}
results = stored.get("rungs", {})
references = stored.get("references") or {
    name: evaluate(make_reference(name), PlatformConfig(), episodes=args.episodes, seed=0).summary()["regulation_error"]["mean"]
    for name in ("dob-pd", "dob-pd-lead")}
for spec in args.rung:
    name, path = checkpoint_of(spec)
    qnet, _ = load_quantized(path)
    row = results.setdefault(name, {})
    row.update(checkpoint=str(path), observation_code=qnet.oq.code_width, hidden_code=qnet.hq.code_width,
               action_code=qnet.aq.code_width, observation_kind=qnet.oq.kind, hidden_kind=qnet.hq.kind)
    if "R" not in row:
        t = time.perf_counter()
        s = evaluate(qnet.policy, PlatformConfig(), episodes=args.episodes, seed=0).summary()
        row.update(R=s["regulation_error"]["mean"], reward=s["reward"]["mean"], episodes=args.episodes,
                   evaluate_s=time.perf_counter() - t)
        save()
    if "machine" not in row:
        summary, seconds = extraction(path, args.record_episodes)
        cycles, sizes, mp = summary["cycles"], summary["sizes"], summary["machine_policy"]
        row["machine"] = {
            "recorded_episodes": args.record_episodes, "distinct_codes": summary["distinct_codes"],
            "reduced_states": sizes["reduced_states"], "state_lower_bound": sizes["state_lower_bound"],
            "observation_groups": sizes["observation_groups"], "key_states": len(summary["key"]["states"]),
            "cyclic_strict": cycles["cyclic_episodes"], "cyclic_paper": cycles["paper_cyclic_episodes"],
            "cyclic_axis": cycles["axis"]["n_cyclic"], "cyclic_of": cycles["episodes"],
            "fidelity": {k: mp[k] for k in ("action_agreement", "fallback_fraction", "R", "network_R", "reward",
                                             "network_reward", "episodes", "fallback")},
            "extract_s": seconds}
        save()
    if name in args.fidelity_rungs:
        growth = row.setdefault("fidelity_growth", {})
        for n in args.fidelity_episodes:
            if str(n) not in growth and n == row["machine"]["recorded_episodes"]:  # the row's own extraction
                m = row["machine"]
                growth[str(n)] = growth_entry(m["fidelity"], m["reduced_states"], m["extract_s"])
            if str(n) not in growth:
                summary, seconds = extraction(path, n)
                growth[str(n)] = growth_entry(summary["machine_policy"], summary["sizes"]["reduced_states"], seconds)
                save()
    save()
    print(name, json.dumps({k: row[k] for k in ("R", "reward")}), json.dumps(row["machine"]["fidelity"]))

print("References on the same episodes: " + ", ".join(f"{k} R {v:.3f}" for k, v in references.items()))
print("| rung | OQ / HQ units | R | reward | distinct hidden / obs / action codes | reduced states (lower bound) "
      "| obs groups | key states | cyclic of 20: strict / paper / axis | agreement | fallback | machine R / net R |")
print("| --- | --- | ---: | ---: | --- | --- | ---: | ---: | --- | ---: | ---: | --- |")
for name, row in results.items():
    m = row["machine"]
    c, f = m["distinct_codes"], m["fidelity"]
    print(f"| {name} | {row['observation_code']} / {row['hidden_code']} | {row['R']:.3f} | {row['reward']:.1f} | "
          f"{c['hidden_code']} / {c['observation_code']} / {c['action_code']} | {m['reduced_states']} "
          f"({m['state_lower_bound']}) | {m['observation_groups']} | {m['key_states']} | {m['cyclic_strict']} / "
          f"{m['cyclic_paper']} / {m['cyclic_axis']} | {f['action_agreement']:.1%} | {f['fallback_fraction']:.1%} | "
          f"{f['R']:.2f} / {f['network_R']:.2f} |")
print("| rung | recorded episodes | reduced states | agreement | fallback | machine R / net R | extraction s |")
print("| --- | ---: | ---: | ---: | ---: | --- | ---: |")
for name, row in results.items():
    for n, g in sorted(row.get("fidelity_growth", {}).items(), key=lambda item: int(item[0])):
        print(f"| {name} | {n} | {g['reduced_states']} | {g['action_agreement']:.1%} | {g['fallback_fraction']:.1%} | "
              f"{g['R']:.2f} / {g['network_R']:.2f} ({g['R'] / g['network_R']:.2f}x) | {g['extract_s']:.0f} |")

if args.plot:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 3.4))
    ax1, ax2 = fig.subplots(1, 2)
    for name, row in results.items():
        m = row["machine"]
        ax1.scatter(m["reduced_states"], row["R"], label=name)
        ax2.scatter(m["fidelity"]["action_agreement"], row["R"], label=name)
    ax1.set_xscale("log")
    ax1.set_xlabel("reduced machine states")
    ax2.set_xlabel("machine-network action agreement (held-out episodes)")
    for ax in (ax1, ax2):
        ax.set_ylabel("R of the quantized net (1000 episodes)")
        for ref, value in references.items():
            ax.axhline(value, color="grey", ls="--", lw=1)
            ax.text(ax.get_xlim()[0], value, f" {ref}", fontsize=7, va="bottom")
        ax.grid(alpha=0.3)
    ax2.legend(fontsize=7)
    fig.savefig(args.plot, dpi=110, bbox_inches="tight")
