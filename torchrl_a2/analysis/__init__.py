"""Automaton extraction from recorded codes (A² steps 6-9). Imports no training code.

From rollouts of a quantized recurrent policy (a TensorDict ``[E, T]`` of
``observation_code``, ``hidden_code``, ``action_code``):

- :class:`MachineGraph` — the read-only interface of both machines below (states, actions,
  edges, initial states, per-episode paths), which the rest reads them through;
- :class:`MooreMachine` — the recorded machine (raw codes indexed, transitions as seen);
- :func:`minimize` -> :class:`ReducedMooreMachine` — a closed cover with proven bounds,
  state and observation groups, ``verify(data)``;
- :class:`KeyMooreMachine` — key states by attention, transitions through relay states;
- :mod:`~torchrl_a2.analysis.switching` — converged and recurring cycles of key states;
- :mod:`~torchrl_a2.analysis.diagrams` — DOT / SVG / PNG, networkx;
- :func:`record_codes` — the codes of any quantized TorchRL policy in an env, as the above read them
  (it runs an env: :mod:`torchrl_a2.explain.recording`; the name here is a lazy alias);
- :class:`MachinePolicy` — the reduced machine run as a TorchRL policy (it lives with the
  explanation machinery, :mod:`torchrl_a2.explain.machine_policy`; the name here is a lazy alias);
- :func:`save_machine` / :func:`load_machine` — every machine's JSON file (:mod:`~torchrl_a2.analysis.io`);
- :func:`synthetic_machine_data` — planted machines for tests and benchmarks.

Examples:
    >>> from torchrl_a2.analysis import MooreMachine, minimize, synthetic_machine_data
    >>> synth = synthetic_machine_data(n_states=8, n_actions=5, n_episodes=40, n_steps=40, seed=3)
    >>> reduced = minimize(MooreMachine.from_rollouts(synth.data))
    >>> reduced.n_states, reduced.proven_minimal, reduced.verify(synth.data).ok
    (8, True, True)
"""
from torchrl_a2._lazy import lazy_exports

from .machine import Edges, MachineGraph
from .moore import Conflict, MooreMachine
from .reduced import ReducedMooreMachine, VerificationReport
from .minimize import minimize
from .minimize import closed_partition_is_valid, incompatible_pairs, state_lower_bound  # noqa: F401 - building blocks
from .synthetic import SyntheticMachine, synthetic_machine_data
from .keymachine import DEFAULT_EPISODES, DEFAULT_THRESHOLD, KeyMooreMachine, KeyState, KeyTransition  # noqa: F401
from .switching import AxisSwitchingReport, CycleReport, analyse_cycles
from .switching import canonical_cycle, converged_cycle, periodic_tail, simple_cycles_in  # noqa: F401 - primitives
from .diagrams import episode_to_dot, kmmn_to_dot, machine_to_dot, render, to_networkx, write_dot
from .exchange import from_aalpy, to_aalpy
from .io import load_machine, save_machine
from .recording import RecordsWriter, compact_records, load_records

# What users call; the building blocks (the minimization's bounds, the cycle primitives, the default
# threshold) stay importable from their modules.
__all__ = [
    "MachineGraph", "Edges", "MooreMachine", "Conflict", "ReducedMooreMachine", "VerificationReport", "minimize",
    "KeyMooreMachine", "KeyState", "KeyTransition", "CycleReport", "AxisSwitchingReport", "analyse_cycles",
    "kmmn_to_dot", "machine_to_dot", "episode_to_dot", "render", "write_dot", "to_networkx", "to_aalpy", "from_aalpy",
    "save_machine", "load_machine",
    "record_codes", "compact_records", "RecordsWriter", "load_records", "MachinePolicy", "MachinePolicyKeys", "action_agreement", "SyntheticMachine", "synthetic_machine_data",
]


#: Names that moved up to the explanation machinery (they run in envs): kept here as lazy aliases, so
#: that importing the analysis never imports the layer above it.
_MOVED = {"MachinePolicy": "torchrl_a2.explain.machine_policy", "MachinePolicyKeys": "torchrl_a2.explain.machine_policy",
          "action_agreement": "torchrl_a2.explain.machine_policy",
          "record_codes": "torchrl_a2.explain.recording"}


__getattr__, __dir__ = lazy_exports(globals(), _MOVED)
