"""What buys strength and what costs legibility: hybrid machine networks of several recipes, side by side.

For each ``NAME=CHECKPOINT`` (a `HybridMooreNet`): the net's R on 1000 episodes of seed 0, its machine
extracted as the pipeline does (400 episodes of seed 30000, completed and minimized exactly), the
key states per axis, and on 200 held-out episodes (seed 30001) the machine-driven hybrid's R, its
agreement with the net, its fallback and its agreement with the DOB-net's regime; also the validation
history of the run that trained it (``hybrid_imitation_state.pt`` beside the checkpoint, if there).

    python benchmarks/hybrid_machine_tradeoff.py --json benchmarks/results/hybrid_machine_tradeoff.json \\
        "8 units, imitation=runs/hybrid8/hybrid_machine.pt" "8 units, + task loss=runs/hybrid8t/hybrid_machine.pt"
"""
import argparse
import json
from pathlib import Path

import torch

from torchrl_a2.evaluation import evaluate
from torchrl_a2.explain.hybrid import HybridExtractConfig, extract_hybrid_machine
from torchrl_a2.modules import load_hybrid_machine
from torchrl_a2.core.pretrained import load_pretrained

torch.set_num_threads(1)
parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("runs", nargs="+", help="NAME=CHECKPOINT")
parser.add_argument("--json", default=None)
args = parser.parse_args()

dobnet, rows = load_pretrained("dobnet"), {}
for spec in args.runs:
    name, _, path = spec.partition("=")
    net, payload = load_hybrid_machine(path)
    ext = extract_hybrid_machine(net, dobnet, HybridExtractConfig(), progress=False)
    f = ext["fidelity"]
    state = Path(path).parent / "hybrid_imitation_state.pt"
    history = ([(h["iteration"], h["eval_R"]) for h in torch.load(state, weights_only=True)["history"]]
               if state.exists() else None)
    rows[name] = {"checkpoint": path, "state_units": net.state_units, "observation_digits": net.observation_code_width,
                  "net_R_1000": float(evaluate(net.policy, episodes=1000, seed=0).regulation_error.mean()),
                  "reduced_states": int(ext["reduced"].n_states),
                  "key_states_per_axis": [len(k.key_states) for k in ext["key_machines"]],
                  "paper_cyclic_per_axis": [int(c.n_recurrent) for c in ext["cycles"]],
                  "hybrid_R_200": f["R"], "agreement": f["net_agreement"]["share"], "fallback": f["fallback"]["share"],
                  "regime_agreement": f["regime_agreement_on_dobnet_rollouts"]["share"],
                  "recipe": payload.get("recipe"), "validation_history": history}
    r = rows[name]
    print(f"| {name} | {r['state_units']} / {r['observation_digits']} | {r['net_R_1000']:.3f} | {r['reduced_states']} | "
          f"{'/'.join(map(str, r['key_states_per_axis']))} | {r['agreement']:.2%} | {r['fallback']:.2%} | "
          f"{r['regime_agreement']:.1%} | {r['hybrid_R_200']:.3f} | {'/'.join(map(str, r['paper_cyclic_per_axis']))} |",
          flush=True)
if args.json:
    Path(args.json).write_text(json.dumps(rows, indent=1))
