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
