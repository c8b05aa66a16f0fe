"""Step 3: the upper bound, evidence-driven state merging with closure (a closed cover)."""
from __future__ import annotations

import numpy as np

from .._codes import unique_int, unique_inverse
from ..moore import MooreMachine
from .budget import WorkBudget
from .observations import _colour_observations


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


def _greedy_closed_partition(machine: MooreMachine, budget: WorkBudget) -> tuple[np.ndarray, np.ndarray]:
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
    _merge_blocks(m, blocks.reds, budget)
    return m.roots(), confident


def _repair_for_observations(machine: MooreMachine, labels: np.ndarray, confident: np.ndarray,
                             budget: WorkBudget) -> np.ndarray:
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
        budget.spend()
        if budget.exhausted():
            raise TimeoutError
    rest = np.flatnonzero(~confident)
    order = rest[np.argsort(machine.state_action[rest] < 0, kind="stable")].tolist()
    blocks.place_by_observations(machine, order)
    _merge_blocks(m, blocks.reds, budget)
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


def _merge_blocks(m: _ClosedMerger, reds: set, budget: WorkBudget) -> None:
    """Merges whole blocks of one action while some merge stays consistent (best first), each
    trial merge one operation of ``budget``; a pass, once started, is finished."""
    while not budget.exhausted():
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
                    budget.spend()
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
    _, key_rank = unique_inverse(key)  # dense: key * n_lab overflows int64 with millions of raw states
    full = unique_int(key_rank * n_lab + labels[machine.transition_next])
    return len(unique_int(full // n_lab)) == len(full)
