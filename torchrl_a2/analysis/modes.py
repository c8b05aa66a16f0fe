"""A readable mode diagram: the machine's modes as nodes, its switches as edges with guards in physical units.

A key machine often has several key states that emit the same mode and differ only by how long
the machine has been in it. :class:`ModeDiagram` merges them: one node per mode (its action or law,
its share of steps and its dwell range in steps and seconds), and for each observed switch ``a -> b``
a guard learned from the data, in the env's units (``"d_hat < -0.8 N and v < 0.1 m/s"``, ``"after 12
steps (0.6 s)"``). The guards are the leaves of one tiny decision tree per mode (depth <= 2, one
feature per split, numpy only), so the diagram also predicts: :meth:`ModeDiagram.predict` runs it
on an episode's features and :meth:`ModeDiagram.agreement` says how often it matches the machine.

Conventions: ``dwell`` at step ``t`` is the number of consecutive steps the machine has been in
its mode, step ``t`` included (1 on entry). The mode of step ``t + 1`` is chosen by the guards of
the mode of step ``t`` from the features of step ``t + 1`` and the dwell of step ``t`` (the hybrid
controller's ``xi(t) = sigma(xi(t - 1), y(t))``). A threshold ``c`` splits ``x < c`` from ``x >= c``
and is the roundest number between the two data values it separates, so the guard drawn is the
rule that predicts, not a rounding of it.

The features are the caller's: axis-aligned splits draw a switching surface that is oblique in the
raw features badly, and a derived feature in physical units can draw it in one threshold (on the
DOB-net, the linear mode's affine law ``u_lin`` in N: 80% free-running agreement on held-out
episodes against 52% with position, velocity and the observer's estimate; for the machine that
drives the shipped hybrid controller, ``u_lin`` with the position and the velocity: 82% against 57%
with ``u_lin`` alone (the pipeline's 100 held-out episodes); see CHANGELOG.md).

Imports numpy, networkx, pydot and matplotlib only.

Examples:
    >>> import numpy as np
    >>> x = np.random.default_rng(0).uniform(-1, 1, (30, 50, 1))
    >>> modes = np.zeros((30, 50), dtype=int)
    >>> for t in range(1, 50):  # mode 0 -> 1 when x >= 0.5, back to 0 after 3 steps
    ...     stay0, d = modes[:, t - 1] == 0, dwell_counts(modes[:, :t])[:, -1]
    ...     modes[:, t] = np.where(stay0, (x[:, t, 0] >= 0.5).astype(int), np.where(d >= 3, 0, 1))
    >>> diagram = ModeDiagram.fit(modes, x, ["x"], ["m"], dt=0.05, laws={0: "-2 N", 1: "+2 N"})
    >>> [(e.source, e.target, e.guard) for e in diagram.edges]
    [(0, 1, 'x >= 0.5 m'), (1, 0, 'after 3 steps (0.15 s)')]
    >>> diagram.agreement(modes, x)["free_running"]
    1.0
"""
from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import networkx as nx
import numpy as np
import pydot
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

__all__ = ["ModeDiagram", "ModeNode", "ModeEdge", "GuardTree", "dwell_counts", "CYCLE_COLOR", "CYCLE_PENWIDTH"]

#: How the caption's cycle is drawn: red edges of pen width 3.
CYCLE_COLOR, CYCLE_PENWIDTH = "red", 3.0
_KIND, _VERSION = "mode_diagram", 1
_FIELDS = ("feature_names", "feature_units", "dt", "episodes", "steps", "dwell", "nodes", "edges", "trees")
_DWELL = "dwell"


def dwell_counts(modes: np.ndarray) -> np.ndarray:
    """Consecutive steps ``[E, T]`` each step has spent in its mode, itself included (1 on entry).

    Examples:
        >>> dwell_counts(np.array([[0, 0, 1, 1, 1, 0]])).tolist()
        [[1, 2, 1, 2, 3, 1]]
    """
    modes = np.asarray(modes)
    dwell = np.ones(modes.shape, dtype=np.int64)
    for t in range(1, modes.shape[1]):
        dwell[:, t] = np.where(modes[:, t] == modes[:, t - 1], dwell[:, t - 1] + 1, 1)
    return dwell


def _nice_threshold(lo: float, hi: float) -> float:
    """The roundest number ``c`` with ``lo < c <= hi`` nearest their midpoint (it splits ``lo`` from ``hi``
    as the midpoint would)."""
    mid = 0.5 * (lo + hi)
    top = math.floor(math.log10(max(abs(lo), abs(hi), 1e-300))) + 1
    for k in range(top, top - 16, -1):
        step = 10.0 ** k
        first, last = math.floor(lo / step) + 1, math.floor(hi / step)
        if first <= last:
            c = round(min(max(math.floor(mid / step + 0.5), first), last) * step, -k)
            if lo < c <= hi:
                return float(c)
    return mid


# --- the guard trees -------------------------------------------------------------------------------

def _split_scores(xs: np.ndarray, labels: np.ndarray, n_classes: int, min_leaf: int):
    """Errors and Gini of every split of sorted values ``xs`` (class indices ``labels``, same order)
    after position ``i``; invalid splits (ties, leaves under ``min_leaf``) score infinite errors.

    Column by column (one cumulative count per class): a reduction over a short last axis is several
    times slower in numpy. The counts are whole numbers, so every sum is exact."""
    n = len(xs)
    left = [np.cumsum(labels == k, dtype=np.float64)[:-1] for k in range(n_classes)]
    right = [lk[-1] + float(labels[-1] == k) - lk for k, lk in enumerate(left)] if n > 1 else left
    n_l = np.arange(1, n, dtype=np.float64)
    n_r = n - n_l
    errors = (n_l - _columnwise(np.maximum, left)) + (n_r - _columnwise(np.maximum, right))
    gini = (n_l - _columnwise(np.add, [lk * lk for lk in left]) / n_l + n_r
            - _columnwise(np.add, [rk * rk for rk in right]) / n_r)
    valid = (xs[:-1] < xs[1:]) & (n_l >= min_leaf) & (n_r >= min_leaf)
    return np.where(valid, errors, np.inf), gini


def _columnwise(op, columns: list) -> np.ndarray:
    out = columns[0].copy()
    for c in columns[1:]:
        op(out, c, out=out)
    return out


def _first_best(errors: np.ndarray, gini: np.ndarray) -> int:
    """The first position of least ``errors``, ties broken by least ``gini`` (``np.lexsort((gini, errors))[0]``
    without sorting)."""
    tied = np.flatnonzero(errors == errors.min())
    return int(tied[np.argmin(gini[tied])])


class _Grower:
    """Grows one :class:`GuardTree`: misclassification-driven, with a one-level lookahead at the root."""

    def __init__(self, x: np.ndarray, y: np.ndarray, default: int, min_leaf: int, n_quantiles: int, columns):
        self.x, self.default, self.min_leaf = x, default, min_leaf
        self.classes = np.unique(np.append(y, default))
        self.labels = np.searchsorted(self.classes, y)  # each step's class index
        self.columns = {j: np.ascontiguousarray(x[:, j]) for j in columns}
        self.orders = {j: np.argsort(self.columns[j], kind="stable") for j in columns}
        self.quantiles = np.linspace(0, 1, n_quantiles + 2)[1:-1]

    def leaf(self, mask: np.ndarray) -> tuple[dict, float]:
        counts = np.bincount(self.labels[mask], minlength=len(self.classes)).astype(np.float64)
        best = self.classes[int(np.argmax(counts))]
        if counts[self.classes == self.default].max(initial=-1) == counts.max():
            best = self.default  # ties stay
        pairs = [[int(c), int(n)] for c, n in zip(self.classes, counts) if n > 0]
        return {"mode": int(best), "counts": pairs}, float(counts.sum() - counts[self.classes == best].sum())

    def splits(self, mask: np.ndarray, lookahead: bool) -> list[tuple[float, float, int, float]]:
        """Candidate splits ``(errors, gini, feature, threshold)`` of the steps in ``mask``, best first: the
        best exact split per feature, and with ``lookahead`` the quantiles of each feature too."""
        out = []
        for j, order in self.orders.items():
            o = order[mask[order]]
            if len(o) < 2 * self.min_leaf:
                continue
            xs = self.columns[j][o]
            errors, gini = _split_scores(xs, self.labels[o], len(self.classes), self.min_leaf)
            if not np.isfinite(errors).any():
                continue
            positions = {_first_best(errors, gini)}
            if lookahead:
                q = np.searchsorted(xs, np.quantile(xs, self.quantiles), side="right") - 1
                positions |= {int(p) for p in q if 0 <= p < len(xs) - 1 and np.isfinite(errors[p])}
            out += [(float(errors[p]), float(gini[p]), j, _nice_threshold(float(xs[p]), float(xs[p + 1])))
                    for p in positions]
        return sorted(out)

    def split(self, mask: np.ndarray, j: int, c: float, depth: int) -> tuple[dict, float]:
        below = mask & (self.x[:, j] < c)
        (lo, lo_err), (hi, hi_err) = self.grow(below, depth), self.grow(mask & ~below, depth)
        return {"feature": j, "threshold": c, "below": lo, "above": hi}, lo_err + hi_err

    def grow(self, mask: np.ndarray, depth: int) -> tuple[dict, float]:
        node, errors = self.leaf(mask)
        if depth == 0 or errors == 0:
            return node, errors
        candidates = self.splits(mask, lookahead=depth > 1)
        if depth == 1:  # the best exact split, kept when it misclassifies fewer steps
            kept = candidates and candidates[0][0] < errors
            return self.split(mask, *candidates[0][2:], 0) if kept else (node, errors)
        best = (errors, 0, node)
        for *_, j, c in candidates:
            split, split_err = self.split(mask, j, c, depth - 1)
            if (split_err, _size(split)) < best[:2]:
                best = (split_err, _size(split), split)
        return best[2], best[0]


def _size(node: dict) -> int:
    return 1 if "mode" in node else _size(node["below"]) + _size(node["above"])


class GuardTree:
    """A decision tree of depth <= 2 over a mode's steps: ``[features..., dwell]`` -> the next mode.

    Each inner node is ``{"feature": j, "threshold": c, "below": ..., "above": ...}`` (``x[j] < c``
    goes below), each leaf ``{"mode": m, "counts": [[mode, steps], ...]}`` (the training steps that
    reached it, by next mode); JSON-safe as it is.

    Examples:
        >>> x = np.array([[0.1], [0.2], [0.8], [0.9]])
        >>> tree = GuardTree.fit(x, np.array([0, 0, 1, 1]), default=0, min_leaf=1)
        >>> tree.root["threshold"], tree.predict(np.array([[0.3], [0.8]])).tolist()
        (0.5, [0, 1])
    """

    def __init__(self, root: dict):
        self.root = root

    @classmethod
    def fit(cls, x: np.ndarray, y: np.ndarray, default: int, max_depth: int = 2, min_leaf: int = 10,
            n_quantiles: int = 8, columns: Sequence[int] | None = None) -> "GuardTree":
        """Fits the tree with fewest misclassified steps (ties: fewer leaves; a leaf's ties: ``default``),
        splitting on the ``columns`` of ``x`` (default all); the root tries ``n_quantiles`` thresholds a
        column beside each column's best."""
        if max_depth not in (0, 1, 2):
            raise ValueError(f"max_depth must be 0, 1 or 2 (a readable guard), got {max_depth!r}")
        x = np.asarray(x, dtype=np.float64)
        columns = range(x.shape[1]) if columns is None else columns
        grower = _Grower(x, np.asarray(y), int(default), int(min_leaf), n_quantiles, columns)
        return cls(grower.grow(np.ones(len(y), dtype=bool), max_depth)[0])

    @staticmethod
    def check(node, columns: int, depth: int = 0) -> None:
        """Raises ValueError unless ``node`` is a tree of depth <= 2 splitting on columns below ``columns``."""
        if not isinstance(node, Mapping) or depth > 2:
            raise ValueError(f"a guard tree node must be a dict, at depth <= 2, got {type(node).__name__}")
        if "mode" in node:
            if isinstance(node["mode"], bool) or not isinstance(node["mode"], int):
                raise ValueError(f"a guard tree leaf's mode must be an int, got {node['mode']!r}")
            return
        j, c = node.get("feature"), node.get("threshold")
        bad_j = isinstance(j, bool) or not isinstance(j, int) or not 0 <= j < columns
        if bad_j or isinstance(c, bool) or not isinstance(c, (int, float)) or not math.isfinite(c):
            raise ValueError(f"a guard tree split needs a feature in [0, {columns}) and a finite threshold, "
                             f"got {j!r}, {c!r}")
        GuardTree.check(node.get("below"), columns, depth + 1)
        GuardTree.check(node.get("above"), columns, depth + 1)

    def predict(self, x: np.ndarray) -> np.ndarray:
        """The next mode of each row of ``x`` ``[N, F + 1]``."""
        return self._predict(self.root, np.asarray(x, dtype=np.float64))

    def _predict(self, node: dict, x: np.ndarray) -> np.ndarray:
        if "mode" in node:
            return np.full(len(x), node["mode"], dtype=np.int64)
        below = x[:, node["feature"]] < node["threshold"]
        out = np.empty(len(x), dtype=np.int64)
        out[below] = self._predict(node["below"], x[below])
        out[~below] = self._predict(node["above"], x[~below])
        return out

    def paths(self) -> list[tuple[list[tuple[int, str, float]], dict]]:
        """Every leaf with the conditions ``(feature, "<" or ">=", threshold)`` on the path to it."""
        out, stack = [], [(self.root, [])]
        while stack:
            node, conds = stack.pop()
            if "mode" in node:
                out.append((conds, node))
                continue
            j, c = node["feature"], node["threshold"]
            stack += [(node["above"], conds + [(j, ">=", c)]), (node["below"], conds + [(j, "<", c)])]
        return out


# --- the guards as text ------------------------------------------------------------------------------

def _num(value: float) -> str:
    return f"{value:.3g}"


def _dwell_text(lo: float | None, hi: float | None, dt: float) -> str:
    """``dwell >= lo`` and ``dwell < hi`` (whole steps) as ``after n steps`` / ``within m steps``."""
    first = None if lo is None else int(math.ceil(lo))
    last = None if hi is None else int(math.ceil(hi)) - 1
    if first is not None and last is not None:
        return f"after {first}-{last} steps ({_num(first * dt)}-{_num(last * dt)} s)"
    if first is not None:
        return f"after {first} steps ({_num(first * dt)} s)"
    return f"within {last} steps ({_num(last * dt)} s)"


def _conjunction(conds, names: Sequence[str], units: Sequence[str], dt: float) -> str:
    """The conditions of one path, merged per feature: ``"q >= 0.2 m and after 3 steps (0.15 s)"``."""
    parts = []
    for j in sorted({j for j, _, _ in conds}):
        lo = max((c for k, op, c in conds if k == j and op == ">="), default=None)
        hi = min((c for k, op, c in conds if k == j and op == "<"), default=None)
        if j == len(names):
            parts.append(_dwell_text(lo, hi, dt))
            continue
        unit = f" {units[j]}" if units[j] else ""
        if lo is not None and hi is not None:
            parts.append(f"{_num(lo)} <= {names[j]} < {_num(hi)}{unit}")
        else:
            parts.append(f"{names[j]} >= {_num(lo)}{unit}" if hi is None else f"{names[j]} < {_num(hi)}{unit}")
    return " and ".join(parts) if parts else "always"


def _guard_text(paths, names, units, dt) -> str | None:
    texts = [_conjunction(conds, names, units, dt) for conds in paths]
    if not texts:
        return None
    return texts[0] if len(texts) == 1 else " or ".join(f"({t})" for t in texts)


# --- nodes and edges -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class ModeNode:
    """One drawn mode: every key state emitting it merged.

    Attributes:
        mode, name, law: the mode index, its name and its action or law as text (newtons).
        steps, share: its steps in the fitted episodes and their share of all steps.
        dwell: ``[min, q10, q90, max]`` consecutive steps per stay (stays cut by an episode's end
            left out unless no stay of the mode ends in a switch); ``runs``: how many stays.
        key_states: ``[[key state, steps], ...]`` merged into it (empty without ``key_states``).
    """

    mode: int
    name: str
    law: str | None
    steps: int
    share: float
    dwell: list
    runs: int
    key_states: list = field(default_factory=list)

    def dwell_text(self, dt: float) -> str:
        lo, q10, q90, hi = self.dwell
        return (f"dwell {lo}-{hi} steps ({_num(lo * dt)}-{_num(hi * dt)} s)\n"
                f"10-90%: {q10}-{q90} steps ({_num(q10 * dt)}-{_num(q90 * dt)} s)")


@dataclass(frozen=True)
class ModeEdge:
    """An observed switch ``source -> target``: ``count`` times, its guard as text (None when the
    source's tree never predicts it: a rare switch) and the dwell range ``[min, max]`` it was taken at."""

    source: int
    target: int
    count: int
    guard: str | None
    dwell: list


def _dwell_stats(modes: np.ndarray, mode: int) -> tuple[list, int]:
    """``([min, q10, q90, max], stays)`` of the stays in ``mode`` (see :class:`ModeNode`)."""
    complete, cut = [], []
    for row in modes:
        change = np.flatnonzero(np.diff(row) != 0)
        starts, ends = np.r_[0, change + 1], np.r_[change, len(row) - 1]
        for s, e in zip(starts, ends):
            if row[s] == mode:
                (complete if e < len(row) - 1 else cut).append(e - s + 1)
    runs = np.array(complete or cut)
    q = [int(np.quantile(runs, p, method="inverted_cdf")) for p in (0.1, 0.9)]
    return [int(runs.min()), q[0], q[1], int(runs.max())], len(runs)


def _key_states(key_states: np.ndarray | None, modes: np.ndarray, mode: int) -> list:
    if key_states is None:
        return []
    ids, counts = np.unique(key_states[(modes == mode) & (key_states >= 0)], return_counts=True)
    return [[int(i), int(n)] for i, n in zip(ids, counts)]


def _nodes(modes, key_states, names, laws, max_nodes) -> list[ModeNode]:
    ids, counts = np.unique(modes, return_counts=True)
    kept = sorted(ids[np.argsort(-counts, kind="stable")[:max_nodes]].tolist())
    out = []
    for m in kept:
        steps = int((modes == m).sum())
        dwell, runs = _dwell_stats(modes, m)
        out.append(ModeNode(int(m), names.get(m, f"mode {m}"), laws.get(m), steps, steps / modes.size, dwell, runs,
                            _key_states(key_states, modes, m)))
    return out


# --- the diagram -----------------------------------------------------------------------------------------

def _as_map(value, what: str) -> dict:
    if value is None:
        return {}
    if isinstance(value, Mapping):
        return {int(k): str(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return {i: str(v) for i, v in enumerate(value)}
    raise ValueError(f"{what} must be a dict mode -> text or a list, got {type(value).__name__}")


def _check(modes, features, n_features: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    modes, features = np.asarray(modes), np.asarray(features, dtype=np.float64)
    if modes.ndim != 2 or not np.issubdtype(modes.dtype, np.integer):
        raise ValueError(f"modes must be an int array [E, T], got {modes.dtype} of shape {list(modes.shape)}")
    if features.ndim != 3 or features.shape[:2] != modes.shape:
        raise ValueError(f"features must be [E, T, F] with [E, T] = {list(modes.shape)}, got {list(features.shape)}")
    if n_features is not None and features.shape[2] != n_features:
        raise ValueError(f"features must have {n_features} entries per step, got {features.shape[2]}")
    if not np.isfinite(features).all():
        raise ValueError("features hold NaN or infinite values")
    if modes.shape[1] < 2:
        raise ValueError(f"episodes need at least 2 steps, got {modes.shape[1]}")
    return modes.astype(np.int64), features


def _steps(modes, features):
    """Per decision: ``(mode at t, [features at t + 1, dwell at t], mode at t + 1)``, flattened."""
    dwell = dwell_counts(modes)
    x = np.concatenate([features[:, 1:], dwell[:, :-1, None].astype(np.float64)], -1)
    return modes[:, :-1].reshape(-1), x.reshape(-1, x.shape[-1]), modes[:, 1:].reshape(-1)


@dataclass(frozen=True)
class GuardInputs:
    """What a diagram's guards read: the features' names and units, the step in s, and the dwell (or not)."""

    names: tuple
    units: tuple
    dt: float
    dwell: bool = True


class ModeDiagram:
    """The machine's modes and guarded switches, merged over dwell (see the module's docstring).

    Build it with :meth:`fit`; read it with :attr:`nodes`, :attr:`edges`, :attr:`coverage`,
    :meth:`caption`; check it with :meth:`predict` and :meth:`agreement` on held-out episodes; draw it
    with :meth:`to_dot` (Graphviz) or :meth:`plot` (matplotlib); store it with :meth:`to_dict`.

    Usage::

        diagram = ModeDiagram.fit(modes, features, ["q", "v", "d_hat"], ["m", "m/s", "N"], dt=0.05,
                                  key_states=keys, laws={0: "-2 N", 1: "u = -1.6 q - 3.0 v ...", 2: "+2 N"})
        diagram.agreement(held_out_modes, held_out_features)  # {"one_step": ..., "free_running": ...}
        render(diagram.to_dot(title="x axis", cycle=[2, 1, 0, 1]), "modes.svg")  # analysis.diagrams.render
        diagram.plot("modes.png", title="x axis", cycle=[2, 1, 0, 1])  # without Graphviz
    """

    def __init__(self, nodes, edges, trees, inputs: GuardInputs, episodes: int, steps: int):
        self.nodes, self.edges = list(nodes), list(edges)
        self.trees = {int(m): t for m, t in trees.items()}
        self.feature_names, self.feature_units = list(inputs.names), list(inputs.units)
        self.dt, self.episodes, self.steps, self.dwell = float(inputs.dt), int(episodes), int(steps), bool(inputs.dwell)

    @property
    def coverage(self) -> float:
        """The share of the fitted episodes' steps that the drawn nodes cover."""
        return sum(n.steps for n in self.nodes) / self.steps

    @classmethod
    def fit(cls, modes, features, feature_names: Sequence[str], feature_units: Sequence[str], dt: float,
            key_states=None, laws=None, max_nodes: int = 8, mode_names=None, min_leaf: int = 10,
            dwell: bool = True) -> "ModeDiagram":
        """Fits the diagram to episodes: ``modes`` int ``[E, T]``, ``features`` ``[E, T, F]`` in physical
        units named ``feature_names`` in ``feature_units``, ``dt`` seconds a step.

        ``key_states`` ``[E, T]`` (-1: not a key state) names what each node merges; ``laws`` and
        ``mode_names`` (dict mode -> text, or a list by mode) label the nodes. The ``max_nodes`` most
        visited modes are drawn; their guards learn only from switches between drawn modes.
        ``min_leaf``: fewest steps a guard's leaf may hold; ``dwell=False``: guards read the features only.
        """
        modes, features = _check(modes, features, len(feature_names))
        if len(feature_units) != len(feature_names) or _DWELL in feature_names:
            raise ValueError(f"feature_units must match feature_names ({len(feature_names)}) and no feature may be "
                             f"called {_DWELL!r}, got {list(feature_names)} in {list(feature_units)}")
        if isinstance(max_nodes, bool) or not isinstance(max_nodes, int) or max_nodes < 1 or not float(dt) > 0:
            raise ValueError(f"max_nodes must be an int >= 1 and dt > 0, got {max_nodes!r} and {dt!r}")
        ks = None if key_states is None else np.asarray(key_states, dtype=np.int64)
        if ks is not None and ks.shape != modes.shape:
            raise ValueError(f"key_states must have the shape of modes {list(modes.shape)}, got {list(ks.shape)}")
        nodes = _nodes(modes, ks, _as_map(mode_names, "mode_names"), _as_map(laws, "laws"), max_nodes)
        drawn = np.array([n.mode for n in nodes])
        source, x, target = _steps(modes, features)
        keep = np.isin(source, drawn) & np.isin(target, drawn)
        columns = range(x.shape[1] if dwell else x.shape[1] - 1)
        trees = {m: GuardTree.fit(x[keep & (source == m)], target[keep & (source == m)], default=m, min_leaf=min_leaf,
                                  columns=columns) for m in drawn.tolist() if (keep & (source == m)).any()}
        edges = _edges(source[keep], x[keep], target[keep], trees, list(feature_names), list(feature_units), dt)
        inputs = GuardInputs(tuple(feature_names), tuple(feature_units), float(dt), bool(dwell))
        return cls(nodes, edges, trees, inputs, modes.shape[0], modes.size)

    @property
    def modes(self) -> list[int]:
        """The drawn modes, in index order."""
        return [n.mode for n in self.nodes]

    def _next(self, current: np.ndarray, x: np.ndarray) -> np.ndarray:
        """The next mode of each row from its current mode and ``[features, dwell]`` (-1: not drawn)."""
        out = np.full(len(current), -1, dtype=np.int64)
        for m in self.modes:
            rows = current == m
            if rows.any():
                out[rows] = self.trees[m].predict(x[rows]) if m in self.trees else m
        return out

    def predict(self, modes_start, features) -> np.ndarray:
        """Runs the diagram alone: from the first modes ``[E]`` and the episodes' features ``[E, T, F]``,
        the predicted modes ``[E, T]`` (-1 throughout an episode that starts in a mode not drawn)."""
        start = np.asarray(modes_start, dtype=np.int64).reshape(-1)
        _, features = _check(np.zeros(np.shape(features)[:2], dtype=np.int64), features, len(self.feature_names))
        if len(start) != features.shape[0]:
            raise ValueError(f"modes_start must have one mode per episode ({features.shape[0]}), got {len(start)}")
        pred = np.empty(features.shape[:2], dtype=np.int64)
        pred[:, 0] = np.where(np.isin(start, self.modes), start, -1)
        dwell = np.ones(len(start))
        for t in range(1, features.shape[1]):
            pred[:, t] = self._next(pred[:, t - 1], np.column_stack([features[:, t], dwell]))
            dwell = np.where(pred[:, t] == pred[:, t - 1], dwell + 1, 1)
        return pred

    def agreement(self, modes, features) -> dict:
        """Shares of steps 1..T-1 where the diagram's mode is the machine's: ``one_step`` (from the
        machine's actual mode and dwell), ``free_running`` (:meth:`predict` from the first mode), and for
        reference ``persistence`` (the one-step share of "the mode never changes") and ``switch_recall``
        (the share of the machine's switches the one-step prediction gets right)."""
        modes, features = _check(modes, features, len(self.feature_names))
        source, x, target = _steps(modes, features)
        one = self._next(source, x) == target
        free = self.predict(modes[:, 0], features)[:, 1:] == modes[:, 1:]
        switches = source != target
        return {"one_step": float(one.mean()), "free_running": float(free.mean()),
                "persistence": float((~switches).mean()),
                "switch_recall": float(one[switches].mean()) if switches.any() else None,
                "steps": int(one.size), "episodes": int(modes.shape[0])}

    def node(self, mode: int) -> ModeNode:
        return next(n for n in self.nodes if n.mode == mode)

    def caption(self, cycle: Sequence[int] | None = None) -> str:
        """A sentence that says what is drawn: nodes, merges, edges, and the cycle (or that none was found)."""
        return _caption(self, _check_cycle(self, cycle))

    def to_dot(self, title: str | None = None, cycle: Sequence[int] | None = None) -> pydot.Dot:
        """The diagram as a pydot graph; the edges of ``cycle`` (modes, e.g. ``[2, 1, 0, 1]``) in
        :data:`CYCLE_COLOR` with pen width :data:`CYCLE_PENWIDTH`."""
        return _to_dot(self, title, _check_cycle(self, cycle))

    def plot(self, path=None, title: str | None = None, cycle: Sequence[int] | None = None) -> Figure:
        """Draws the diagram with networkx positions and matplotlib (no Graphviz), saved to ``path``
        (png, svg or pdf by its suffix) when given; returns the figure."""
        return _plot(self, path, title, _check_cycle(self, cycle))

    def to_dict(self) -> dict:
        """JSON-safe: nodes, edges, the guard trees and what they read."""
        return {"kind": _KIND, "version": _VERSION, "feature_names": self.feature_names,
                "feature_units": self.feature_units, "dt": self.dt, "coverage": self.coverage,
                "episodes": self.episodes, "steps": self.steps, "dwell": self.dwell,
                "nodes": [asdict(n) for n in self.nodes], "edges": [asdict(e) for e in self.edges],
                "trees": {str(m): t.root for m, t in self.trees.items()}}

    @classmethod
    def from_dict(cls, data: dict) -> "ModeDiagram":
        """The diagram :meth:`to_dict` wrote (a mapping of another kind is refused by name)."""
        if not isinstance(data, Mapping) or data.get("kind") != _KIND or data.get("version") != _VERSION:
            raise ValueError(f"not a mode diagram of version {_VERSION}: kind {data.get('kind')!r}"
                             if isinstance(data, Mapping) else "a mode diagram must be a dict")
        missing = [k for k in _FIELDS if k not in data]
        if missing:
            raise ValueError(f"mode diagram lacks the fields {missing}")
        try:
            nodes = [ModeNode(**n) for n in data["nodes"]]
            edges = [ModeEdge(**e) for e in data["edges"]]
            for root in data["trees"].values():
                GuardTree.check(root, len(data["feature_names"]) + 1)
            trees = {int(m): GuardTree(root) for m, root in data["trees"].items()}
        except (TypeError, ValueError, AttributeError) as err:
            raise ValueError(f"mode diagram has malformed nodes, edges or trees: {err}") from err
        inputs = GuardInputs(tuple(data["feature_names"]), tuple(data["feature_units"]), data["dt"], data["dwell"])
        return cls(nodes, edges, trees, inputs, data["episodes"], data["steps"])

    def save(self, path) -> Path:
        """Writes :meth:`to_dict` as JSON to ``path`` (atomically)."""
        return _atomic(Path(path), lambda f: f.write(json.dumps(self.to_dict(), indent=1).encode()))

    @classmethod
    def load(cls, path) -> "ModeDiagram":
        return cls.from_dict(json.loads(Path(path).read_text()))


def _edges(source, x, target, trees, names, units, dt) -> list[ModeEdge]:
    out = []
    pairs, counts = np.unique(np.stack([source, target], 1)[source != target], axis=0, return_counts=True)
    for (a, b), n in zip(pairs.tolist(), counts.tolist()):
        paths = [conds for conds, leaf in trees[a].paths() if leaf["mode"] == b] if a in trees else []
        taken = x[(source == a) & (target == b), -1]
        out.append(ModeEdge(int(a), int(b), int(n), _guard_text(paths, names, units, dt),
                            [int(taken.min()), int(taken.max())]))
    return out


def _check_cycle(diagram: ModeDiagram, cycle) -> list[int] | None:
    if cycle is None or len(cycle) == 0:
        return None
    cycle = [int(m) for m in cycle]
    if len(cycle) < 2 or any(m not in diagram.modes for m in cycle) or any(
            a == b for a, b in zip(cycle, cycle[1:] + cycle[:1])):
        raise ValueError(f"cycle must list >= 2 drawn modes {diagram.modes}, none twice in a row, got {cycle}")
    return cycle


def _cycle_edges(cycle) -> set:
    return set() if cycle is None else set(zip(cycle, cycle[1:] + cycle[:1]))


def _names(diagram, modes) -> str:
    return " -> ".join(diagram.node(m).name for m in modes)


def _caption(diagram: ModeDiagram, cycle) -> str:
    merged = [f"{n.name}: K" + ", K".join(str(k) for k, _ in n.key_states) for n in diagram.nodes if n.key_states]
    reads = ", ".join(diagram.feature_names) + (" and the dwell so far" if diagram.dwell else "")
    text = (f"Mode diagram: {len(diagram.nodes)} modes drawn, covering {100 * diagram.coverage:.1f}% of the "
            f"{diagram.steps} steps of {diagram.episodes} episodes. Each node is one mode"
            + (f", merging the key states that emit it ({'; '.join(merged)})" if merged else "")
            + f", with its action in newtons, its dwell range in steps and seconds (dt = {_num(diagram.dt)} s) "
            "and its share of steps. Each edge is a switch seen in the data, labelled with its guard in the env's "
            f"units (learned by a depth-2 tree per mode over {reads}) and how often it was taken")
    if any(e.guard is None for e in diagram.edges):
        text += "; dashed grey edges are switches that no guard predicts"
    if cycle is None:
        return text + ". No cycle found."
    return text + (f". The cycle {_names(diagram, cycle + cycle[:1])} is drawn in {CYCLE_COLOR} "
                   f"(edges of width {_num(CYCLE_PENWIDTH)}).")


def _node_label(node: ModeNode, dt: float) -> str:
    lines = [node.name, node.law or "", node.dwell_text(dt), f"share {100 * node.share:.1f}% of steps"]
    if node.key_states:
        lines.append("merges K" + ", K".join(str(k) for k, _ in node.key_states))
    return "\n".join(line for line in lines if line)


def _edge_style(edge: ModeEdge | None, on_cycle: bool) -> dict:
    color = CYCLE_COLOR if on_cycle else ("grey50" if edge is not None and edge.guard is None else "black")
    style = "dashed" if edge is None or edge.guard is None else "solid"
    guard = "no guard learned" if edge is None or edge.guard is None else edge.guard.replace(" or ", "\nor ")
    label = "cycle (not observed)" if edge is None else f"{guard}\n{edge.count}x"
    return {"color": color, "style": style, "label": label,
            "penwidth": _num(CYCLE_PENWIDTH if on_cycle else 1.5)}


def _to_dot(diagram: ModeDiagram, title, cycle) -> pydot.Dot:
    dot = pydot.Dot(graph_type="digraph", rankdir="LR", labelloc="t", label=title or "Mode diagram")
    for n in diagram.nodes:
        dot.add_node(pydot.Node(f"m{n.mode}", label=_node_label(n, diagram.dt), shape="box", style="rounded",
                                fontsize="10"))
    on_cycle = _cycle_edges(cycle)
    seen = {(e.source, e.target): e for e in diagram.edges}
    for a, b in list(seen) + sorted(on_cycle - set(seen)):
        dot.add_edge(pydot.Edge(f"m{a}", f"m{b}", fontsize="9", **_edge_style(seen.get((a, b)), (a, b) in on_cycle)))
    return dot


# --- the matplotlib drawing ------------------------------------------------------------------------------

_FONT, _CHAR_IN = 7.5, 0.053  # node font size, and a character's width at it in inches


def _box_width(labels: dict) -> float:
    """The widest node's width in inches."""
    return max(_CHAR_IN * max(len(line) for line in label.split("\n")) for label in labels.values()) + 0.2


def _positions(diagram: ModeDiagram, labels: dict) -> dict:
    """Node centres in inches: up to 4 modes in a row by index (networkx's multipartite layout), more on a circle."""
    graph = nx.DiGraph()
    graph.add_nodes_from((m, {"layer": i}) for i, m in enumerate(diagram.modes))
    spacing = _box_width(labels) + 1.0
    if len(graph) <= 4:
        pos = nx.multipartite_layout(graph, subset_key="layer", align="vertical", scale=1.0)
        order = sorted(pos, key=lambda m: pos[m][0])
        return {m: np.array([spacing * i, 0.0]) for i, m in enumerate(order)}
    radius = spacing * len(graph) / (2 * np.pi) + 1.0
    return {m: radius * p for m, p in nx.circular_layout(graph).items()}


def _curve(p0: np.ndarray, p1: np.ndarray, rad: float = 0.45) -> np.ndarray:
    """Points [200, 2] of the quadratic curve from ``p0`` to ``p1`` bowed by ``rad`` (matplotlib's arc3:
    control point ``mid + rad * (dy, -dx)``): a switch and its reverse bow to opposite sides."""
    d = p1 - p0
    control = 0.5 * (p0 + p1) + rad * np.array([d[1], -d[0]])
    t = np.linspace(0, 1, 200)[:, None]
    return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * control + t ** 2 * p1


def _outside(points: np.ndarray, centre: np.ndarray, half: np.ndarray) -> np.ndarray:
    return (np.abs(points - centre) > half).any(1)


def _draw_edge(ax, pos, half, a, b, style: dict) -> np.ndarray:
    """Draws the edge ``a -> b`` between the node boxes (half sizes ``half``, inches); returns its label's corners."""
    curve = _curve(pos[a], pos[b])
    curve = curve[_outside(curve, pos[a], half[a]) & _outside(curve, pos[b], half[b])]
    color = {"grey50": "0.5"}.get(style["color"], style["color"])
    lw, ls = float(style["penwidth"]), "--" if style["style"] == "dashed" else "-"
    ax.plot(curve[:-1, 0], curve[:-1, 1], color=color, lw=lw, ls=ls, zorder=1)
    ax.annotate("", xy=curve[-1], xytext=curve[-12], zorder=2, arrowprops=dict(
        arrowstyle="-|>,head_length=0.8,head_width=0.4", color=color, lw=lw, shrinkA=0, shrinkB=0))
    mid = _curve(pos[a], pos[b])[100]
    ax.text(*mid, style["label"], ha="center", va="center", fontsize=_FONT - 0.5, color=color, zorder=3,
            bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="none", alpha=0.9))
    half_label = 0.5 * _CHAR_IN * max(map(len, style["label"].split("\n"))) + 0.1
    return np.array([mid + (dx, dy) for dx in (-half_label, half_label) for dy in (-0.3, 0.3)])


def _legend(ax, diagram, cycle) -> None:
    handles = [Line2D([], [], color="black", lw=1.5, label="switch: its guard in the env's units, times taken")]
    if any(e.guard is None for e in diagram.edges):
        handles.append(Line2D([], [], color="0.5", lw=1.5, ls="--", label="switch no guard predicts"))
    if cycle is not None:
        handles.append(Line2D([], [], color=CYCLE_COLOR, lw=CYCLE_PENWIDTH, label="cycle " + _names(diagram, cycle)))
    ax.legend(handles=handles, fontsize=7, loc="lower left", bbox_to_anchor=(0.0, 1.0), frameon=False)


def _boxes(fig: Figure, ax, pos: dict, labels: dict) -> dict:
    """Draws the node boxes; their half sizes in inches, measured on the text (1 data unit = 1 inch)."""
    renderer = FigureCanvasAgg(fig).get_renderer()
    half = {}
    for m, label in labels.items():
        text = ax.text(*pos[m], label, ha="center", va="center", fontsize=_FONT, zorder=4,
                       bbox=dict(boxstyle="round,pad=0.5", fc="white", ec="black"))
        extent = text.get_window_extent(renderer)
        half[m] = np.array([extent.width, extent.height]) / fig.dpi / 2 + 0.5 * _FONT / 72 + 0.04
    return half


def _frame(fig: Figure, ax, points: np.ndarray) -> None:
    """Sizes the figure to hold ``points`` (inches) at 1 data unit = 1 inch, with room for legend and caption."""
    lo, hi = points.min(0) - 0.5, points.max(0) + 0.5
    width, height = max(hi[0] - lo[0], 7.0), hi[1] - lo[1]
    fig.set_size_inches(width, height + 1.6)
    ax.set_position((0.0, 0.8 / (height + 1.6), 1.0, height / (height + 1.6)))
    centre = 0.5 * (lo + hi)
    ax.set_xlim(centre[0] - width / 2, centre[0] + width / 2)
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_axis_off()


def _plot(diagram: ModeDiagram, path, title, cycle) -> Figure:
    labels = {n.mode: _node_label(n, diagram.dt) for n in diagram.nodes}
    pos = _positions(diagram, labels)
    fig = Figure(figsize=(8, 6))
    ax = fig.add_subplot()
    half = _boxes(fig, ax, pos, labels)
    on_cycle, seen = _cycle_edges(cycle), {(e.source, e.target): e for e in diagram.edges}
    labels_at = [_draw_edge(ax, pos, half, a, b, _edge_style(seen.get((a, b)), (a, b) in on_cycle))
                 for a, b in list(seen) + sorted(on_cycle - set(seen))]
    corners = np.array([pos[m] + sign * half[m] for m in pos for sign in (-1, 1)])
    _frame(fig, ax, np.concatenate([corners, *labels_at]))
    _legend(ax, diagram, cycle)
    fig.suptitle(title or "Mode diagram", fontsize=10)
    fig.text(0.03, 0.02, diagram.caption(cycle), fontsize=7, ha="left", va="bottom", wrap=True)
    if path is not None:
        path = Path(path)
        _atomic(path, lambda f: fig.savefig(f, format=path.suffix.lstrip(".") or "png", dpi=110))
    return fig


def _atomic(path: Path, write) -> Path:
    """Writes through a temporary file beside ``path`` renamed over it (no half-written file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
