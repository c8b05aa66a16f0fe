"""The hybrid controller whose switching is the machine extracted from a `HybridMooreNet`, on 1000 episodes.

Extracts the machine as the pipeline does (`torchrl_a2.explain.hybrid.extract_hybrid_machine`: 400
recorded episodes of seed 30000, completed by asking the net, minimized exactly), then runs, on the
same 1000 episodes of each ``--seeds`` (0: the README's headline episodes; 50000: seeds of our own
used nowhere in fitting or selection), the machine-driven hybrid controller, the net itself, the
DOB-net, DOB+PD and DOB+PD with lead. Fidelity (agreement with the net, fallback, the DOB-net's
regime) is measured on the 1000 episodes of each seed too.

    python benchmarks/hybrid_machine.py --checkpoint runs/hybrid8m3t/hybrid_machine.pt --json benchmarks/results/hybrid_machine.json
"""
import argparse
import json
import time
from pathlib import Path

import torch

from torchrl_a2.controllers import make_reference
from torchrl_a2.evaluation import evaluate
from torchrl_a2.explain.hybrid import HybridExtractConfig, extract_hybrid_machine, hybrid_fidelity
from torchrl_a2.modules import load_hybrid_machine
from torchrl_a2.core.pretrained import load_pretrained

torch.set_num_threads(1)
parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--checkpoint", default=None, help="a HybridMooreNet checkpoint (default: the shipped one)")
parser.add_argument("--episodes", type=int, default=1000)
parser.add_argument("--seeds", type=int, nargs="+", default=[0, 50_000])
parser.add_argument("--json", default=None)
args = parser.parse_args()

net = load_hybrid_machine(args.checkpoint)[0] if args.checkpoint else load_pretrained("hybrid_machine")
dobnet = load_pretrained("dobnet")
t = time.perf_counter()
ext = extract_hybrid_machine(net, dobnet, HybridExtractConfig())
extract_s = time.perf_counter() - t
machine = {"reduced_states": int(ext["reduced"].n_states), "proven_minimal": bool(ext["reduced"].proven_minimal),
           "key_states_per_axis": [len(k.key_states) for k in ext["key_machines"]],
           "cyclic_per_axis": [int(c.n_cyclic) for c in ext["cycles"]], "completion": ext["completion"],
           "fidelity_200": ext["fidelity"], "timing": ext["timing"], "extract_s": extract_s}
print(json.dumps({k: v for k, v in machine.items() if k != "fidelity_200"}), flush=True)
ctrl = ext["controller"]
policies = {"DOB-net (continuous)": dobnet.policy, "DOB + PD with lead (tuned)": make_reference("dob-pd-lead"),
            "DOB + PD": make_reference("dob-pd")}
rows = {}
for seed in args.seeds:
    t = time.perf_counter()
    fid = hybrid_fidelity(ctrl, net, dobnet, args.episodes, seed)
    fid.pop("rollout")
    rows[seed] = {"fidelity": fid, "fidelity_s": time.perf_counter() - t}
    for name, policy in policies.items():
        rows[seed][name] = evaluate(policy, episodes=args.episodes, seed=seed).summary()
    r = {n: rows[seed][n]["regulation_error"]["mean"] for n in policies}
    lead = r["DOB + PD with lead (tuned)"]
    print(f"seed {seed}: hybrid (machine switching) R {fid['R']:.3f}, net {fid['net_R']:.3f}, DOB-net "
          f"{fid['dobnet_R']:.3f}, lead {lead:.3f}, DOB+PD {r['DOB + PD']:.3f}; {1 - fid['R'] / lead:+.1%} vs lead; "
          f"agreement {fid['net_agreement']['share']:.4f}, fallback {fid['fallback']['share']:.4f}, regime "
          f"{fid['regime_agreement_on_dobnet_rollouts']['share']:.4f} (DOB-net's loop) / "
          f"{fid['regime_agreement_on_hybrid_loop']['share']:.4f} (hybrid's loop)", flush=True)
if args.json:
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps({"checkpoint": args.checkpoint, "episodes": args.episodes,
                                           "machine": machine, "seeds": rows}, indent=1))
