"""Machines exchanged with AALpy (https://github.com/DES-Lab/AALpy), the automata-learning library.

:func:`to_aalpy` writes any of the three machines as AALpy's ``MooreMachine``, each state's output
its action code as a ``"-0+"`` string (``None`` for a state that never emitted one):

- :class:`MooreMachine`: one state per raw state (named by its hidden code), one input symbol per
  observation code;
- :class:`ReducedMooreMachine`: one state ``g<i>`` per group, one input symbol ``o<j>`` per
  observation group;
- :class:`KeyMooreMachine`: one state ``k<i>`` per key state; a key transition passes through relay
  states and reads no single observation, so its input symbol names its target (``k<j>``).

:func:`from_aalpy` reads an AALpy ``MooreMachine`` back as a :class:`MooreMachine` (the diagrams,
networkx export and minimization take it), :func:`reduced_from_aalpy` as a
:class:`ReducedMooreMachine` (each state its own group) and :func:`key_from_aalpy` as a
:class:`KeyMooreMachine`; each class has the pair as methods (``m.to_aalpy()``,
``cls.from_aalpy(a)``). AALpy keeps no counts or episodes: what comes back counts every state and
transition once. AALpy is an optional extra: ``pip install 'torchrl-a2[aalpy]'``.

Examples:
    >>> from torchrl_a2.analysis import MooreMachine, minimize, synthetic_machine_data
    >>> synth = synthetic_machine_data(n_states=3, n_actions=2, n_symbols=2, n_episodes=6, n_steps=8, seed=0)
    >>> reduced = minimize(MooreMachine.from_rollouts(synth.data))
    >>> automaton = to_aalpy(reduced)  # doctest: +SKIP
    >>> from_aalpy(automaton).n_states == reduced.n_states  # doctest: +SKIP
    True
"""
from __future__ import annotations

import math

import numpy as np

from ._codes import codes_to_strs, strs_to_codes
from .machine import MachineGraph
from .moore import MooreMachine

__all__ = ["to_aalpy", "from_aalpy", "reduced_from_aalpy", "key_from_aalpy"]


def _aalpy():
    try:
        from aalpy.automata import MooreMachine as AalpyMooreMachine, MooreState
    except ImportError as err:
        raise ImportError("exchanging machines with AALpy needs the 'aalpy' extra: "
                          "pip install 'torchrl-a2[aalpy]'") from err
    return AalpyMooreMachine, MooreState


def to_aalpy(machine: MachineGraph, initial: int | None = None):
    """``machine`` (a MooreMachine, ReducedMooreMachine or KeyMooreMachine) as an
    ``aalpy.automata.MooreMachine`` (transitions only where recorded).

    AALpy has one initial state: ``initial`` (default: the machine's first initial state, the
    state every recorded episode starts in when there is one).
    """
    from .keymachine import KeyMooreMachine
    from .reduced import ReducedMooreMachine

    if not isinstance(machine, MachineGraph):
        raise TypeError(f"to_aalpy() takes a MooreMachine, ReducedMooreMachine or KeyMooreMachine, "
                        f"got {type(machine).__name__}")
    _, MooreState = _aalpy()
    n = len(machine.state_actions)
    if n == 0:
        raise ValueError("the machine has no states")
    if isinstance(machine, KeyMooreMachine):
        names = symbols = [f"k{i}" for i in range(n)]  # a key transition's symbol: its target
    elif isinstance(machine, ReducedMooreMachine):
        names = [f"g{i}" for i in range(n)]
        symbols = [f"o{j}" for j in range(machine.n_observations)]
    else:
        names = codes_to_strs(machine.hidden_codes)
        symbols = codes_to_strs(machine.observation_codes)
    actions = codes_to_strs(machine.action_codes) if len(machine.action_codes) else []
    states = [MooreState(name, None if a < 0 else actions[a]) for name, a in zip(names, machine.state_actions)]
    src, obs, dst, _ = machine.edges()
    for s, o, d in zip(src, obs, dst):
        symbol = symbols[int(d)] if isinstance(machine, KeyMooreMachine) else symbols[int(o)]
        states[int(s)].transitions[symbol] = states[int(d)]
    return _automaton(states, machine.initial_states, initial)


def _automaton(states: list, starts, initial: int | None):
    """The AALpy machine of ``states`` whose initial state is ``initial`` (default: ``starts[0]``)."""
    AalpyMooreMachine, _ = _aalpy()
    n = len(states)
    if initial is None:
        initial = int(starts[0]) if len(starts) else 0
    if not 0 <= initial < n:
        raise ValueError(f"initial state {initial} is outside 0..{n - 1}")
    order = [states[initial]] + [s for i, s in enumerate(states) if i != initial]
    return AalpyMooreMachine(order[0], order)


def _codes_of(labels: list) -> np.ndarray:
    """Labels as ternary code rows: ``"-0+"`` strings of one width as they are, anything else
    numbered in order and written in balanced-ternary digits."""
    if labels and all(isinstance(x, str) and x and set(x) <= set("-0+") for x in labels) \
            and len({len(x) for x in labels}) == 1:
        return strs_to_codes(list(labels), len(labels[0]))
    width = max(1, math.ceil(math.log(max(len(labels), 2), 3)))
    digits = np.zeros((len(labels), width), dtype=np.int8)
    for i in range(len(labels)):
        value = i
        for k in range(width - 1, -1, -1):
            digits[i, k] = value % 3 - 1
            value //= 3
    return digits


def _label_order(label) -> tuple:
    """Sort key of AALpy labels: by length, then text (``o2`` before ``o10``; code strings, all one
    width, in text order)."""
    return len(str(label)), str(label)


def _states_of(automaton) -> list:
    """The states of an AALpy ``MooreMachine``, its initial state first (refusing anything else)."""
    AalpyMooreMachine, _ = _aalpy()
    if not isinstance(automaton, AalpyMooreMachine):
        raise TypeError(f"from_aalpy() takes an aalpy MooreMachine, got {type(automaton).__name__}")
    return [automaton.initial_state] + [s for s in automaton.states if s is not automaton.initial_state]


def from_aalpy(automaton) -> MooreMachine:
    """An AALpy ``MooreMachine`` as a :class:`MooreMachine` (its initial state first).

    State ids, input symbols and outputs that are ``"-0+"`` code strings (as :func:`to_aalpy`
    writes them for a raw machine) become the hidden, observation and action codes; other labels
    are numbered. AALpy keeps no counts, so every state and transition counts once, and the machine
    holds one episode of no steps (its initial state).
    """
    states = _states_of(automaton)
    index = {id(s): i for i, s in enumerate(states)}
    symbols = sorted({i for s in states for i in s.transitions}, key=_label_order)
    symbol_index = {x: j for j, x in enumerate(symbols)}
    outputs = sorted({s.output for s in states if s.output is not None}, key=_label_order)
    output_index = {x: k for k, x in enumerate(outputs)}
    src, obs, dst = [], [], []
    for s in states:
        for x, target in s.transitions.items():
            if id(target) not in index:
                raise ValueError(f"state {s.state_id!r} moves on {x!r} to a state outside the machine")
            src.append(index[id(s)])
            obs.append(symbol_index[x])
            dst.append(index[id(target)])
    n = len(states)
    return MooreMachine(
        hidden_codes=_codes_of([s.state_id for s in states]),
        observation_codes=_codes_of(symbols) if symbols else np.zeros((0, 1), np.int8),
        action_codes=_codes_of(outputs) if outputs else np.zeros((0, 1), np.int8),
        state_action=[output_index[s.output] if s.output is not None else -1 for s in states],
        state_count=np.ones(n, dtype=np.int64), transition_state=src, transition_observation=obs,
        transition_next=dst, transition_count=np.ones(len(src), dtype=np.int64),
        episode_state_index=[0], episode_observation_index=np.zeros(0, dtype=np.int64), episode_offsets=[0, 1],
        has_initial=True)


def reduced_from_aalpy(automaton):
    """An AALpy ``MooreMachine`` as a :class:`ReducedMooreMachine`: each state its own group, each
    input symbol its own observation group (in :func:`from_aalpy`'s order: ``g<i>``/``o<j>`` as
    :func:`to_aalpy` writes them come back with the same numbers). Its bounds are the trivial ones
    (AALpy proves none): 1 state, 1 observation group."""
    from .reduced import ReducedMooreMachine

    machine = from_aalpy(automaton)
    return ReducedMooreMachine.from_partition(
        machine, np.arange(machine.n_states), np.arange(max(machine.n_observations, 1)),
        lower_bound=1, observation_lower_bound=1 if machine.n_observations else 0)


def key_from_aalpy(automaton):
    """An AALpy ``MooreMachine`` as a :class:`KeyMooreMachine`: every state a key state (the initial one
    the initial key state), a key transition ``k -> k'`` wherever some input leads from ``k`` to ``k'``.

    AALpy keeps no episodes: the result studies one episode of its initial state, every key state's
    attention and every transition's count is 1, and no relay state is known (``min_relays`` 0).
    """
    from .keymachine import KeyMooreMachine, KeyState, KeyTransition

    states = _states_of(automaton)
    index = {id(s): i for i, s in enumerate(states)}
    outputs = sorted({s.output for s in states if s.output is not None}, key=_label_order)
    codes = {x: tuple(int(v) for v in row) for x, row in zip(outputs, _codes_of(outputs))} if outputs else {}
    names = _codes_of([s.state_id for s in states])
    keys = [KeyState(i, i, 1, i == 0, codes.get(s.output), None, codes_to_strs(names[i:i + 1])[0])
            for i, s in enumerate(states)]
    pairs = set()
    for s in states:
        for x, target in s.transitions.items():
            if id(target) not in index:
                raise ValueError(f"state {s.state_id!r} moves on {x!r} to a state outside the machine")
            pairs.add((index[id(s)], index[id(target)]))
    transitions = [KeyTransition(a, b, 1, 1, 0) for a, b in sorted(pairs)]
    return KeyMooreMachine(keys, attention=np.ones(len(states), dtype=np.int64), initial_states=[0], episodes=[0],
                           threshold=1.0, episode_key_visits=[[0]], episode_key_steps=[[0]],
                           observed_transitions=transitions, machine_type="aalpy")
