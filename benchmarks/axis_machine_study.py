"""A² on the per-axis Moore machine network: its machine, and how well the machine reproduces it.

The machine (:class:`~torchrl_a2.modules.AxisMooreNet`, one per axis, shared by the three) is
measured as ``code_budget_study.py`` measures a quantized DOB-net, per axis:

* R and reward on the 1000 headline episodes (seed 0), beside the continuous DOB-net, DOB+PD and
  the tuned DOB+PD with lead on the same episodes (TorchRL env, ``evaluate``);
* distinct observation, hidden and action codes in 400 recorded episodes (seed 30000), per axis
  (the 1,200 axis-episodes) and jointly (the three axes' tuple at each of the 80,000 steps);
* the Moore machine of the axis-episodes, minimized (states with their lower bound, observation
  groups), its key machine on the x axis of 20 episodes and their cycles (strict and the paper's),
  and the per-axis switching cycles of the same 20 episodes;
* fidelity: the reduced machine run as a policy on every axis (``MachinePolicy``, the recorded
  transition where the (state, code) pair was recorded, else the nearest recorded code by decoded
  value; it never asks the network) on 100 held-out episodes, beside the network on the same
  episodes: step-level action agreement, steps needing a fallback, R; extracted from
  ``--fidelity-episodes`` recorded episodes.

    python benchmarks/axis_machine_study.py --json benchmarks/results/axis_machine_study.json   # shipped machine
    python benchmarks/axis_machine_study.py --checkpoint runs/axis/axis_machine.pt --json /tmp/axis.json
"""
import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from torchrl_a2.core.artifacts import atomic_write_json
from torchrl_a2.explain.extraction import extract_machine
from torchrl_a2.controllers import make_reference
from torchrl_a2.envs import PlatformConfig
from torchrl_a2.evaluation import evaluate
from torchrl_a2.modules import load_axis_machine
from torchrl_a2.core.pretrained import load_pretrained, pretrained_path

torch.set_num_threads(1)
parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--checkpoint", default=None, help="an AxisMooreNet checkpoint (default: the shipped one)")
parser.add_argument("--episodes", type=int, default=400, help="recorded episodes the codes and machine are read from")
parser.add_argument("--fidelity-episodes", type=int, nargs="*", default=[400, 2000, 4000])
parser.add_argument("--policy-episodes", type=int, default=100)
parser.add_argument("--headline-episodes", type=int, default=1000)
parser.add_argument("--key-episodes", type=int, default=20)
parser.add_argument("--json", required=True)
args = parser.parse_args()

platform = PlatformConfig()
checkpoint = args.checkpoint or pretrained_path("axis_machine")
net, payload = load_axis_machine(checkpoint)
net.eval()
out = {"checkpoint": str(args.checkpoint or "shipped axis_machine"), "config": net.config.to_dict(),
       "observation_digits": list(getattr(net.oq, "digits", [])), "recipe": payload.get("recipe")}


def save():
    atomic_write_json(args.json, out)


# --- quality on the headline episodes, beside the references ------------------------------------
quality = {}
for name, policy in (("axis machine", net.policy), ("DOB-net (continuous)", load_pretrained("dobnet").policy),
                     ("DOB+PD with lead (tuned)", make_reference("dob-pd-lead")), ("DOB+PD", make_reference("dob-pd"))):
    with torch.no_grad():
        s = evaluate(policy, platform, episodes=args.headline_episodes, seed=0).summary()
    quality[name] = {"R": s["regulation_error"]["mean"], "median_R": s["regulation_error"]["median"],
                     "reward": s["reward"]["mean"]}
    print(name, json.dumps(quality[name]), flush=True)
out["headline"] = {"episodes": args.headline_episodes, "seed": 0, "policies": quality}
save()


def extraction(episodes: int) -> dict:
    """The extract stage's summary for ``episodes`` recorded episodes (``extract_machine``)."""
    with tempfile.TemporaryDirectory() as folder:
        t0 = time.perf_counter()
        extract_machine(checkpoint, folder, {"episodes": episodes, "key_episodes": args.key_episodes,
                                                  "policy_episodes": args.policy_episodes, "diagram_episodes": 0},
                             progress=False)
        summary = json.loads((Path(folder) / "summary.json").read_text())
    summary["wall_s"] = time.perf_counter() - t0
    return summary


out["fidelity"] = []
for episodes in args.fidelity_episodes:
    s = extraction(episodes)
    if episodes == args.episodes or "machine" not in out:  # the table's machine: the first, or --episodes'
        z = s["sizes"]
        out["machine"] = {
            "episodes": episodes, "axis_episodes": s["axis_episodes"],
            "distinct_codes": {k: {"per_axis": v, "joint": s["distinct_codes_joint"][k]}
                               for k, v in s["distinct_codes"].items()},
            "raw_states": z["raw_states"], "conflicts": z["conflicts"], "reduced_states": z["reduced_states"],
            "state_lower_bound": z["state_lower_bound"], "proven_minimal": z["proven_minimal"],
            "observation_groups": z["observation_groups"], "key_states": len(s["key"]["states"]),
            "key_episodes": s["key"]["episodes"], "cyclic_strict": s["cycles"]["cyclic_episodes"],
            "cyclic_paper": s["cycles"]["paper_cyclic_episodes"], "cyclic_axis": s["cycles"]["axis"]["n_cyclic"],
            "minimize_s": z["minimize_seconds"]}
    entry = {"recorded_episodes": episodes, "reduced_states": s["sizes"]["reduced_states"],
             "state_lower_bound": s["sizes"]["state_lower_bound"], **s["machine_policy"], "wall_s": s["wall_s"]}
    out["fidelity"].append(entry)
    print(json.dumps(entry), flush=True)
    save()
codes = out["machine"]["distinct_codes"]

q = out["headline"]["policies"]
print("\n| policy (1000 episodes, seed 0) | mean R | median R | mean reward |\n| --- | ---: | ---: | ---: |")
for name, s in q.items():
    print(f"| {name} | {s['R']:.3f} | {s['median_R']:.3f} | {s['reward']:.1f} |")
m = out["machine"]
print(f"\ncodes in {m['episodes']} episodes, per axis / joint: hidden {codes['hidden_code']['per_axis']} / "
      f"{codes['hidden_code']['joint']}, observation {codes['observation_code']['per_axis']} / "
      f"{codes['observation_code']['joint']}, action {codes['action_code']['per_axis']} / {codes['action_code']['joint']}")
print(f"reduced states {m['reduced_states']} (lower bound {m['state_lower_bound']}), observation groups "
      f"{m['observation_groups']}, key states {m['key_states']}, cyclic of {m['key_episodes']}: strict "
      f"{m['cyclic_strict']} / paper {m['cyclic_paper']} / per axis {m['cyclic_axis']}")
print("\n| recorded episodes | reduced states (lower bound) | action agreement | steps with a fallback | machine R (net R) | ratio |")
print("| ---: | ---: | ---: | ---: | --- | ---: |")
for f in out["fidelity"]:
    print(f"| {f['recorded_episodes']} | {f['reduced_states']} ({f['state_lower_bound']}) | {f['action_agreement']:.1%} | "
          f"{f['fallback_fraction']:.1%} | {f['R']:.3f} ({f['network_R']:.3f}) | {f['ratio']:.2f}x |")
