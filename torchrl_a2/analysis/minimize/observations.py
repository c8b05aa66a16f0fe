"""Step 5: observation groups for fixed state blocks, and their lower bound."""
from __future__ import annotations

import numpy as np

from .._codes import unique_int, unique_inverse
from ..moore import MooreMachine
from .budget import WorkBudget


_MAX_KEY = 2 ** 62  # combined integer keys stay below this (int64)


# ====================================================================== observation groups
def _observation_entries(n_obs, t_obs, g_src, g_dst, n_groups):
    """Unique (raw observation, source block, successor block) entries, sorted by observation."""
    n_g = np.int64(n_groups)
    if n_obs * n_groups * n_groups < _MAX_KEY:
        entries = unique_int((t_obs * n_g + g_src) * n_g + g_dst)
        ob, gs, gd = entries // (n_g * n_g), (entries // n_g) % n_g, entries % n_g
    else:  # one integer per entry would overflow int64 (millions of observations and blocks)
        order = np.lexsort((g_dst, g_src, t_obs))
        ob, gs, gd = t_obs[order], g_src[order], g_dst[order]
        head = np.ones(len(ob), dtype=bool)
        head[1:] = (ob[1:] != ob[:-1]) | (gs[1:] != gs[:-1]) | (gd[1:] != gd[:-1])
        ob, gs, gd = ob[head], gs[head], gd[head]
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
    colours = _Colours(n_groups)
    colour = np.full(n_obs, -1, dtype=np.int64)
    multi = order[n_entries[order] > 1]
    for o in multi.tolist():
        a, b = starts[o], stops[o]
        g, d = gs[a:b], gd[a:b]
        sub = colours.table[:colours.n, g]
        agree = sub == d
        fits = ((sub < 0) | agree).all(1)
        k = int(np.argmax(np.where(fits, agree.sum(1), -1))) if fits.any() else colours.new()
        colours.table[k, g] = d
        colour[o] = k
    single = order[n_entries[order] == 1]
    if len(single):
        colour[single] = _colour_single_entries(colours, gs[starts[single]], gd[starts[single]], n_groups)
    colour[colour < 0] = 0
    return colour, max(colours.n, 1)


class _Colours:
    """The observation colours so far: row ``k`` of :attr:`table` is colour ``k``'s partial function
    block -> successor block (-1: open); the table grows as colours are opened."""

    def __init__(self, n_groups: int, capacity: int = 64):
        self.table = np.full((capacity, n_groups), -1, dtype=np.int32)
        self.n = 0

    def new(self) -> int:
        """Opens a colour (every block open) and returns its number."""
        if self.n == len(self.table):
            grown = np.full((2 * len(self.table), self.table.shape[1]), -1, dtype=np.int32)
            grown[:self.n] = self.table[:self.n]
            self.table = grown
        self.n += 1
        return self.n - 1


def _colour_single_entries(colours: _Colours, g1: np.ndarray, d1: np.ndarray, n_groups: int) -> np.ndarray:
    """The colours of the observations with one entry each (block ``g1[i]`` -> ``d1[i]``, most
    constrained first): all those of one entry go where their first one goes, the first colour
    already mapping g to d, else the first leaving g open, else a new one."""
    pair = g1 * np.int64(n_groups) + d1
    first, inverse = unique_inverse(pair)
    chosen = np.empty(len(first), dtype=np.int64)
    # In the order of each pair's first (most constrained) observation.
    for u in np.argsort(first, kind="stable").tolist():
        g, d = int(g1[first[u]]), int(d1[first[u]])
        column = colours.table[:colours.n, g]
        hit = np.flatnonzero(column == d)
        if len(hit):
            k = int(hit[0])
        else:
            free = np.flatnonzero(column < 0)
            k = int(free[0]) if len(free) else colours.new()
            colours.table[k, g] = d
        chosen[u] = k
    return chosen[inverse]


def _refine_for_observations(machine: MooreMachine, labels: np.ndarray, budget: WorkBudget,
                             max_rounds: int = 4) -> tuple[np.ndarray, list]:
    """Moves single raw states between blocks of their action to shrink the observation groups.

    A raw state the data barely constrains can sit in any block of its action, but each
    choice adds its transitions to the observation columns of that block, and a wrong one
    splits observation groups. Given the current observation groups, each such state moves
    to the block where its transitions agree best with the groups' columns, when the move
    keeps the cover closed (the state is the only successor recorded for its incoming
    (block, observation) pairs, and its outgoing ones fit the target block). Then the
    observations are regrouped; rounds stop when the groups stop shrinking. The number of
    state blocks never grows.

    Returns (labels, history of the number of observation groups).
    """
    refiner = _ObservationRefiner(machine, labels)
    return refiner.run(budget, max_rounds)


class _ObservationRefiner:
    """The state of :func:`_refine_for_observations`: labels, observation colours, and per round
    the evidence tables a move reads and updates."""

    def __init__(self, machine: MooreMachine, labels: np.ndarray):
        self.src, self.obs, self.dst = machine.transition_state, machine.transition_observation, machine.transition_next
        self.n_obs, self.n_states = machine.n_observations, machine.n_states
        self.act = machine.state_action
        self.labels = np.asarray(labels, dtype=np.int64).copy()
        self.n_blocks = int(self.labels.max()) + 1  # labels stay below this (blocks may empty, never appear)
        self._colour()
        block_actions = dict(zip(self.labels[self.act >= 0].tolist(), self.act[self.act >= 0].tolist()))
        self.by_action: dict[int, list[int]] = {}
        for b, a in block_actions.items():
            self.by_action.setdefault(a, []).append(b)
        movable_class = [a for a, blocks in self.by_action.items() if len(blocks) > 1]
        self.candidates = np.flatnonzero(np.isin(self.act, movable_class)).tolist() if movable_class else []
        self.self_loop = np.zeros(self.n_states, dtype=bool)
        self.self_loop[self.src[self.src == self.dst]] = True
        self.out_of = [[] for _ in range(self.n_states)]
        self.in_of = [[] for _ in range(self.n_states)]
        for t, (s, d) in enumerate(zip(self.src.tolist(), self.dst.tolist())):
            self.out_of[s].append(t)
            self.in_of[d].append(t)

    def _colour(self) -> None:
        self.colour, self.n_colours = _colour_observations(self.n_obs, self.obs, self.labels[self.src],
                                                           self.labels[self.dst], self.n_blocks)

    def run(self, budget: WorkBudget, max_rounds: int) -> tuple[np.ndarray, list]:
        """Up to ``max_rounds`` rounds, each a pass over the movable states (that many operations
        of ``budget``); a round, once started, is finished."""
        history = [self.n_colours]
        if not self.candidates:
            return self.labels, history
        best = (self.n_colours, self.labels.copy())
        for _ in range(max_rounds):
            if budget.exhausted() or not self._round():
                break
            budget.spend(len(self.candidates))
            self._colour()
            history.append(self.n_colours)
            if self.n_colours >= best[0]:
                break
            best = (self.n_colours, self.labels.copy())
        return best[1], history

    def _tables(self) -> None:
        """Evidence per (observation group, block, successor block), and successors per
        (block, raw observation) for the closure checks."""
        labels, colour, obs = self.labels, self.colour, self.obs
        # Sparse: at most one entry per transition, where a dense (group, block, block) table
        # outgrows memory (4,726 x 635 x 635 counts, 14 GiB, at 4,000 episodes of a coarse net).
        keys = self._support_key(colour[obs], labels[self.src], labels[self.dst])
        first, _, counts = unique_inverse(keys, return_counts=True)
        self.support: dict[int, int] = dict(zip(keys[first].tolist(), counts.tolist()))
        self.row_total = np.zeros((self.n_colours, self.n_blocks), dtype=np.int64)
        np.add.at(self.row_total, (colour[obs], labels[self.src]), 1)
        self.key_next: dict[int, dict[int, int]] = {}
        for k, d_b in zip((labels[self.src] * self.n_obs + obs).tolist(), labels[self.dst].tolist()):
            inner = self.key_next.setdefault(k, {})
            inner[d_b] = inner.get(d_b, 0) + 1

    def _support_key(self, x, b, d):
        """Key of the evidence count of (observation group x, block b, successor block d)."""
        return (x * self.n_blocks + b) * self.n_blocks + d

    def _round(self) -> int:
        """One pass over the movable states; returns how many moved."""
        self._tables()
        moved = 0
        for r in self.candidates:
            if self.self_loop[r]:
                continue
            here = int(self.labels[r])
            choice = self._best_block(r, here)
            if choice != here:
                self._move(r, here, choice)
                moved += 1
        return moved

    def _best_block(self, r: int, here: int) -> int:
        """The block of ``r``'s action where its transitions agree best, among those the closure allows."""
        incoming = self._incoming(r)
        if incoming is None:
            return here
        labels, colour, obs = self.labels, self.colour, self.obs
        outs = [(int(colour[obs[t]]), int(obs[t]), int(labels[self.dst[t]])) for t in self.out_of[r]]
        ins = [(int(colour[obs[t]]), int(labels[self.src[t]])) for t in self.in_of[r]]
        choice, choice_score = here, self._score(here, here, outs, ins)
        for b in self.by_action[int(self.act[r])]:
            if b == here or not self._fits(here, b, incoming, outs):
                continue
            s = self._score(b, here, outs, ins)
            if s > choice_score:
                choice, choice_score = b, s
        return choice

    def _incoming(self, r: int) -> dict[int, int] | None:
        """Transitions into ``r`` per (block, observation) key, or None when a key also leads to
        another state (then ``r`` cannot leave its block: that key would have two successors)."""
        incoming: dict[int, int] = {}
        for t in self.in_of[r]:
            k = int(self.labels[self.src[t]]) * self.n_obs + int(self.obs[t])
            incoming[k] = incoming.get(k, 0) + 1
        if any(sum(self.key_next[k].values()) != c for k, c in incoming.items()):
            return None
        return incoming

    def _fits(self, here: int, b: int, incoming: dict[int, int], outs: list) -> bool:
        """Whether ``r``'s outgoing transitions fit block ``b``'s recorded successors *after* the move.

        A transition into ``r`` from block ``b`` itself follows ``r`` into ``b``: its key ``(b, o)``
        then leads to ``b``, not ``here``, and must agree with ``r``'s own transition on ``o``.
        """
        for _, o, d_b in outs:
            k = b * self.n_obs + o
            successors = dict(self.key_next.get(k, {}))
            moved = incoming.get(k, 0)
            if moved:
                successors[here] -= moved
                if not successors[here]:
                    del successors[here]
                successors[b] = successors.get(b, 0) + moved
            if successors and set(successors) != {d_b}:
                return False
        return True

    def _score(self, b: int, here: int, outs: list, ins: list) -> int:
        """Agreeing minus disagreeing evidence of ``r``'s transitions if it sat in block ``b``."""
        support, row_total, key, total = self.support, self.row_total, self._support_key, 0
        own = 1 if b == here else 0
        for x, _, d_b in outs:
            agree = support.get(key(x, b, d_b), 0) - own
            total += agree - (row_total[x, b] - own - agree)
        for x, s_b in ins:
            agree = support.get(key(x, s_b, b), 0) - own
            total += agree - (row_total[x, s_b] - own - agree)
        return total

    def _move(self, r: int, here: int, choice: int) -> None:
        """Moves ``r`` from block ``here`` to ``choice``: evidence, closure tables, label."""
        labels, colour, obs, key_next, n_obs = self.labels, self.colour, self.obs, self.key_next, self.n_obs
        support, row_total, key = self.support, self.row_total, self._support_key
        for t in self.out_of[r]:
            x, d_b = int(colour[obs[t]]), int(labels[self.dst[t]])
            support[key(x, here, d_b)] -= 1
            support[key(x, choice, d_b)] = support.get(key(x, choice, d_b), 0) + 1
            row_total[x, here] -= 1
            row_total[x, choice] += 1
            k_old, k_new = here * n_obs + int(obs[t]), choice * n_obs + int(obs[t])
            key_next[k_old][d_b] -= 1
            if not key_next[k_old][d_b]:
                del key_next[k_old][d_b]
            inner = key_next.setdefault(k_new, {})
            inner[d_b] = inner.get(d_b, 0) + 1
        for t in self.in_of[r]:
            x, s_b = int(colour[obs[t]]), int(labels[self.src[t]])
            support[key(x, s_b, here)] -= 1
            support[key(x, s_b, choice)] = support.get(key(x, s_b, choice), 0) + 1
            k = s_b * n_obs + int(obs[t])
            key_next[k][here] -= 1
            if not key_next[k][here]:
                del key_next[k][here]
            key_next[k][choice] = key_next[k].get(choice, 0) + 1
        labels[r] = choice


def _observation_clique(n_obs, t_obs, g_src, g_dst, n_groups, budget: WorkBudget) -> int:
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
    while candidates.any() and not budget.exhausted():
        budget.spend()
        pick = np.flatnonzero(candidates)
        o = int(pick[np.argmax(n_entries[pick])])
        clique.append(o)
        candidates &= incompatible_with(o)
        candidates[o] = False
    return max(best, len(clique))
