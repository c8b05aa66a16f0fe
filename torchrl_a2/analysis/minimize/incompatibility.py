"""Steps 1 and 2: which raw states recorded evidence tells apart, and the clique lower bound."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import breadth_first_order

from .._codes import unique_int, unique_inverse
from ..moore import MooreMachine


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
    da, db = _dont_care_pairs(machine)
    a, b = np.concatenate([a, da]), np.concatenate([b, db])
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


#: Constraint pairs generated at a time by :func:`_incompatible_streamed` (each chunk's pairs are
#: reduced to their keys before the next is made: no [pairs] array of every field is ever held).
PAIR_CHUNK = 1 << 20
#: Below this many (state, state) keys an edge's two keys are packed into one int64 (31 bits each).
PACK_LIMIT = 2 ** 31


def _paired_transitions(machine: MooreMachine, max_group: int | None):
    """The transitions of defined-action sources, sorted by (observation, action) then most
    evidence first (ties: index), at most ``max_group`` per run: what
    :func:`_shared_observation_constraints` pairs; and the run key of each."""
    act, src, obs = machine.state_action, machine.transition_state, machine.transition_observation
    n_act = machine.n_actions + 1
    idx = np.flatnonzero(act[src] >= 0)
    key = obs[idx] * n_act + act[src[idx]]
    if max_group is None:
        order = idx[np.argsort(key, kind="stable")]
        return order, obs[order] * n_act + act[src[order]]
    evidence = np.bincount(src, minlength=machine.n_states)[src[idx]]
    top = int(evidence.max()) if len(evidence) else 0
    if len(key) and (int(key.max()) + 1) * (top + 1) < 2 ** 62:  # one stable sort, as lexsort orders
        order = np.argsort(key * np.int64(top + 1) + (top - evidence), kind="stable")
    else:
        order = np.lexsort((-evidence, key))
    key_sorted = key[order]
    head = np.ones(len(order), dtype=bool)
    head[1:] = key_sorted[1:] != key_sorted[:-1]
    run_start = np.maximum.accumulate(np.where(head, np.arange(len(order)), 0))
    keep = (np.arange(len(order)) - run_start) < max_group
    return idx[order[keep]], key_sorted[keep]


def _dont_care_pairs(machine: MooreMachine) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of a don't-care source's transition with every other on its observation (dc-dc once)."""
    src, obs = machine.transition_state, machine.transition_observation
    defined = machine.state_action[src] >= 0
    dc = np.flatnonzero(~defined)
    if not len(dc):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    by_obs = np.argsort(obs, kind="stable")
    sorted_obs = obs[by_obs]
    lo = np.searchsorted(sorted_obs, obs[dc], "left")
    hi = np.searchsorted(sorted_obs, obs[dc], "right")
    counts = hi - lo
    rep = np.repeat(dc, counts)
    pos = np.repeat(lo, counts) + (np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts))
    other = by_obs[pos]
    keep = (other != rep) & ~((~defined[other]) & (other < rep))  # dc-dc pairs once
    return rep[keep], other[keep]


def _pair_keys(machine: MooreMachine, p: np.ndarray, q: np.ndarray, pn: np.ndarray, qn: np.ndarray):
    """For transition pairs (sources ``p``, ``q``, successors ``pn``, ``qn``): how many constrain
    (different successors), the keys of the directly incompatible source pairs, and
    (successor pair, source pair) keys of the others."""
    act = machine.state_action
    n = np.int64(machine.n_states)
    keep = pn != qn
    p, q, pn, qn = p[keep], q[keep], pn[keep], qn[keep]
    pair_key = np.minimum(p, q) * n + np.maximum(p, q)
    lo, hi = np.minimum(pn, qn), np.maximum(pn, qn)
    a_lo, a_hi = act[lo], act[hi]
    base = (a_lo >= 0) & (a_hi >= 0) & (a_lo != a_hi)
    linked = ~base
    return len(p), pair_key[base], lo[linked] * n + hi[linked], pair_key[linked]


class _Edges:
    """Propagation edges (successor pair -> source pair), stored as they come: packed two keys in one
    int64 when pair keys fit 31 bits (then sorted in place), else as two arrays."""

    def __init__(self, n_states: int, capacity: int):
        self.packed = n_states * n_states < PACK_LIMIT
        self.size = 0
        self.a = np.empty(capacity, dtype=np.int64)
        self.b = None if self.packed else np.empty(capacity, dtype=np.int64)

    def add(self, nxt: np.ndarray, pair: np.ndarray) -> None:
        sl = slice(self.size, self.size + len(nxt))
        if self.packed:
            self.a[sl] = (nxt << 31) | pair
        else:
            self.a[sl], self.b[sl] = nxt, pair
        self.size += len(nxt)

    def sorted_by_successor(self) -> tuple[np.ndarray, np.ndarray]:
        a = self.a[:self.size]
        if self.packed:
            a.sort()
            return a >> 31, a & np.int64(2 ** 31 - 1)
        order = np.argsort(a)
        return a[order], self.b[:self.size][order]


def _incompatible_streamed(machine: MooreMachine, max_group: int | None) -> tuple[np.ndarray, np.ndarray, int]:
    """``(ip, iq, constraint pairs)`` as :func:`_incompatible_from_constraints` of
    :func:`_shared_observation_constraints` gives them, the pairs made and reduced chunk by chunk,
    the propagation a breadth-first search over sorted keys."""
    order, run_key = _paired_transitions(machine, max_group)
    starts = np.flatnonzero(np.r_[True, run_key[1:] != run_key[:-1]]) if len(run_key) else np.zeros(0, np.int64)
    sizes = np.diff(np.append(starts, len(order)))
    pairs = sizes * (sizes - 1) // 2
    dc_a, dc_b = _dont_care_pairs(machine)
    edges = _Edges(machine.n_states, int(pairs.sum()) + len(dc_a))
    base, n_constraints = [], 0
    total = int(pairs.sum())
    run_ends = np.append(np.searchsorted(np.cumsum(pairs), np.arange(PAIR_CHUNK, total, PAIR_CHUNK), "right"),
                         len(starts)).tolist()
    lo_run = 0
    for hi_run in run_ends:
        hi_run = min(max(hi_run, lo_run + 1), len(starts))  # whole runs, at least one a chunk
        if lo_run >= hi_run:
            continue
        lo, hi = starts[lo_run], (starts[hi_run] if hi_run < len(starts) else len(order))
        i, j = _pairs_in_runs(run_key[lo:hi])
        # The run's sources and successors gathered once: each pair then reads nearby rows.
        src, dst = machine.transition_state[order[lo:hi]], machine.transition_next[order[lo:hi]]
        n_c, b_keys, nxt, pair = _pair_keys(machine, src[i], src[j], dst[i], dst[j])
        n_constraints += n_c
        base.append(unique_int(b_keys))
        edges.add(nxt, pair)
        lo_run = hi_run
    src, dst = machine.transition_state, machine.transition_next
    n_c, b_keys, nxt, pair = _pair_keys(machine, src[dc_a], src[dc_b], dst[dc_a], dst[dc_b])
    n_constraints += n_c
    base.append(unique_int(b_keys))
    edges.add(nxt, pair)
    reached = _reach(unique_int(np.concatenate(base)), *edges.sorted_by_successor())
    n = np.int64(machine.n_states)
    return reached // n, reached % n, n_constraints


def _reach(base: np.ndarray, nxt: np.ndarray, pair: np.ndarray) -> np.ndarray:
    """Sorted keys reached from ``base`` over edges ``nxt -> pair`` (``nxt`` sorted)."""
    reached, frontier = base, base
    while len(frontier):
        lo = np.searchsorted(nxt, frontier, "left")
        count = np.searchsorted(nxt, frontier, "right") - lo
        hit = count > 0
        lo, count = lo[hit], count[hit]
        if not len(lo):
            break
        at = np.repeat(lo - (np.cumsum(count) - count), count) + np.arange(int(count.sum()))
        found = unique_int(pair[at])
        pos = np.minimum(np.searchsorted(reached, found), len(reached) - 1)
        frontier = found[reached[pos] != found]
        reached = np.sort(np.concatenate([reached, frontier]))
    return reached


def incompatible_pairs(machine: MooreMachine, max_group: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Incompatible pairs ``(p, q)``, ``p < q``, among states of the same (or no) action.

    Pairs of states with different recorded actions are incompatible by definition and are
    not listed. ``max_group`` limits the pairs examined per (observation, action) to the
    states of most evidence: the pairs found are then a (still proven) subset.
    """
    ip, iq, _ = _incompatible_streamed(machine, max_group)
    return ip, iq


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
