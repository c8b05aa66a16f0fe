"""Export of the extracted machines: Graphviz DOT (pydot), rendered SVG/PNG, networkx graphs.

Examples:
    >>> from torchrl_a2.analysis.keymachine import KeyMooreMachine, KeyState, KeyTransition
    >>> kmmn = KeyMooreMachine(
    ...     [KeyState(0, 0, 2, True, (0, 0), (0.0, 0.0)), KeyState(1, 4, 2, False, (1, -1), (2.0, -2.0))],
    ...     attention=[2, 0, 0, 0, 2], initial_states=[0], episodes=[0, 1], threshold=1.0,
    ...     episode_key_visits=[[0, 1], [0, 1]], episode_key_steps=[[0, 3], [0, 2]],
    ...     observed_transitions=[KeyTransition(0, 1, 2, 2, 1)])
    >>> dot = kmmn_to_dot(kmmn, title="KMMN")
    >>> sorted(n.get_name() for n in dot.get_nodes())
    ['k0', 'k1']
    >>> [(e.get_source(), e.get_destination(), e.get("label")) for e in dot.get_edges()]
    [('k0', 'k1', '2')]
    >>> to_networkx(kmmn).number_of_edges()
    1
"""
from __future__ import annotations

import shutil
import subprocess
from collections import Counter
from pathlib import Path
from typing import Sequence

import networkx as nx
import numpy as np
import pydot

from torchrl_a2.core.artifacts import atomic_write_bytes

from .keymachine import KeyMooreMachine, KeyState
from .machine import MachineGraph
from .switching import canonical_cycle, converged_cycle

__all__ = ["kmmn_to_dot", "machine_to_dot", "episode_to_dot", "render", "write_dot", "to_networkx", "HIGHLIGHT",
           "RENDER_FORMATS", "MAX_DIAGRAM_STATES"]

HIGHLIGHT = "red"
RENDER_FORMATS = ("svg", "png", "pdf")
_MIN_PEN, _MAX_PEN = 1.0, 5.0
_DOT_MAX_EDGES = 150
#: States above which :func:`machine_to_dot` refuses to draw (Graphviz output stops being readable).
MAX_DIAGRAM_STATES = 200


def _node_name(index: int) -> str:
    return f"k{index}"


def _node_label(key: KeyState) -> str:
    lines = [f"K{key.index}" + (" (initial)" if key.initial else "")]
    if key.action_code is not None:
        lines.append("code [" + ", ".join(str(v) for v in key.action_code) + "]")
    if key.action is not None:
        lines.append("a = [" + ", ".join(f"{v:.2f}" for v in key.action) + "]")
    return "\n".join(lines)


def _add_key_node(dot: pydot.Dot, key: KeyState, n_episodes: int, **attrs) -> None:
    dot.add_node(pydot.Node(
        _node_name(key.index), label=_node_label(key), shape="doublecircle" if key.initial else "circle", fontsize="10",
        tooltip=f"state {key.state}, attention {key.attention}/{n_episodes}", **attrs))


def _penwidth(count: int, max_count: int) -> str:
    # Pen width grows with the count, linearly between 1 and 5 (a structural-only edge: 1).
    if max_count <= 0:
        return f"{_MIN_PEN:.2f}"
    return f"{_MIN_PEN + (_MAX_PEN - _MIN_PEN) * count / max_count:.2f}"


def kmmn_to_dot(key_machine: KeyMooreMachine, title: str | None = None, min_count: int = 0) -> pydot.Dot:
    """The KMMN as a DOT digraph.

    Nodes ``k<i>``: key index, ``(initial)`` and a double circle for initial states, action
    code and mean decoded action. Edges: the KMMN's :attr:`~KeyMooreMachine.transitions`,
    labelled with their observed count (episodes and relays in the tooltip) and drawn
    wider the more often they were taken; structural transitions never observed are dashed.
    ``min_count`` leaves out the transitions observed fewer times (a dense KMMN stays readable).
    """
    if not isinstance(key_machine, KeyMooreMachine):
        raise TypeError(f"kmmn_to_dot() draws a KeyMooreMachine, got {type(key_machine).__name__}; "
                        "use machine_to_dot() for a MooreMachine or ReducedMooreMachine")
    dot = pydot.Dot("kmmn", graph_type="digraph", rankdir="LR")
    if title:
        dot.set("label", title)
        dot.set("labelloc", "t")
    for key in key_machine.key_states:
        _add_key_node(dot, key, key_machine.n_episodes)
    transitions = [t for t in key_machine.transitions if t.count >= min_count]
    max_count = max((t.count for t in transitions), default=0)
    for t in transitions:
        attrs = {"label": str(t.count), "penwidth": _penwidth(t.count, max_count),
                 "tooltip": f"{t.count} times in {t.n_episodes} episodes, >= {t.min_relays} relay states"}
        if t.count == 0:
            attrs["style"] = "dashed"
        dot.add_edge(pydot.Edge(_node_name(t.source), _node_name(t.target), **attrs))
    return dot


def machine_to_dot(machine: MachineGraph, title: str | None = None, max_states: int = MAX_DIAGRAM_STATES,
                   min_count: int = 0) -> pydot.Dot:
    """A raw (:class:`MooreMachine`) or reduced (:class:`ReducedMooreMachine`) machine as a DOT digraph.

    Nodes ``s<i>``: the state, its action index and visit count (double circle: initial).
    Edges: one per (state, next state) pair, labelled with the recorded transitions' total count
    and how many observation symbols lead along it. A machine with more than ``max_states`` states
    is refused with a message (draw its key machine, or raise ``max_states``).

    Examples:
        >>> from torchrl_a2.analysis import MooreMachine, minimize, synthetic_machine_data
        >>> synth = synthetic_machine_data(n_states=3, n_actions=2, n_symbols=2, n_episodes=5, n_steps=6, seed=0)
        >>> dot = machine_to_dot(minimize(MooreMachine.from_rollouts(synth.data)))
        >>> all(n.get_name().startswith("s") for n in dot.get_nodes())
        True
    """
    if not isinstance(machine, MachineGraph) or isinstance(machine, KeyMooreMachine):
        raise TypeError(f"machine_to_dot() draws a MooreMachine or ReducedMooreMachine, got {type(machine).__name__}"
                        + ("; use kmmn_to_dot() for a key machine" if isinstance(machine, KeyMooreMachine) else ""))
    n = len(machine.state_actions)
    if n > max_states:
        raise ValueError(f"the machine has {n} states, more than max_states={max_states} for a readable diagram; "
                         "draw its key machine (kmmn_to_dot) or pass a larger max_states")
    src, obs, dst, count = machine.edges()
    dot = pydot.Dot(type(machine).__name__, graph_type="digraph", rankdir="LR")
    if title:
        dot.set("label", title)
        dot.set("labelloc", "t")
    initial = set(int(i) for i in machine.initial_states)
    for state in range(n):
        dot.add_node(pydot.Node(f"s{state}", label=f"S{state}\na{int(machine.state_actions[state])}",
                                shape="doublecircle" if state in initial else "circle", fontsize="10",
                                tooltip=f"{int(machine.state_counts[state])} visits"))
    pairs: dict = {}
    for s_, o_, d_, c_ in zip(src, obs, dst, count):
        total, symbols = pairs.get((int(s_), int(d_)), (0, 0))
        pairs[(int(s_), int(d_))] = (total + int(c_), symbols + 1)
    kept = {k: v for k, v in pairs.items() if v[0] >= min_count}
    max_total = max((v[0] for v in kept.values()), default=0)
    for (s_, d_), (total, symbols) in sorted(kept.items()):
        dot.add_edge(pydot.Edge(f"s{s_}", f"s{d_}", label=str(total), penwidth=_penwidth(total, max_total),
                                tooltip=f"{total} transitions on {symbols} observation symbols"))
    return dot


def episode_to_dot(key_machine: KeyMooreMachine, episode: int, cycle: Sequence[int] | None = None,
                   min_repeats: int = 2) -> pydot.Dot:
    """Key-state switching diagram of one studied episode, its converged cycle in red.

    Nodes are the key states the episode visits, edges its switchings (collapsed key
    sequence) labelled with how often each occurred. ``cycle`` defaults to the episode's
    converged cycle (:func:`~torchrl_a2.analysis.switching.converged_cycle`); pass ``()`` to
    highlight nothing.
    """
    sequence = key_machine.key_sequence(episode)
    if cycle is None:
        cycle = converged_cycle(sequence, min_repeats) or ()
    cycle = tuple(int(c) for c in cycle)
    unknown = [c for c in cycle if not 0 <= c < key_machine.n_key_states]
    if unknown:
        raise ValueError(f"cycle has key indices {unknown} outside 0..{key_machine.n_key_states - 1}")
    cycle_nodes = set(cycle)
    cycle_edges = {(cycle[i], cycle[(i + 1) % len(cycle)]) for i in range(len(cycle))} if len(cycle) > 1 else set()
    if len(cycle) == 1:
        cycle_edges = {(cycle[0], cycle[0])}

    dot = pydot.Dot(f"episode_{episode}", graph_type="digraph", rankdir="LR")
    label = f"episode {episode}: " + (f"cycle {list(canonical_cycle(cycle))}" if cycle else "no converged cycle")
    dot.set("label", label)
    dot.set("labelloc", "t")
    keys = {k.index: k for k in key_machine.key_states}
    for k in sorted(set(sequence) | cycle_nodes):
        extra = {"color": HIGHLIGHT, "fontcolor": HIGHLIGHT, "penwidth": "2"} if k in cycle_nodes else {}
        _add_key_node(dot, keys[k], key_machine.n_episodes, **extra)
    counts = Counter(zip(sequence[:-1], sequence[1:]))
    for pair in cycle_edges - set(counts):
        counts[pair] = 0
    max_count = max(counts.values(), default=0)
    for (s, d), n in sorted(counts.items()):
        attrs = {"label": str(n), "penwidth": _penwidth(n, max_count)}
        if (s, d) in cycle_edges:
            attrs.update(color=HIGHLIGHT, fontcolor=HIGHLIGHT)
        dot.add_edge(pydot.Edge(_node_name(s), _node_name(d), **attrs))
    return dot


def write_dot(dot: pydot.Dot, path: str | Path) -> Path:
    """Writes the DOT source of ``dot`` to ``path`` (atomically); needs no Graphviz."""
    path = Path(path)
    atomic_write_bytes(path, dot.to_string().encode())
    return path


def render(dot: pydot.Dot, path: str | Path, format: str = "svg", prog: str | None = None,
           timeout: float | None = 120.0) -> Path:
    """Renders ``dot`` with Graphviz to ``path`` (svg, png or pdf), atomically.

    Args:
        dot: the graph.
        path: the output file; written through a temporary file and ``os.replace``, so a
            failed render leaves no partial file.
        format: ``"svg"``, ``"png"`` or ``"pdf"``.
        prog: the Graphviz layout program; None picks ``dot`` (layered, readable) for graphs
            of at most 150 edges and ``sfdp`` above (``dot`` took minutes on a dense KMMN of
            800 edges, ``sfdp`` under a second).
        timeout: seconds before the layout is abandoned (RuntimeError); None waits.

    Raises RuntimeError when Graphviz is not installed; :func:`write_dot` still works then.
    """
    if format not in RENDER_FORMATS:
        raise ValueError(f"format must be one of {RENDER_FORMATS}, got {format!r}")
    if shutil.which("dot") is None:
        raise RuntimeError("Graphviz 'dot' was not found on PATH; install it (e.g. apt-get install graphviz) "
                           "or use the .dot file")
    n_edges = len(dot.get_edges())
    prog = prog or ("dot" if n_edges <= _DOT_MAX_EDGES else "sfdp")
    executable = shutil.which(prog)
    if executable is None:
        raise RuntimeError(f"Graphviz '{prog}' was not found on PATH; pass prog='dot' or use the .dot file")
    try:
        done = subprocess.run([executable, f"-T{format}"], input=dot.to_string().encode(), capture_output=True,
                              timeout=timeout)
    except subprocess.TimeoutExpired:
        raise RuntimeError(f"Graphviz '{prog}' did not lay out the graph ({n_edges} edges) within {timeout} s; "
                           f"try prog='sfdp', fewer edges (kmmn_to_dot(..., min_count=...)) "
                           f"or use the .dot file") from None
    if done.returncode != 0:
        message = done.stderr.decode(errors="replace")[:500]
        raise RuntimeError(f"Graphviz '{prog}' failed (exit {done.returncode}): {message}")
    path = Path(path)
    atomic_write_bytes(path, done.stdout)
    return path


def to_networkx(machine) -> nx.Graph:
    """A networkx graph of a machine.

    * :class:`MooreMachine`: ``MultiDiGraph``; nodes are raw states (``action`` index, -1 if
      none, ``count`` visits, ``initial``); one edge ``s -> s'`` per recorded (state,
      observation) pair, keyed by and carrying ``observation`` and ``count``.
    * :class:`ReducedMooreMachine`: the same over state groups and observation groups.
    * :class:`KeyMooreMachine`: ``DiGraph``; nodes are key indices (``state``,
      ``attention``, ``initial``, ``action_code`` as text such as ``"1,0,-1,1"``, ``""`` if none,
      and the mean decoded action per axis ``action_0``, ``action_1``, ...), edges its transitions
      (``count``, ``n_episodes``, ``min_relays``).

    Every attribute is a str, int, float or bool, so ``nx.write_graphml`` takes the graph as is.
    """
    if isinstance(machine, KeyMooreMachine):
        graph = nx.DiGraph(threshold=float(machine.threshold), n_episodes=int(machine.n_episodes),
                           structural=bool(machine.structural))
        for k in machine.key_states:
            action = {f"action_{i}": float(v) for i, v in enumerate(k.action or ())}
            graph.add_node(k.index, state=int(k.state), attention=int(k.attention), initial=bool(k.initial),
                           action_code="" if k.action_code is None else ",".join(str(int(v)) for v in k.action_code),
                           **action)
        for t in machine.transitions:
            graph.add_edge(t.source, t.target, count=t.count, n_episodes=t.n_episodes, min_relays=t.min_relays)
        return graph
    if not isinstance(machine, MachineGraph):
        raise TypeError(f"to_networkx() takes a MooreMachine, ReducedMooreMachine or KeyMooreMachine, "
                        f"got {type(machine).__name__}")
    src, obs, dst, count = machine.edges()
    action, visits, initial = machine.state_actions, machine.state_counts, machine.initial_states
    graph = nx.MultiDiGraph()
    is_initial = np.zeros(len(action), dtype=bool)
    is_initial[initial] = True
    graph.add_nodes_from((s, {"action": int(action[s]), "count": int(visits[s]), "initial": bool(is_initial[s])})
                         for s in range(len(action)))
    graph.add_edges_from((int(s), int(d), int(o), {"observation": int(o), "count": int(c)})
                         for s, o, d, c in zip(src, obs, dst, count))
    return graph
