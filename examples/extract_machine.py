"""Steps six to nine on the shipped quantized DOB-net: record codes, build the Moore machine network,
minimize it (verified, with a lower bound), keep the key states, find the cyclic switchings, draw them.

    python examples/extract_machine.py --episodes 400 --out runs/extract_machine
"""
import argparse
from pathlib import Path

import torch

from torchrl_a2.analysis import MooreMachine, minimize, record_codes
from torchrl_a2.analysis.diagrams import kmmn_to_dot, render, write_dot
from torchrl_a2.analysis.keymachine import KeyMooreMachine
from torchrl_a2.analysis.switching import analyse_cycles
from torchrl_a2.envs import DisturbedPlatformEnv
from torchrl_a2.explain.extraction import recorded_steps, tree_warning
from torchrl_a2.core.pretrained import load_pretrained

parser = argparse.ArgumentParser()
parser.add_argument("--episodes", type=int, default=400, help="recorded episodes (paper: 400)")
parser.add_argument("--key-episodes", type=int, default=20, help="episodes studied for key states (paper: 20)")
parser.add_argument("--threshold", type=float, default=0.85, help="attention fraction of a key state (paper: 85%)")
parser.add_argument("--out", default="runs/extract_machine", help="directory the diagrams go to")
args = parser.parse_args()
torch.set_num_threads(1)
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)

# 1. Record observation, hidden and action codes of the fully quantized net ([episodes, 200] TensorDict).
qnet = load_pretrained("quantized")
data = record_codes(qnet.policy, DisturbedPlatformEnv(args.episodes), seed=30000, max_steps=200)

# 2. The Moore machine network: unique codes, each state's action, observed transitions.
mmn = MooreMachine.from_rollouts(data, on_conflict="majority")
print(mmn.summary())

# 3. Minimization: a closed cover that reproduces every recorded transition and action, with a lower bound.
reduced = minimize(mmn, time_limit=20.0)
print(f"states {mmn.n_states} -> {reduced.n_states} (lower bound {reduced.lower_bound}, "
      f"proven minimal: {reduced.proven_minimal}); observations {mmn.n_observations} -> {reduced.n_observations}")
print("verified on the data:", bool(reduced.verify(data)))
# A machine whose states are not revisited (more raw states than half the recorded steps) only replays
# the recording: it is said here, with what it means and what to do.
warning = tree_warning(mmn.n_states, recorded_steps(mmn), reduced.n_states)
if warning:
    print("warning:", warning)

# 4. Key states: visited by >= 85% of the first 20 episodes; relay states in between are skipped.
key = KeyMooreMachine.from_machine(reduced, episodes=args.key_episodes, threshold=args.threshold)
print(key.key_state_table(markdown=True))
print("key states per threshold:", key.threshold_sweep([0.5, 0.7, 0.85, 1.0]))

# 5. Cyclic switchings between key states.
cycles = analyse_cycles(key)
print(cycles.summary())

# 6. The KMMN as a Graphviz diagram.
dot = kmmn_to_dot(key, title="KMMN")
write_dot(dot, out / "kmmn.dot")
try:
    print("wrote", render(dot, out / "kmmn.svg"))
except RuntimeError as err:  # Graphviz missing: the DOT file is still there
    print(err)
