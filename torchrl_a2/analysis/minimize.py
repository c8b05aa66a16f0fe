"""Minimization of an incompletely specified Moore machine (Paull & Unger's problem).

Two raw states are *compatible* when no recorded evidence tells them apart; unlike
equivalence, compatibility is not transitive, and finding the fewest groups is NP-hard.
A valid reduction is a *closed cover*: a partition of the states into blocks whose members
are pairwise compatible, emit one action, and, for every observation, send all their
recorded successors into one block. The steps:

1. **Incompatibility.** States with different actions are incompatible; a pair is
   incompatible when, on some shared observation, its recorded successors are. Only pairs
   that share an observation (and an action) are ever constrained, so they are enumerated
   per observation and the incompatibility is propagated backwards over them by one
   breadth-first search.
2. **Lower bound.** States of different actions are pairwise incompatible, so a maximum
   clique of the incompatibility graph is the sum of the maximum cliques within each
   action class (exact branch and bound, small in practice).
3. **Upper bound.** Evidence-driven state merging with closure (as in blue-fringe / EDSM
   DFA identification): states in decreasing order of evidence either join the existing
   block that shares the most recorded transitions with them, with all successor merges the
   closure forces and a rollback when they conflict, or open a block. A merge without shared
   evidence is deferred until the evidence is in; states the data leaves free (any block of
   their action is consistent) are placed last, by the observation groups of the confident
   blocks (a wrong choice costs observation groups, not states). States without a recorded
   action (initial states) are placed after the evidence phase. A final pass merges whole
   blocks.
4. **Exact residue.** When the bounds differ, a SAT model (Heule & Verwer style colouring
   with transition variables, restricted by action class, the clique fixing colours to break
   symmetry) asks for a closed cover with ``lower bound + k`` blocks, k = 0, 1, ...: a model
   improves the upper bound, an UNSAT answer raises the lower bound; both under a time limit.
5. **Observation groups.** With the state blocks fixed, two raw observations are
   compatible when, from every block where both were recorded, they lead to the same block
   (unrecorded entries are don't-cares). The observation incompatibility graph is coloured
   greedily, most constrained first, into the colour that shares the most entries; single
   raw states are then moved between blocks of their action where the closure allows and
   the observation groups agree better, and the observations regrouped, while the groups
   shrink. A greedy clique gives the lower bound (for the chosen state blocks).

The greedy pairwise merging without a closure check used in the public QBN code is *not*
used: it can merge two states whose successors must stay apart, producing a machine that
is not even deterministic.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import breadth_first_order

from ._codes import unique_int, unique_inverse
from .moore import MooreMachine
from .reduced import ReducedMooreMachine

__all__ = ["minimize", "incompatible_pairs", "state_lower_bound", "closed_partition_is_valid"]


# ====================================================================== pair enumeration
@dataclass
class _Constraints:
    """Pairs of potentially compatible states sharing a recorded observation.

    ``p < q`` are the sources, ``p_next``/``q_next`` their successors on that observation
    (only pairs with different successors are kept: equal ones constrain nothing).
    """

    p: np.ndarray
    q: np.ndarray
    p_next: np.ndarray
    q_next: np.ndarray


def _pairs_in_runs(keys_sorted: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All index pairs ``i < j`` within runs of equal values of a sorted array."""
    n = len(keys_sorted)
    if n < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    change = np.flatnonzero(keys_sorted[1:] != keys_sorted[:-1]) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [n]])
    run_end = np.repeat(ends, ends - starts)
    count = run_end - np.arange(n) - 1
    total = int(count.sum())
    i = np.repeat(np.arange(n), count)
    offset = np.repeat(np.cumsum(count) - count, count)
    j = i + 1 + (np.arange(total) - offset)
    return i, j


def _shared_observation_constraints(machine: MooreMachine, max_group: int | None = None) -> _Constraints:
    """Constraint pairs; with ``max_group``, only the ``max_group`` states of most evidence
    per (observation, action) are paired (the pairs grow quadratically with a code's
    frequency; a subset keeps every derived incompatibility, and so the bound, valid)."""
    act = machine.state_action
    src, obs, dst = machine.transition_state, machine.transition_observation, machine.transition_next
    n_act = machine.n_actions + 1
    defined = act[src] >= 0
    # Pairs of defined-action sources with the same action and observation.
    idx = np.flatnonzero(defined)
    key = obs[idx] * n_act + act[src[idx]]
    if max_group is not None:
        evidence = np.bincount(src, minlength=machine.n_states)[src[idx]]
        order = np.lexsort((-evidence, key))
        key_sorted = key[order]
        head = np.ones(len(order), dtype=bool)
        head[1:] = key_sorted[1:] != key_sorted[:-1]
        run_start = np.maximum.accumulate(np.where(head, np.arange(len(order)), 0))
        keep = (np.arange(len(order)) - run_start) < max_group
        order = idx[order[keep]]
    else:
        order = idx[np.argsort(key, kind="stable")]
    i, j = _pairs_in_runs(obs[order] * n_act + act[src[order]])
    a, b = order[i], order[j]
    # Pairs with a don't-care source (few: initial states): with every source on that observation.
    dc = np.flatnonzero(~defined)
    if len(dc):
        by_obs = np.argsort(obs, kind="stable")
        sorted_obs = obs[by_obs]
        lo = np.searchsorted(sorted_obs, obs[dc], "left")
        hi = np.searchsorted(sorted_obs, obs[dc], "right")
        counts = hi - lo
        rep = np.repeat(dc, counts)
        pos = np.repeat(lo, counts) + (np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts))
        other = by_obs[pos]
        keep = (other != rep) & ~((~defined[other]) & (other < rep))  # dc-dc pairs once
        a = np.concatenate([a, rep[keep]])
        b = np.concatenate([b, other[keep]])
    p, q, pn, qn = src[a], src[b], dst[a], dst[b]
    swap = p > q
    p, q = np.where(swap, q, p), np.where(swap, p, q)
    pn, qn = np.where(swap, qn, pn), np.where(swap, pn, qn)
    keep = pn != qn
    return _Constraints(p[keep], q[keep], pn[keep], qn[keep])


def _incompatible_from_constraints(machine: MooreMachine, c: _Constraints) -> tuple[np.ndarray, np.ndarray]:
    act = machine.state_action
    n = np.int64(machine.n_states)
    if len(c.p) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pair_key = c.p * n + c.q
    lo, hi = np.minimum(c.p_next, c.q_next), np.maximum(c.p_next, c.q_next)
    next_key = lo * n + hi
    a_lo, a_hi = act[lo], act[hi]
    base = (a_lo >= 0) & (a_hi >= 0) & (a_lo != a_hi)
    # Successor pairs that are themselves potentially compatible propagate incompatibility.
    linked = ~base
    all_keys = np.concatenate([pair_key, next_key[linked]])
    first, inverse = unique_inverse(all_keys)
    nodes = all_keys[first]
    n_nodes = len(nodes)
    pair_node, next_node = inverse[: len(pair_key)], inverse[len(pair_key):]
    base_nodes = unique_int(pair_node[base])
    if len(base_nodes) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    root = n_nodes  # a virtual source linked to every directly incompatible pair
    rows = np.concatenate([next_node, np.full(len(base_nodes), root)])
    cols = np.concatenate([pair_node[linked], base_nodes])
    graph = sparse.csr_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(n_nodes + 1, n_nodes + 1))
    reached = breadth_first_order(graph, root, directed=True, return_predecessors=False)
    reached = np.sort(reached[reached != root])
    keys = nodes[reached]
    return keys // n, keys % n


def incompatible_pairs(machine: MooreMachine, max_group: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Incompatible pairs ``(p, q)``, ``p < q``, among states of the same (or no) action.

    Pairs of states with different recorded actions are incompatible by definition and are
    not listed. ``max_group`` limits the pairs examined per (observation, action) to the
    states of most evidence: the pairs found are then a (still proven) subset.
    """
    return _incompatible_from_constraints(machine, _shared_observation_constraints(machine, max_group))


# ====================================================================== cliques
class _BudgetExceeded(Exception):
    pass


def _max_clique(adjacency: list[int], budget: int) -> tuple[list[int], bool]:
    """Maximum clique of a graph given as bitset adjacency (Tomita-style colour bound).

    Returns (clique, exact); ``exact`` is False when the node budget ran out.
    """
    n = len(adjacency)
    best: list[int] = []
    calls = 0

    def colour_order(candidates: int) -> list[tuple[int, int]]:
        out = []
        colour = 0
        uncoloured = candidates
        while uncoloured:
            colour += 1
            q = uncoloured
            while q:
                v = (q & -q).bit_length() - 1
                q &= ~adjacency[v] & ~(1 << v)
                uncoloured &= ~(1 << v)
                out.append((v, colour))
        return out

    def expand(clique: list[int], candidates: int) -> None:
        nonlocal best, calls
        calls += 1
        if calls > budget:
            raise _BudgetExceeded
        for v, colour in reversed(colour_order(candidates)):
            if len(clique) + colour <= len(best):
                return
            clique.append(v)
            sub = candidates & adjacency[v]
            if sub:
                expand(clique, sub)
            elif len(clique) > len(best):
                best = list(clique)
            clique.pop()
            candidates &= ~(1 << v)

    try:
        expand([], (1 << n) - 1)
        return best, True
    except _BudgetExceeded:
        return best, False


def _class_cliques(machine: MooreMachine, ip: np.ndarray, iq: np.ndarray, budget: int = 20000):
    """Per action class: a maximum (or large) clique of pairwise incompatible states."""
    act = machine.state_action
    same = (act[ip] >= 0) & (act[ip] == act[iq])
    ip, iq = ip[same], iq[same]
    cliques: dict[int, list[int]] = {}
    exact = True
    classes = unique_int(act[act >= 0])
    for c in classes:
        cliques[int(c)] = [int(np.flatnonzero(act == c)[0])]
    if len(ip) == 0:
        return cliques, exact
    order = np.argsort(act[ip], kind="stable")
    ip, iq = ip[order], iq[order]
    cls = act[ip]
    bounds = np.flatnonzero(np.diff(cls)) + 1
    for sel_p, sel_q in zip(np.split(ip, bounds), np.split(iq, bounds)):
        c = int(act[sel_p[0]])
        both = np.concatenate([sel_p, sel_q])
        first, local = unique_inverse(both)
        nodes = both[first]
        lp, lq = local[: len(sel_p)], local[len(sel_p):]
        degree = np.bincount(np.concatenate([lp, lq]), minlength=len(nodes))
        # Highest degree first: the colour bound then prunes early.
        rank = np.empty(len(nodes), np.int64)
        rank[np.argsort(-degree, kind="stable")] = np.arange(len(nodes))
        lp, lq = rank[lp], rank[lq]
        adjacency = [0] * len(nodes)
        for a, b in zip(lp.tolist(), lq.tolist()):
            adjacency[a] |= 1 << b
            adjacency[b] |= 1 << a
        clique, ok = _max_clique(adjacency, budget)
        exact &= ok
        by_rank = np.argsort(rank)
        if len(clique) >= len(cliques[c]):
            cliques[c] = sorted(int(nodes[by_rank[v]]) for v in clique)
    return cliques, exact


def state_lower_bound(machine: MooreMachine) -> int:
    """A proven lower bound on the states of any closed cover: the incompatibility clique."""
    ip, iq = incompatible_pairs(machine)
    cliques, _ = _class_cliques(machine, ip, iq)
    return max(1, sum(len(v) for v in cliques.values())) if machine.n_states else 0


# ====================================================================== closed merging
class _ClosedMerger:
    """Union-find over raw states whose merges carry their closure, with rollback.

    Each block (root) keeps its action (-1: none yet) and its transition table
    ``observation -> some member's recorded successor``; merging two blocks merges, for
    every observation both have, their successor blocks too. A conflict (two actions in one
    block) aborts the merge; the undo log restores the state exactly.
    """

    def __init__(self, machine: MooreMachine):
        n = machine.n_states
        self.parent = list(range(n))
        self.size = [1] * n
        self.action = machine.state_action.tolist()
        self.red = [False] * n
        tables: list[dict] = [dict() for _ in range(n)]
        for s, o, d in zip(machine.transition_state.tolist(), machine.transition_observation.tolist(),
                           machine.transition_next.tolist()):
            tables[s][o] = d
        self.table = tables

    def find(self, x: int) -> int:
        parent = self.parent
        while parent[x] != x:
            x = parent[x]
        return x

    def merge(self, a: int, b: int, log: list) -> int:
        """Merges the blocks of ``a`` and ``b`` with their closure.

        Returns the evidence (shared observations plus agreeing actions of the merges the
        closure forces), or -1 on a conflict; ``log`` then holds what :meth:`undo` needs (the caller must undo).
        """
        parent, action, table, size, red, find = self.parent, self.action, self.table, self.size, self.red, self.find
        # The requested pair itself is no evidence: only what the closure meets counts.
        ra, rb = find(a), find(b)
        if ra == rb:
            return 0
        score = -1 if action[ra] >= 0 and action[rb] >= 0 else 0
        stack = [(a, b)]
        while stack:
            x, y = stack.pop()
            x, y = find(x), find(y)
            if x == y:
                continue
            ax, ay = action[x], action[y]
            if ax >= 0 and ay >= 0:
                if ax != ay:
                    return -1
                score += 1
            tx, ty = table[x], table[y]
            if len(tx) < len(ty) or (len(tx) == len(ty) and size[x] < size[y]):
                x, y, tx, ty, ax, ay = y, x, ty, tx, ay, ax
            parent[y] = x
            log.append((0, y, 0))
            if ax < 0 <= ay:
                action[x] = ay
                log.append((1, x, ax))
            if red[y] and not red[x]:
                red[x] = True
                log.append((2, x, False))
            size[x] += size[y]
            log.append((3, x, size[y]))
            for o, d in ty.items():
                e = tx.get(o)
                if e is None:
                    tx[o] = d
                    log.append((4, x, o))
                else:
                    score += 1
                    # Cheap early exit on a direct action conflict of the successors.
                    ad, ae = action[find(d)], action[find(e)]
                    if ad >= 0 and ae >= 0 and ad != ae:
                        return -1
                    stack.append((d, e))
        return score

    def undo(self, log: list) -> None:
        parent, action, table, size, red = self.parent, self.action, self.table, self.size, self.red
        for kind, x, v in reversed(log):
            if kind == 0:
                parent[x] = x
            elif kind == 1:
                action[x] = v
            elif kind == 2:
                red[x] = v
            elif kind == 3:
                size[x] -= v
            else:
                del table[x][v]
        log.clear()

    def trial(self, a: int, b: int) -> int:
        log: list = []
        score = self.merge(a, b, log)
        self.undo(log)
        return score

    def commit(self, a: int, b: int) -> list:
        log: list = []
        score = self.merge(a, b, log)
        if score < 0:
            self.undo(log)
            raise RuntimeError("internal error: committed merge conflicts")
        return log

    def roots(self) -> np.ndarray:
        return np.array([self.find(x) for x in range(len(self.parent))], dtype=np.int64)


class _Blocks:
    """The 'red' blocks of a merger: those holding a placed state, with placement moves."""

    def __init__(self, merger: _ClosedMerger):
        self.m = merger
        self.reds: set[int] = set()

    def refresh(self, log: list) -> None:
        find, reds = self.m.find, self.reds
        for kind, y, _ in log:
            if kind == 0 and y in reds:
                reds.discard(y)
                reds.add(find(y))

    def candidates(self, c: int) -> list[int]:
        action = self.m.action
        if c < 0:
            return sorted(self.reds)
        return sorted(r for r in self.reds if action[r] == c or action[r] < 0)

    def placed(self, v: int) -> bool:
        return self.m.red[self.m.find(v)]

    def best_merge(self, v: int) -> tuple[int, int]:
        m = self.m
        rv = m.find(v)
        best_r, best_s = -1, -1
        for r in self.candidates(m.action[rv]):
            s = m.trial(r, rv)
            # Ties: the larger block (more evidence that it is a real state).
            if s > best_s or (s == best_s and s >= 0 and m.size[r] > m.size[best_r]):
                best_r, best_s = r, s
        return best_r, best_s

    def merge(self, r: int, v: int) -> None:
        self.refresh(self.m.commit(r, v))

    def promote(self, v: int) -> None:
        rv = self.m.find(v)
        self.m.red[rv] = True
        self.reds.add(rv)

    def place_by_observations(self, machine: MooreMachine, states: list[int]) -> None:
        """Places states no transition ties to a block (any block of their action is
        consistent): by the observation groups of the blocks placed so far (a wrong choice
        costs observation groups, not states), then by evidence and size."""
        m = self.m
        todo = [v for v in states if not self.placed(v)]
        if not todo:
            return
        roots = m.roots()
        prefer = _ObservationEvidence(machine, roots, np.array(m.red, dtype=bool)[roots])
        for v in todo:
            if self.placed(v):
                continue
            rv = m.find(v)
            best_key, best_r = None, -1
            for r in self.candidates(m.action[rv]):
                s = m.trial(r, rv)
                if s < 0:
                    continue
                key = (prefer.score(v, r), s, m.size[r])
                if best_key is None or key > best_key:
                    best_key, best_r = key, r
            if best_r >= 0:
                self.merge(best_r, v)
            else:
                self.promote(v)


def _greedy_closed_partition(machine: MooreMachine, deadline: float) -> tuple[np.ndarray, np.ndarray]:
    """Evidence-driven merging with closure.

    Returns a block label per raw state and the mask of the states placed on evidence
    (before the states the data leaves free were placed).
    """
    m = _ClosedMerger(machine)
    blocks = _Blocks(m)
    out_degree = np.array([len(t) for t in m.table])
    in_degree = np.bincount(machine.transition_next, minlength=machine.n_states)
    evidence = out_degree + in_degree
    # States without a recorded action (initial states) go last: placed early, they would
    # take the action of whatever block they meet first and then block the right merges.
    dont_care = machine.state_action < 0
    order = np.lexsort((np.arange(machine.n_states), -evidence, dont_care))
    order, late = order[~dont_care[order]].tolist(), order[dont_care[order]].tolist()
    deferred = []
    for v in order:
        if blocks.placed(v):
            continue
        r, s = blocks.best_merge(v)
        if s > 0:
            blocks.merge(r, v)
        elif s == 0:
            deferred.append(v)  # consistent somewhere, but no evidence yet
        else:
            blocks.promote(v)
    # Deferred states, now that the evidence of the others is in.
    progress = True
    while deferred and progress:
        progress, still = False, []
        for v in deferred:
            if blocks.placed(v):
                continue
            r, s = blocks.best_merge(v)
            if s > 0:
                blocks.merge(r, v)
                progress = True
            elif s < 0:
                blocks.promote(v)
                progress = True
            else:
                still.append(v)
        deferred = still
    # Don't-care states carry much evidence (an initial state has a transition per
    # episode): place them on it before the free states can take their places.
    for v in late:
        if not blocks.placed(v):
            r, s = blocks.best_merge(v)
            blocks.merge(r, v) if s >= 0 else blocks.promote(v)
    roots = m.roots()
    confident = np.array(m.red, dtype=bool)[roots]
    blocks.place_by_observations(machine, deferred)
    _merge_blocks(m, blocks.reds, deadline)
    return m.roots(), confident


def _repair_for_observations(machine: MooreMachine, labels: np.ndarray, confident: np.ndarray,
                             deadline: float) -> np.ndarray:
    """Re-places, in a closed cover, the states placed without evidence.

    The confident states keep their blocks (merging subsets of a closed cover's blocks
    stays inside it); the others are placed again by observation evidence. The result is a
    closed cover; it may have more blocks than ``labels`` (the caller keeps the better).
    """
    m = _ClosedMerger(machine)
    blocks = _Blocks(m)
    first_of: dict[int, int] = {}
    for v in np.flatnonzero(confident).tolist():
        b = int(labels[v])
        if b in first_of:
            blocks.merge(first_of[b], v)
        else:
            first_of[b] = v
            blocks.promote(v)
        if time.perf_counter() > deadline:
            raise TimeoutError
    rest = np.flatnonzero(~confident)
    order = rest[np.argsort(machine.state_action[rest] < 0, kind="stable")].tolist()
    blocks.place_by_observations(machine, order)
    _merge_blocks(m, blocks.reds, deadline)
    return m.roots()


class _ObservationEvidence:
    """How well a raw state's transitions fit a block, judged by observation groups.

    The groups are coloured from the transitions between confident blocks only; a state
    placed in block B agrees when, for the observation groups of its transitions, B's column
    (or its predecessor's) already leads where its transitions lead.
    """

    def __init__(self, machine: MooreMachine, roots: np.ndarray, confident: np.ndarray):
        src, obs, dst = machine.transition_state, machine.transition_observation, machine.transition_next
        label = np.where(confident, roots, -1)
        blocks, dense = unique_inverse(label)
        dense = np.where(label >= 0, dense - (1 if (label < 0).any() else 0), -1)
        self.block = dense
        both = (dense[src] >= 0) & (dense[dst] >= 0)
        n_blocks = int(dense.max()) + 1 if (dense >= 0).any() else 1
        colour, n_colours = _colour_observations(machine.n_observations, obs[both], dense[src[both]],
                                                 dense[dst[both]], n_blocks)
        seen = np.zeros(machine.n_observations, dtype=bool)
        seen[obs[both]] = True
        self.colour = np.where(seen, colour, -1)
        self.table = np.full((n_colours, n_blocks), -1, dtype=np.int64)
        self.table[colour[obs[both]], dense[src[both]]] = dense[dst[both]]
        self.out_of: dict[int, list] = {}
        self.in_of: dict[int, list] = {}
        for s_, o, d in zip(src.tolist(), obs.tolist(), dst.tolist()):
            self.out_of.setdefault(s_, []).append((o, d))
            self.in_of.setdefault(d, []).append((s_, o))

    def score(self, state: int, block_state: int) -> int:
        b = self.block[block_state]
        if b < 0:
            return 0
        total = 0
        for o, d in self.out_of.get(state, ()):
            x, target = self.colour[o], self.block[d]
            if x >= 0 and target >= 0 and self.table[x, b] >= 0:
                total += 1 if self.table[x, b] == target else -1
        for p, o in self.in_of.get(state, ()):
            x, source = self.colour[o], self.block[p]
            if x >= 0 and source >= 0 and self.table[x, source] >= 0:
                total += 1 if self.table[x, source] == b else -1
        return total


def _merge_blocks(m: _ClosedMerger, reds: set, deadline: float) -> None:
    """Merges whole blocks of one action while some merge stays consistent (best first)."""
    while time.perf_counter() < deadline:
        roots = sorted({m.find(r) for r in reds})
        reds.clear()
        reds.update(roots)
        by_class: dict[int, list[int]] = {}
        for r in roots:
            by_class.setdefault(m.action[r], []).append(r)
        dc = by_class.pop(-1, [])
        best = (-1, -1, -1)
        for c, members in by_class.items():
            group = members + dc
            for i in range(len(group)):
                for j in range(i + 1, len(group)):
                    s = m.trial(group[i], group[j])
                    if s > best[0]:
                        best = (s, group[i], group[j])
        if best[0] < 0:
            return
        m.commit(best[1], best[2])


def closed_partition_is_valid(machine: MooreMachine, labels: np.ndarray) -> bool:
    """Whether ``labels`` (a block per raw state) is a closed cover of the recorded data."""
    labels = np.asarray(labels, dtype=np.int64)
    act = machine.state_action
    defined = act >= 0
    if defined.any():
        pairs = unique_int(labels[defined] * np.int64(machine.n_actions + 1) + act[defined])
        if len(unique_int(pairs // np.int64(machine.n_actions + 1))) != len(pairs):
            return False
    if machine.n_transitions == 0:
        return True
    n_obs = np.int64(max(1, machine.n_observations))
    n_lab = np.int64(labels.max() + 1)
    key = labels[machine.transition_state].astype(np.int64) * n_obs + machine.transition_observation
    full = unique_int(key * n_lab + labels[machine.transition_next])
    return len(unique_int(full // n_lab)) == len(full)


# ====================================================================== exact SAT residue
class _Unsat(Exception):
    pass


def _expand_ranges(first: np.ndarray, count: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(row, value) for every value in [first[row], first[row] + count[row])."""
    row = np.repeat(np.arange(len(first)), count)
    value = np.repeat(first, count) + (np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count))
    return row, value


class _CoverModel:
    """CNF for 'a closed cover with (class clique + gap) colours per action class'.

    A state of action class ``c`` takes one of the class's colours (a class with a single
    colour fixes its states: no variable). Don't-care states may take any colour or, with
    ``gap > 0``, a private one. Closure uses transition variables (Heule & Verwer):
    ``y[o, i, j]`` = "colour i on raw observation o goes to colour j"; each recorded
    transition (p, o, p') forces ``x[p, i] & x[p', j] -> y[o, i, j]`` and at most one ``j``
    per (o, i), so the model grows with the transitions, not with the pairs. Clique members
    fix the first colours of their class (symmetry breaking); colours beyond the clique are
    counted by a totalizer, at most ``gap`` of them.
    """

    def __init__(self, machine: MooreMachine, ip: np.ndarray, iq: np.ndarray, cliques: dict,
                 gap: int, deadline: float):
        from pysat.card import CardEnc, EncType, ITotalizer

        act = machine.state_action
        n = machine.n_states
        classes = sorted(cliques)
        start, n_colours = {}, 0
        for c in classes:
            start[c] = n_colours
            n_colours += len(cliques[c]) + gap
        self.n_colours = n_colours
        first = np.zeros(n, dtype=np.int64)
        count = np.zeros(n, dtype=np.int64)
        for c in classes:
            mask = act == c
            first[mask], count[mask] = start[c], len(cliques[c]) + gap
        dc = np.flatnonzero(act < 0)
        first[dc], count[dc] = 0, n_colours
        has_var = count > 1
        var0 = np.zeros(n, dtype=np.int64)
        var0[has_var] = 1 + np.concatenate([[0], np.cumsum(count[has_var])[:-1]])
        top = int(count[has_var].sum())
        # Private colours of don't-care states: colour n_colours + k, one variable each.
        private = {}
        if gap > 0:
            for k, v in enumerate(dc.tolist()):
                top += 1
                private[v] = (n_colours + k, top)
        self.first, self.count, self.var0, self.private = first, count, var0, private
        self.start = start
        self.size = {c: len(cliques[c]) + gap for c in classes}
        self.state_class = act
        clauses: list[list[int]] = []

        def x_lit(states: np.ndarray, colours: np.ndarray) -> np.ndarray:
            """Literal 'state has colour' (0 = constant true: a fixed state)."""
            return np.where(count[states] > 1, var0[states] + colours - first[states], 0)

        # Exactly one colour per state with a choice.
        for k in unique_int(count[has_var]).tolist():
            states = np.flatnonzero(has_var & (count == k) & (act >= 0))
            if not len(states):
                continue
            block = var0[states, None] + np.arange(k)[None, :]
            clauses += block.tolist()
            a, b = np.triu_indices(k, 1)
            clauses += np.stack([-block[:, a], -block[:, b]], -1).reshape(-1, 2).tolist()
        for v in dc.tolist():
            lits = list(range(int(var0[v]), int(var0[v] + count[v])))
            if v in private:
                lits.append(private[v][1])
            clauses.append(lits)
            enc = CardEnc.atmost(lits, 1, top_id=top, encoding=EncType.seqcounter)
            top = max(top, enc.nv)
            clauses += enc.clauses
        # Clique members fix the first colours of their class.
        for c in classes:
            members = np.asarray(cliques[c], dtype=np.int64)
            lits = x_lit(members, start[c] + np.arange(len(members)))
            clauses += [[int(l)] for l in lits if l != 0]
        # Directly incompatible pairs within a class (redundant, helps propagation).
        same = (act[ip] >= 0) & (act[ip] == act[iq]) & has_var[ip]
        pi, qi = ip[same], iq[same]
        row, colour = _expand_ranges(first[pi], count[pi])
        lp, lq = x_lit(pi[row], colour), x_lit(qi[row], colour)
        both = (lp != 0) & (lq != 0)
        clauses += np.stack([-lp[both], -lq[both]], 1).tolist()
        clauses += [[int(-l)] for l in lp[(lq == 0) & (lp != 0)]]
        if time.perf_counter() > deadline:
            raise TimeoutError

        # Closure through transition variables.
        src, obs, dst = machine.transition_state, machine.transition_observation, machine.transition_next
        n_all = n_colours + len(private)
        reps = count[src] * count[dst]
        t = np.repeat(np.arange(len(src)), reps)
        r = np.arange(int(reps.sum())) - np.repeat(np.cumsum(reps) - reps, reps)
        ci = first[src[t]] + r // count[dst[t]]
        cj = first[dst[t]] + r % count[dst[t]]
        lp, ld = x_lit(src[t], ci), x_lit(dst[t], cj)
        obs_t = obs[t]
        if private:
            extra_t, extra_i, extra_j, extra_lp, extra_ld = [], [], [], [], []
            for k in np.flatnonzero(np.isin(dst, list(private))).tolist():
                colour_j, lit_j = private[int(dst[k])]
                p = int(src[k])
                for i in range(int(first[p]), int(first[p] + count[p])):
                    extra_t.append(k), extra_i.append(i), extra_j.append(colour_j)
                    extra_lp.append(int(x_lit(np.array([p]), np.array([i]))[0])), extra_ld.append(lit_j)
            # A private colour as a source constrains nothing (it has one member, one row per
            # observation); as a successor it must be the only successor of its (o, i).
            if extra_t:
                obs_t = np.concatenate([obs_t, obs[np.asarray(extra_t)]])
                ci = np.concatenate([ci, extra_i])
                cj = np.concatenate([cj, extra_j])
                lp = np.concatenate([lp, extra_lp])
                ld = np.concatenate([ld, extra_ld])
        key = (obs_t * n_all + ci) * n_all + cj
        yfirst, yidx = unique_inverse(key)
        ykeys = key[yfirst]
        y = top + 1 + yidx.reshape(-1)
        top += len(ykeys)
        for sel, cols in (((lp != 0) & (ld != 0), (-lp, -ld, y)), ((lp != 0) & (ld == 0), (-lp, y)),
                          ((lp == 0) & (ld != 0), (-ld, y)), ((lp == 0) & (ld == 0), (y,))):
            if sel.any():
                clauses += np.stack([c[sel] for c in cols], 1).tolist()
        a, b = _pairs_in_runs(ykeys // n_all)
        ybase = top - len(ykeys) + 1
        clauses += np.stack([-(ybase + a), -(ybase + b)], 1).tolist()
        if time.perf_counter() > deadline:
            raise TimeoutError

        # At most `gap` colours beyond the cliques (used-indicators, ordered per class).
        if gap > 0:
            counted = []
            for c in classes:
                k_c = len(cliques[c])
                used = list(range(top + 1, top + 1 + gap))
                top += gap
                members = np.flatnonzero((act == c) & has_var)
                for g_i, u in enumerate(used):
                    lits = x_lit(members, np.full(len(members), start[c] + k_c + g_i))
                    clauses += np.stack([-lits, np.full(len(lits), u)], 1).tolist()
                    dc_lits = var0[dc] + start[c] + k_c + g_i
                    clauses += [[-int(l), u] for l in dc_lits]
                clauses += [[-hi, lo] for hi, lo in zip(used[1:], used[:-1])]
                counted += used
            counted += [lit for _, lit in private.values()]
            if len(counted) > gap:
                tot = ITotalizer(lits=counted, ubound=gap, top_id=top)
                top = tot.top_id
                clauses += tot.cnf.clauses
                clauses.append([-tot.rhs[gap]])
        self.top = top
        self.clauses = clauses

    def phases(self, hint: np.ndarray, cliques: dict) -> list[int]:
        """Literals that keep the states of each hinted block (a greedy solution) together.

        A hinted block holding clique member k of its class maps to the class's colour k,
        the others to its extra colours in turn; states of blocks left over get no hint.
        """
        colour_of_block: dict[int, int] = {}
        next_extra: dict[int, int] = {}
        for c, members in cliques.items():
            for k, v in enumerate(members):
                colour_of_block.setdefault(int(hint[v]), int(self.start[c] + k))
        lits = []
        for v in np.flatnonzero(self.count > 1).tolist():
            b = int(hint[v])
            colour = colour_of_block.get(b)
            if colour is None:
                c = self.state_class[v]
                if c < 0:
                    continue
                k = next_extra.get(c, len(cliques[c]))
                if k >= self.size[c]:
                    continue
                next_extra[c] = k + 1
                colour = colour_of_block[b] = int(self.start[c] + k)
            offset = colour - int(self.first[v])
            if 0 <= offset < self.count[v]:
                lits.append(int(self.var0[v] + offset))
        return lits

    def decode(self, model: list[int]) -> np.ndarray:
        value = np.zeros(self.top + 1, dtype=bool)
        pos = np.asarray([v for v in model if 0 < v <= self.top], dtype=np.int64)
        value[pos] = True
        labels = np.where(self.count == 1, self.first, -1)
        for v in np.flatnonzero(self.count > 1).tolist():
            base = int(self.var0[v])
            hit = np.flatnonzero(value[base:base + int(self.count[v])])
            labels[v] = self.first[v] + hit[0] if len(hit) else self.private[v][0]
        return labels


def _solve_with_timeout(clauses, deadline: float, phases=None, solver_name: str = "g4"):
    """Returns (status, model): status True/False, or None when the time ran out.

    ``phases``: literals the solver tries first (a hint, not a constraint).
    """
    from pysat.solvers import Solver

    remaining = deadline - time.perf_counter()
    if remaining <= 0:
        return None, None
    with Solver(name=solver_name, bootstrap_with=clauses) as solver:
        if phases:
            solver.set_phases(phases)
        timer = threading.Timer(remaining, solver.interrupt)
        timer.start()
        try:
            status = solver.solve_limited(expect_interrupt=True)
        finally:
            timer.cancel()
        return status, (solver.get_model() if status else None)


def _sat_residue(machine, ip, iq, cliques, lower, upper, deadline, max_gap, log, hint=None):
    """Ascending SAT search for closed covers with lower + gap states.

    Returns (labels or None, proven lower bound).
    """
    for gap in range(0, min(max_gap, upper - lower - 1) + 1):
        if time.perf_counter() > deadline:
            break
        started = time.perf_counter()
        try:
            model = _CoverModel(machine, ip, iq, cliques, gap, deadline)
        except _Unsat:
            log.append({"gap": gap, "status": "unsat (encoding)", "seconds": time.perf_counter() - started})
            lower = max(lower, sum(len(v) for v in cliques.values()) + gap + 1)
            continue
        except TimeoutError:
            log.append({"gap": gap, "status": "timeout (encoding)", "seconds": time.perf_counter() - started})
            break
        phases = model.phases(hint, cliques) if hint is not None else None
        status, assignment = _solve_with_timeout(model.clauses, deadline, phases)
        log.append({"gap": gap, "status": {True: "sat", False: "unsat", None: "timeout"}[status],
                    "variables": model.top, "clauses": len(model.clauses),
                    "seconds": time.perf_counter() - started})
        if status is None:
            break
        if status:
            return model.decode(assignment), lower
        lower = max(lower, sum(len(v) for v in cliques.values()) + gap + 1)
    return None, lower


# ====================================================================== observation groups
def _observation_entries(n_obs, t_obs, g_src, g_dst, n_groups):
    """Unique (raw observation, source block, successor block) entries, sorted by observation."""
    n_g = np.int64(n_groups)
    entries = unique_int((t_obs * n_g + g_src) * n_g + g_dst)
    ob, gs, gd = entries // (n_g * n_g), (entries // n_g) % n_g, entries % n_g
    starts = np.searchsorted(ob, np.arange(n_obs), "left")
    stops = np.searchsorted(ob, np.arange(n_obs), "right")
    return ob, gs, gd, starts, stops


def _colour_observations(n_obs: int, t_obs: np.ndarray, g_src: np.ndarray, g_dst: np.ndarray,
                         n_groups: int) -> tuple[np.ndarray, int]:
    """Colours raw observations into groups consistent on every state block.

    Each colour is a partial function block -> successor block; an observation joins the
    colour it agrees with most among those it does not contradict, most constrained first.
    Observations with no recorded transition constrain nothing and join colour 0.
    """
    if len(t_obs) == 0:
        return np.zeros(n_obs, dtype=np.int64), 1
    ob, gs, gd, starts, stops = _observation_entries(n_obs, t_obs, g_src, g_dst, n_groups)
    n_entries = stops - starts
    order = np.lexsort((np.arange(n_obs), -n_entries))
    capacity = 64
    table = np.full((capacity, n_groups), -1, dtype=np.int32)
    n_colours = 0
    colour = np.full(n_obs, -1, dtype=np.int64)

    def new_colour() -> int:
        nonlocal table, capacity, n_colours
        if n_colours == capacity:
            capacity *= 2
            grown = np.full((capacity, n_groups), -1, dtype=np.int32)
            grown[:n_colours] = table[:n_colours]
            table = grown
        n_colours += 1
        return n_colours - 1

    multi = order[n_entries[order] > 1]
    for o in multi.tolist():
        a, b = starts[o], stops[o]
        g, d = gs[a:b], gd[a:b]
        sub = table[:n_colours, g]
        agree = sub == d
        fits = ((sub < 0) | agree).all(1)
        k = int(np.argmax(np.where(fits, agree.sum(1), -1))) if fits.any() else new_colour()
        table[k, g] = d
        colour[o] = k
    # Observations with one entry (block g -> d) all go where their first one goes: the
    # first colour already mapping g to d, else the first leaving g open, else a new one.
    single = order[n_entries[order] == 1]
    if len(single):
        g1, d1 = gs[starts[single]], gd[starts[single]]
        pair = g1 * np.int64(n_groups) + d1
        first, inverse = unique_inverse(pair)
        chosen = np.empty(len(first), dtype=np.int64)
        # In the order of each pair's first (most constrained) observation.
        for u in np.argsort(first, kind="stable").tolist():
            g, d = int(g1[first[u]]), int(d1[first[u]])
            column = table[:n_colours, g]
            hit = np.flatnonzero(column == d)
            if len(hit):
                k = int(hit[0])
            else:
                free = np.flatnonzero(column < 0)
                k = int(free[0]) if len(free) else new_colour()
                table[k, g] = d
            chosen[u] = k
        colour[single] = chosen[inverse]
    colour[colour < 0] = 0
    return colour, max(n_colours, 1)


def _refine_for_observations(machine: MooreMachine, labels: np.ndarray, deadline: float,
                             max_rounds: int = 4) -> tuple[np.ndarray, np.ndarray, int, list]:
    """Moves single raw states between blocks of their action to shrink the observation groups.

    A raw state the data barely constrains can sit in any block of its action, but each
    choice adds its transitions to the observation columns of that block, and a wrong one
    splits observation groups. Given the current observation groups, each such state moves
    to the block where its transitions agree best with the groups' columns, when the move
    keeps the cover closed (the state is the only successor recorded for its incoming
    (block, observation) pairs, and its outgoing ones fit the target block). Then the
    observations are regrouped; rounds stop when the groups stop shrinking. The number of
    state blocks never grows.

    Returns (labels, observation colours, number of observation groups, history).
    """
    src, obs, dst = machine.transition_state, machine.transition_observation, machine.transition_next
    n_obs = machine.n_observations
    labels = np.asarray(labels, dtype=np.int64).copy()
    colour, n_colours = _colour_observations(n_obs, obs, labels[src], labels[dst], int(labels.max()) + 1)
    history = [n_colours]
    act = machine.state_action
    block_actions = {}
    for b, a in zip(labels[act >= 0].tolist(), act[act >= 0].tolist()):
        block_actions[b] = a
    by_action: dict[int, list[int]] = {}
    for b, a in block_actions.items():
        by_action.setdefault(a, []).append(b)
    movable_class = {a for a, blocks in by_action.items() if len(blocks) > 1}
    if not movable_class:
        return labels, colour, n_colours, history
    candidates = np.flatnonzero(np.isin(act, list(movable_class))).tolist()
    self_loop = np.zeros(machine.n_states, dtype=bool)
    self_loop[src[src == dst]] = True
    out_of = [[] for _ in range(machine.n_states)]
    in_of = [[] for _ in range(machine.n_states)]
    for t, (s, d) in enumerate(zip(src.tolist(), dst.tolist())):
        out_of[s].append(t)
        in_of[d].append(t)
    best = (n_colours, labels.copy(), colour)
    n_blocks = int(labels.max()) + 1  # labels stay below this (blocks may empty, never appear)
    for _ in range(max_rounds):
        if time.perf_counter() > deadline:
            break
        # Evidence per (observation group, block, successor block), and successors per
        # (block, raw observation) for the closure checks.
        support = np.zeros((n_colours, n_blocks, n_blocks), dtype=np.int64)
        np.add.at(support, (colour[obs], labels[src], labels[dst]), 1)
        row_total = support.sum(2)
        key_next: dict[int, dict[int, int]] = {}
        keys = (labels[src] * n_obs + obs).tolist()
        for k, d_b in zip(keys, labels[dst].tolist()):
            inner = key_next.setdefault(k, {})
            inner[d_b] = inner.get(d_b, 0) + 1
        # Only states with a transition that disagrees with its observation group's column.
        entry = (colour[obs], labels[src], labels[dst])
        disagree = row_total[entry[0], entry[1]] > support[entry]
        touched = np.zeros(machine.n_states, dtype=bool)
        touched[src[disagree]] = True
        touched[dst[disagree]] = True
        moved = 0
        for r in candidates:
            if self_loop[r]:
                continue
            here = int(labels[r])
            options = by_action[int(act[r])]
            # The incoming pairs must lead to r alone, else r cannot leave its block.
            incoming: dict[int, int] = {}
            for t in in_of[r]:
                k = int(labels[src[t]]) * n_obs + int(obs[t])
                incoming[k] = incoming.get(k, 0) + 1
            if any(sum(key_next[k].values()) != c for k, c in incoming.items()):
                continue
            outs = [(int(colour[obs[t]]), int(obs[t]), int(labels[dst[t]])) for t in out_of[r]]
            ins = [(int(colour[obs[t]]), int(labels[src[t]])) for t in in_of[r]]

            def score(b: int) -> int:
                total = 0
                for x, _, d_b in outs:
                    own = 1 if b == here else 0
                    agree = support[x, b, d_b] - own
                    total += agree - (row_total[x, b] - own - agree)
                for x, s_b in ins:
                    own = 1 if b == here else 0
                    agree = support[x, s_b, b] - own
                    total += agree - (row_total[x, s_b] - own - agree)
                return total

            current = score(here)
            choice, choice_score = here, current
            for b in options:
                if b == here:
                    continue
                # Outgoing pairs must fit the target block's recorded successors.
                if any(len(key_next.get(b * n_obs + o, {})) and set(key_next[b * n_obs + o]) != {d_b}
                       for _, o, d_b in outs):
                    continue
                s = score(b)
                if s > choice_score:
                    choice, choice_score = b, s
            if choice == here:
                continue
            # Apply the move: evidence, closure tables, label.
            for t in out_of[r]:
                x, d_b = int(colour[obs[t]]), int(labels[dst[t]])
                support[x, here, d_b] -= 1
                support[x, choice, d_b] += 1
                row_total[x, here] -= 1
                row_total[x, choice] += 1
                k_old, k_new = here * n_obs + int(obs[t]), choice * n_obs + int(obs[t])
                key_next[k_old][d_b] -= 1
                if not key_next[k_old][d_b]:
                    del key_next[k_old][d_b]
                inner = key_next.setdefault(k_new, {})
                inner[d_b] = inner.get(d_b, 0) + 1
            for t in in_of[r]:
                x, s_b = int(colour[obs[t]]), int(labels[src[t]])
                support[x, s_b, here] -= 1
                support[x, s_b, choice] += 1
                k = s_b * n_obs + int(obs[t])
                key_next[k][here] -= 1
                if not key_next[k][here]:
                    del key_next[k][here]
                key_next[k][choice] = key_next[k].get(choice, 0) + 1
            labels[r] = choice
            moved += 1
        if not moved:
            break
        colour, n_colours = _colour_observations(n_obs, obs, labels[src], labels[dst], n_blocks)
        history.append(n_colours)
        if n_colours < best[0]:
            best = (n_colours, labels.copy(), colour)
        else:
            break
    n_colours, labels, colour = best
    return labels, colour, n_colours, history


def _observation_clique(n_obs, t_obs, g_src, g_dst, n_groups, deadline) -> int:
    """Size of a clique of pairwise incompatible raw observations (greedy): a lower bound."""
    if len(t_obs) == 0:
        return 1 if n_obs else 0
    ob, gs, gd, starts, stops = _observation_entries(n_obs, t_obs, g_src, g_dst, n_groups)
    n_entries = stops - starts
    # Seed: from the state group with the most distinct successors, one observation per successor.
    pair = unique_int(gs * np.int64(n_groups) + gd)
    per_group = np.bincount(pair // n_groups, minlength=n_groups)
    g0 = int(np.argmax(per_group))
    best = int(per_group[g0])
    if n_obs * n_groups > 50_000_000:
        return best
    full = np.full((n_obs, n_groups), -1, dtype=np.int32)
    full[ob, gs] = gd
    sel = gs == g0
    clique = []
    for d in unique_int(gd[sel]).tolist():
        cands = ob[sel & (gd == d)]
        clique.append(int(cands[np.argmax(n_entries[cands])]))

    def incompatible_with(o: int) -> np.ndarray:
        row = full[o]
        both = (full >= 0) & (row >= 0)
        return (both & (full != row)).any(1)

    candidates = np.ones(n_obs, dtype=bool)
    for o in clique:
        candidates &= incompatible_with(o)
    while candidates.any() and time.perf_counter() < deadline:
        pick = np.flatnonzero(candidates)
        o = int(pick[np.argmax(n_entries[pick])])
        clique.append(o)
        candidates &= incompatible_with(o)
        candidates[o] = False
    return max(best, len(clique))


# ====================================================================== entry point
def _relabel_by_first_visit(labels: np.ndarray, visit_order: np.ndarray) -> np.ndarray:
    """Renumbers block labels 0..G-1 in order of first appearance in ``visit_order``."""
    _, dense = unique_inverse(np.asarray(labels, dtype=np.int64))
    n = dense.max() + 1
    first = np.full(n, np.iinfo(np.int64).max)
    seq = dense[visit_order]
    np.minimum.at(first, seq, np.arange(len(seq)))
    # Blocks never visited in the sequences (cannot happen for recorded data) go last.
    rank = np.empty(n, dtype=np.int64)
    rank[np.lexsort((np.arange(n), first))] = np.arange(n)
    return rank[dense]


def minimize(machine: MooreMachine, *, time_limit: float = 20.0, exact: bool = True,
             max_gap: int = 6, max_group: int | None = 64) -> ReducedMooreMachine:
    """Reduces a recorded Moore machine to a closed cover with as few states as it can prove.

    The result always reproduces every recorded transition and action (it is verified
    before being returned). ``lower_bound`` is proven (incompatibility clique, raised by
    UNSAT answers of the exact solver), so ``proven_minimal`` is a proof, not a guess.

    Args:
        machine: the recorded machine.
        time_limit: seconds for the exact SAT stage (and for each improvement pass: block
            merging, observation clique); the bounds found when it runs out are reported.
        exact: run the SAT stage when the greedy bound is above the lower bound.
        max_gap: the largest ``k`` for which the SAT stage asks for ``lower bound + k``
            states (larger models grow quickly).
        max_group: how many states (those of most evidence) are paired per recorded
            (observation, action) to derive incompatibilities; ``None`` pairs them all. The
            pairs grow with the square of a code's frequency; a subset keeps the lower
            bound valid, possibly weaker. Closure itself always uses every transition.

    Details of the run (times, bounds of each stage, SAT answers) are in ``result.stats``.
    The procedure is deterministic.

    Examples:
        >>> from torchrl_a2.analysis import MooreMachine, minimize, synthetic_machine_data
        >>> synth = synthetic_machine_data(n_states=8, n_actions=5, n_episodes=40, n_steps=40, seed=3)
        >>> reduced = minimize(MooreMachine.from_rollouts(synth.data))
        >>> reduced.n_states, reduced.proven_minimal
        (8, True)
    """
    if not isinstance(machine, MooreMachine):
        raise TypeError(f"minimize() takes a MooreMachine, got {type(machine).__name__}")
    if machine.n_states == 0:
        raise ValueError("cannot minimize an empty machine (no states)")
    t0 = time.perf_counter()
    stats: dict = {"raw_states": machine.n_states, "raw_observations": machine.n_observations}

    constraints = _shared_observation_constraints(machine, max_group)
    ip, iq = _incompatible_from_constraints(machine, constraints)
    stats["constraint_pairs"] = int(len(constraints.p))
    stats["incompatible_pairs"] = int(len(ip))
    t1 = time.perf_counter()
    cliques, clique_exact = _class_cliques(machine, ip, iq)
    lower = max(1, sum(len(v) for v in cliques.values()))
    stats.update(clique_lower_bound=lower, clique_exact=clique_exact,
                 seconds_incompatibility=t1 - t0, seconds_clique=time.perf_counter() - t1)

    t2 = time.perf_counter()
    labels, confident = _greedy_closed_partition(machine, t2 + time_limit)
    if not closed_partition_is_valid(machine, labels):
        raise RuntimeError("internal error: the greedy partition is not a closed cover")
    upper = len(unique_int(labels))
    stats.update(greedy_states=upper, seconds_greedy=time.perf_counter() - t2)

    sat_log: list = []
    if exact and upper > lower:
        t3 = time.perf_counter()
        sat_labels, lower = _sat_residue(machine, ip, iq, cliques, lower, upper,
                                         t3 + time_limit, max_gap, sat_log, hint=labels)
        if sat_labels is not None and closed_partition_is_valid(machine, sat_labels):
            n_sat = len(unique_int(sat_labels))
            if n_sat < upper:
                labels, upper = sat_labels, n_sat
                # The solver places unconstrained states anywhere: place them again by
                # observation evidence, keeping the solver's count.
                try:
                    repaired = _repair_for_observations(machine, sat_labels, confident, t3 + 2 * time_limit)
                except TimeoutError:
                    repaired = None
                if repaired is not None and len(unique_int(repaired)) <= n_sat:
                    labels = repaired
                    stats["repaired"] = True
        stats["seconds_sat"] = time.perf_counter() - t3
    stats["sat"] = sat_log
    lower = min(lower, upper)

    t4 = time.perf_counter()
    visit_order = machine.episode_state_index
    state_group = _relabel_by_first_visit(labels, visit_order)
    n_groups = int(state_group.max()) + 1
    refined, obs_group, n_obs_groups, history = _refine_for_observations(
        machine, state_group, t4 + time_limit)
    state_group = _relabel_by_first_visit(refined, visit_order)
    n_groups = int(state_group.max()) + 1
    g_src = state_group[machine.transition_state]
    g_dst = state_group[machine.transition_next]
    obs_group, n_obs_groups = _colour_observations(
        machine.n_observations, machine.transition_observation, g_src, g_dst, n_groups)
    obs_lower = _observation_clique(machine.n_observations, machine.transition_observation, g_src, g_dst,
                                    n_groups, time.perf_counter() + min(time_limit, 10.0))
    stats["observation_refinement"] = history
    if len(machine.episode_observation_index):
        obs_group = _relabel_by_first_visit(obs_group, machine.episode_observation_index)
    stats.update(observation_groups=n_obs_groups, observation_lower_bound=obs_lower,
                 seconds_observations=time.perf_counter() - t4)

    transition = np.full((n_groups, n_obs_groups), -1, dtype=np.int64)
    count = np.zeros((n_groups, n_obs_groups), dtype=np.int64)
    x = obs_group[machine.transition_observation]
    transition[g_src, x] = g_dst
    np.add.at(count, (g_src, x), machine.transition_count)
    group_action = np.full(n_groups, -1, dtype=np.int64)
    defined = machine.state_action >= 0
    group_action[state_group[defined]] = machine.state_action[defined]
    group_count = np.bincount(state_group, weights=machine.state_count, minlength=n_groups).astype(np.int64)
    mean_action = None
    if machine.state_mean_action is not None:
        sma = machine.state_mean_action
        ok = ~np.isnan(sma).any(1) & (machine.state_count > 0)
        w = machine.state_count[ok].astype(np.float64)
        mean_action = np.zeros((n_groups, sma.shape[1]))
        np.add.at(mean_action, state_group[ok], sma[ok] * w[:, None])
        weight = np.bincount(state_group[ok], weights=w, minlength=n_groups)
        mean_action[weight > 0] /= weight[weight > 0, None]
        mean_action[weight == 0] = np.nan
    stats["seconds_total"] = time.perf_counter() - t0
    reduced = ReducedMooreMachine(
        machine.hidden_codes, state_group, machine.observation_codes, obs_group, machine.action_codes,
        group_action, transition, count, group_count, state_group[machine.episode_state_index],
        machine.episode_offsets, machine.has_initial, lower, obs_lower, group_mean_action=mean_action,
        stats=stats, source=machine)
    report = reduced.verify(machine)
    if not report.ok:
        raise RuntimeError(f"internal error: the reduced machine does not reproduce its data: {report}")
    return reduced
