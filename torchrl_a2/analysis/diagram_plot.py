"""The machine diagrams drawn without Graphviz: any DOT graph of :mod:`~torchrl_a2.analysis.diagrams`
laid out by networkx and drawn by matplotlib, so a diagram is drawn wherever Graphviz is missing.

Nodes keep their DOT labels (key index, action code, mean action) and shapes (double circle:
initial), edges their labels (counts), widths, dashes and colours (the red of a converged cycle);
the graph's label is the title, and a caption under the drawing says what is drawn.

Examples:
    >>> from torchrl_a2.analysis.keymachine import KeyMooreMachine, KeyState, KeyTransition
    >>> kmmn = KeyMooreMachine(
    ...     [KeyState(0, 0, 2, True, (0, 0), (0.0, 0.0)), KeyState(1, 4, 2, False, (1, -1), (2.0, -2.0))],
    ...     attention=[2, 0, 0, 0, 2], initial_states=[0], episodes=[0, 1], threshold=1.0,
    ...     episode_key_visits=[[0, 1], [0, 1]], episode_key_steps=[[0, 3], [0, 2]],
    ...     observed_transitions=[KeyTransition(0, 1, 2, 2, 1)])
    >>> from torchrl_a2.analysis.diagrams import kmmn_to_dot
    >>> g = dot_to_graph(kmmn_to_dot(kmmn, title="KMMN"))
    >>> g.graph["label"], g.nodes["k1"]["label"].splitlines(), g.edges["k0", "k1", 0]["label"]
    ('KMMN', ['K1', 'code [1, -1]', 'a = [2.00, -2.00]'], '2')
    >>> fig = draw_dot(kmmn_to_dot(kmmn, title="KMMN"), caption="two key states")
    >>> fig.axes[0].get_title(), fig.texts[0].get_text()
    ('KMMN', 'two key states')
"""
from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import networkx as nx
import numpy as np
import pydot
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import FancyArrowPatch

from torchrl_a2.core.artifacts import atomic_write

from .diagrams import HIGHLIGHT, render

__all__ = ["read_dot", "dot_to_graph", "draw_dot", "render_or_draw", "has_highlight", "DEFAULT_CAPTION"]

#: The caption :func:`draw_dot` writes when none is given.
DEFAULT_CAPTION = ("Nodes: states (index, action code, mean action; double circle: initial; 'loop: n': n "
                   "switchings to itself). Edges: switchings between states, labelled with how often they were "
                   "taken (wider: more often; dashed: never observed).")


def read_dot(path: str | Path) -> pydot.Dot:
    """The (first) graph of the DOT file ``path``; ValueError where it holds none.

    Usage: ``draw_dot(read_dot("machine/kmmn.dot"), "kmmn.png")``."""
    text = Path(path).read_text()
    with warnings.catch_warnings():  # pyparsing's diagnostics on pydot's grammar, not on the file
        warnings.simplefilter("ignore")
        graphs = pydot.graph_from_dot_data(text)
    if not graphs:
        raise ValueError(f"{path} holds no DOT graph")
    return graphs[0]


def _unquote(value) -> str:
    text = "" if value is None else str(value)
    if len(text) >= 2 and text[0] == text[-1] == '"':
        text = text[1:-1]
    return text.replace("\\n", "\n").replace('\\"', '"')


def dot_to_graph(dot: pydot.Dot) -> nx.MultiDiGraph:
    """The DOT graph ``dot`` as a networkx ``MultiDiGraph`` of unquoted string attributes.

    Nodes carry ``label``, ``shape`` and ``color``; edges ``label``, ``color``, ``style`` and
    ``penwidth`` (a float); the graph its ``label`` (the title)."""
    graph = nx.MultiDiGraph(label=_unquote(dot.get("label")))
    for node in dot.get_nodes():
        name = _unquote(node.get_name())
        if name in ("node", "edge", "graph"):  # DOT defaults, not nodes
            continue
        graph.add_node(name, label=_unquote(node.get("label")) or name, shape=_unquote(node.get("shape")),
                       color=_unquote(node.get("color")) or "black")
    for edge in dot.get_edges():
        s, d = _unquote(edge.get_source()), _unquote(edge.get_destination())
        for n in (s, d):
            if n not in graph:
                graph.add_node(n, label=n, shape="", color="black")
        graph.add_edge(s, d, label=_unquote(edge.get("label")), color=_unquote(edge.get("color")) or "black",
                       style=_unquote(edge.get("style")), penwidth=float(_unquote(edge.get("penwidth")) or 1.0))
    return graph


def has_highlight(dot: pydot.Dot | nx.MultiDiGraph) -> bool:
    """Whether anything in the diagram is drawn in :data:`~torchrl_a2.analysis.diagrams.HIGHLIGHT` (a cycle)."""
    g = dot if isinstance(dot, nx.MultiDiGraph) else dot_to_graph(dot)
    return any(a["color"] == HIGHLIGHT for _, a in g.nodes(data=True)) or any(
        a["color"] == HIGHLIGHT for *_, a in g.edges(data=True))


def _layout(graph: nx.MultiDiGraph) -> dict:
    # Kamada-Kawai on the undirected skeleton: deterministic, and readable for dense key machines.
    simple = nx.Graph(graph.to_undirected())
    simple.remove_edges_from(nx.selfloop_edges(simple))
    if len(simple) <= 2:
        return {n: np.array([float(i), 0.0]) for i, n in enumerate(graph)}
    return nx.kamada_kawai_layout(simple) if nx.is_connected(simple) else nx.spring_layout(simple, seed=0)


def _loops(graph) -> dict:
    # Self-loops are written into their node's label (a loop drawn on a dense diagram hides it).
    return {s: a for s, d, a in graph.edges(data=True) if s == d}


def _draw_nodes(graph, pos, ax, size: float) -> None:
    nodes, loops = list(graph), _loops(graph)
    xy = np.array([pos[n] for n in nodes])
    colors = [graph.nodes[n]["color"] for n in nodes]
    ax.scatter(xy[:, 0], xy[:, 1], s=size, c="white", edgecolors=colors, zorder=2,
               linewidths=[2.0 if c == HIGHLIGHT else 1.0 for c in colors])
    doubled = [i for i, n in enumerate(nodes) if graph.nodes[n]["shape"] == "doublecircle"]
    if doubled:
        ax.scatter(xy[doubled, 0], xy[doubled, 1], s=size * 1.3, facecolors="none", zorder=2,
                   edgecolors=[colors[i] for i in doubled], linewidths=1.0)
    for n in nodes:
        label = graph.nodes[n]["label"]
        if n in loops:
            label += f"\nloop: {loops[n]['label'] or 'yes'}"
        ax.text(*pos[n], label, ha="center", va="center", fontsize=5, color=graph.nodes[n]["color"], zorder=4)


_RAD = 0.12  # the edges' curvature: a pair of opposite edges stays two arcs


def _draw_edges(graph, pos, ax, size: float) -> None:
    # Arrows stop at the node's rim (its radius in points); labels sit on the arc's middle.
    rim = np.sqrt(size) / 2 + 2
    for s, d, a in graph.edges(data=True):
        if s == d:
            continue
        p, q = np.asarray(pos[s], float), np.asarray(pos[d], float)
        ax.add_patch(FancyArrowPatch(p, q, connectionstyle=f"arc3,rad={_RAD}", arrowstyle="-|>", mutation_scale=9,
                                     shrinkA=rim, shrinkB=rim, color=a["color"], lw=0.4 + 0.5 * a["penwidth"],
                                     ls="--" if a["style"] == "dashed" else "-", zorder=1))
        if a["label"]:
            (dx, dy), mid = q - p, (p + q) / 2
            ax.text(mid[0] + _RAD * dy / 2, mid[1] - _RAD * dx / 2, a["label"], fontsize=5.5, color=a["color"],
                    ha="center", va="center", zorder=3,
                    bbox=dict(boxstyle="round,pad=0.1", fc="white", ec="none", alpha=0.8))


def _legend(graph, ax) -> None:
    handles = [Line2D([], [], color="black", lw=1.2, label="switching (label: times taken)")]
    if any(a["style"] == "dashed" for *_, a in graph.edges(data=True)):
        handles.append(Line2D([], [], color="black", lw=1.0, ls="--", label="never observed (structural)"))
    if has_highlight(graph):
        handles.append(Line2D([], [], color=HIGHLIGHT, lw=2.0, label="converged cycle"))
    handles.append(Line2D([], [], color="black", marker="o", ls="none", mfc="white", ms=8,
                          label="state (double circle: initial)"))
    ax.legend(handles=handles, fontsize=6, loc="upper left", bbox_to_anchor=(1.0, 1.0))


def draw_dot(dot: pydot.Dot, path: str | Path | None = None, *, caption: str | None = None,
             fig: Figure | None = None) -> Figure:
    """Draws the DOT graph ``dot`` with networkx and matplotlib, no Graphviz needed.

    Args:
        dot: a graph of :func:`~torchrl_a2.analysis.diagrams.kmmn_to_dot`,
            :func:`~torchrl_a2.analysis.diagrams.episode_to_dot` or
            :func:`~torchrl_a2.analysis.diagrams.machine_to_dot`.
        path: where to save it (png, svg or pdf by its suffix; atomically); None saves nothing.
        caption: the text under the drawing (default :data:`DEFAULT_CAPTION`).
        fig: the figure to draw into (default a new one, sized to the graph).

    Usage: ``draw_dot(read_dot("machine/kmmn.dot"), "kmmn.png")``.
    """
    graph = dot_to_graph(dot)
    side = float(np.clip(1.6 * np.sqrt(max(len(graph), 1)) + 2.0, 4.0, 14.0))
    fig = Figure(figsize=(side + 2.5, side)) if fig is None else fig
    ax = fig.add_subplot()
    pos = _layout(graph)
    size = 2000.0 if len(graph) <= 30 else 900.0
    _draw_edges(graph, pos, ax, size)
    _draw_nodes(graph, pos, ax, size)
    if len(graph):
        _legend(graph, ax)
    ax.set_title(graph.graph["label"], fontsize=9)
    ax.set_aspect("equal")  # the arcs' label offsets are computed in data units
    ax.set_axis_off()
    ax.margins(0.12)
    fig.text(0.02, 0.01, caption if caption is not None else DEFAULT_CAPTION, fontsize=7, ha="left", va="bottom",
             wrap=True)
    fig.subplots_adjust(left=0.02, right=0.78, top=0.93, bottom=0.1)
    if path is not None:
        path = Path(path)
        atomic_write(path, lambda f: fig.savefig(f, format=path.suffix.lstrip(".") or "png", dpi=110))
    return fig


def render_or_draw(dot: pydot.Dot, path: str | Path, fallback_format: str = "png", caption: str | None = None,
                   timeout: float | None = 120.0) -> Path:
    """Renders ``dot`` to ``path`` with Graphviz where its ``dot`` is on PATH, else (or where the
    layout fails or times out) draws it with :func:`draw_dot` to ``path`` with the suffix
    ``fallback_format``; returns the path written.

    Usage: ``render_or_draw(dot, "figures/kmmn.svg")`` gives ``figures/kmmn.svg`` with Graphviz,
    ``figures/kmmn.png`` without."""
    path = Path(path)
    if shutil.which("dot") is not None:
        try:
            return render(dot, path, format=path.suffix.lstrip(".") or "svg", timeout=timeout)
        except RuntimeError as err:  # a failed or slow layout: drawn below instead
            print(f"[torchrl-a2] {err}; drawing {path.stem} with matplotlib instead")
    out = path.with_suffix("." + fallback_format)
    draw_dot(dot, out, caption=caption)
    return out
