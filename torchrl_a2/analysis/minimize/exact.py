"""Step 4: the exact residue, a SAT model of a closed cover with ``lower bound + k`` blocks."""
from __future__ import annotations

import threading
import time

import numpy as np

from .._codes import unique_int, unique_inverse
from ..moore import MooreMachine
from .budget import WorkBudget
from .incompatibility import _pairs_in_runs


# ====================================================================== exact SAT residue
class _Unsat(Exception):
    pass


class _TooLarge(Exception):
    """The encoding would exceed its clause budget (a Python list of clauses: ~0.2 KB each)."""


MAX_CLAUSES = 4_000_000  # minimize()'s default budget: about 1 GB of Python clause lists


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
                 gap: int, budget: WorkBudget, max_clauses: int):
        self.clauses: list[list[int]] = []
        self._layout(machine.state_action, cliques, gap)
        estimate = self._clause_estimate(machine, ip, iq)
        if estimate > max_clauses:  # refused before a single clause is built
            raise _TooLarge(estimate)
        self._choice_clauses()
        self._clique_clauses(cliques)
        self._incompatibility_clauses(ip, iq)
        if budget.exhausted():
            raise TimeoutError
        self._closure_clauses(machine)
        if budget.exhausted():
            raise TimeoutError
        if gap > 0:
            self._gap_clauses(cliques, gap)

    def _layout(self, act: np.ndarray, cliques: dict, gap: int) -> None:
        """Colour ranges per state (``first``, ``count``), their variables (``var0``), private colours."""
        n = len(act)
        classes = sorted(cliques)
        start, n_colours = {}, 0
        for c in classes:
            start[c] = n_colours
            n_colours += len(cliques[c]) + gap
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
        self.n_colours, self.classes, self.dc, self.has_var = n_colours, classes, dc, has_var
        self.first, self.count, self.var0, self.private, self.top = first, count, var0, private, top
        self.start = start
        self.size = {c: len(cliques[c]) + gap for c in classes}
        self.state_class = act

    def _clause_estimate(self, machine: MooreMachine, ip: np.ndarray, iq: np.ndarray) -> int:
        """About how many clauses the model will have: the choice clauses (one per state and its
        pairwise at-most-one, a sequential counter of about 3 per colour for don't-cares), one per
        colour of each same-class incompatible pair, and the closure rows with about as many
        at-most-one pairs."""
        count, act = self.count, self.state_class
        chosen = count[self.has_var & (act >= 0)]
        choice = int((1 + chosen * (chosen - 1) // 2).sum()) + int((1 + 3 * count[self.dc]).sum())
        incompatible = int(count[ip[self._same_class(ip, iq)]].sum())
        closure = int((count[machine.transition_state] * count[machine.transition_next]).sum())
        return choice + incompatible + 2 * closure

    def _same_class(self, ip: np.ndarray, iq: np.ndarray) -> np.ndarray:
        """Which incompatible pairs lie within one action class and have a colour to choose."""
        act = self.state_class
        return (act[ip] >= 0) & (act[ip] == act[iq]) & self.has_var[ip]

    def _x_lit(self, states: np.ndarray, colours: np.ndarray) -> np.ndarray:
        """Literal 'state has colour' (0 = constant true: a fixed state)."""
        count = self.count
        return np.where(count[states] > 1, self.var0[states] + colours - self.first[states], 0)

    def _choice_clauses(self) -> None:
        """Exactly one colour per state with a choice (don't-care states: at most one, or private)."""
        from pysat.card import CardEnc, EncType

        act, count, var0, has_var, clauses = self.state_class, self.count, self.var0, self.has_var, self.clauses
        for k in unique_int(count[has_var]).tolist():
            states = np.flatnonzero(has_var & (count == k) & (act >= 0))
            if not len(states):
                continue
            block = var0[states, None] + np.arange(k)[None, :]
            clauses += block.tolist()
            a, b = np.triu_indices(k, 1)
            clauses += np.stack([-block[:, a], -block[:, b]], -1).reshape(-1, 2).tolist()
        for v in self.dc.tolist():
            lits = list(range(int(var0[v]), int(var0[v] + count[v])))
            if v in self.private:
                lits.append(self.private[v][1])
            clauses.append(lits)
            enc = CardEnc.atmost(lits, 1, top_id=self.top, encoding=EncType.seqcounter)
            self.top = max(self.top, enc.nv)
            clauses += enc.clauses

    def _clique_clauses(self, cliques: dict) -> None:
        """Clique members fix the first colours of their class (symmetry breaking)."""
        for c in self.classes:
            members = np.asarray(cliques[c], dtype=np.int64)
            lits = self._x_lit(members, self.start[c] + np.arange(len(members)))
            self.clauses += [[int(l)] for l in lits if l != 0]

    def _incompatibility_clauses(self, ip: np.ndarray, iq: np.ndarray) -> None:
        """Directly incompatible pairs within a class (redundant, helps propagation)."""
        same = self._same_class(ip, iq)
        pi, qi = ip[same], iq[same]
        row, colour = _expand_ranges(self.first[pi], self.count[pi])
        lp, lq = self._x_lit(pi[row], colour), self._x_lit(qi[row], colour)
        both = (lp != 0) & (lq != 0)
        self.clauses += np.stack([-lp[both], -lq[both]], 1).tolist()
        self.clauses += [[int(-l)] for l in lp[(lq == 0) & (lp != 0)]]

    def _closure_clauses(self, machine: MooreMachine) -> None:
        """Closure through transition variables ``y[o, i, j]``, at most one ``j`` per ``(o, i)``."""
        first, count, private = self.first, self.count, self.private
        src, obs, dst = machine.transition_state, machine.transition_observation, machine.transition_next
        n_all = self.n_colours + len(private)
        reps = count[src] * count[dst]
        t = np.repeat(np.arange(len(src)), reps)
        r = np.arange(int(reps.sum())) - np.repeat(np.cumsum(reps) - reps, reps)
        ci = first[src[t]] + r // count[dst[t]]
        cj = first[dst[t]] + r % count[dst[t]]
        lp, ld = self._x_lit(src[t], ci), self._x_lit(dst[t], cj)
        obs_t = obs[t]
        if private:
            obs_t, ci, cj, lp, ld = self._private_successors(src, obs, dst, obs_t, ci, cj, lp, ld)
        key = (obs_t * n_all + ci) * n_all + cj
        yfirst, yidx = unique_inverse(key)
        ykeys = key[yfirst]
        y = self.top + 1 + yidx.reshape(-1)
        self.top += len(ykeys)
        for sel, cols in (((lp != 0) & (ld != 0), (-lp, -ld, y)), ((lp != 0) & (ld == 0), (-lp, y)),
                          ((lp == 0) & (ld != 0), (-ld, y)), ((lp == 0) & (ld == 0), (y,))):
            if sel.any():
                self.clauses += np.stack([c[sel] for c in cols], 1).tolist()
        a, b = _pairs_in_runs(ykeys // n_all)
        ybase = self.top - len(ykeys) + 1
        self.clauses += np.stack([-(ybase + a), -(ybase + b)], 1).tolist()

    def _private_successors(self, src, obs, dst, obs_t, ci, cj, lp, ld):
        """Closure rows of transitions into a don't-care state's private colour. A private colour
        as a source constrains nothing (it has one member, one row per observation); as a
        successor it must be the only successor of its (o, i)."""
        first, count, private = self.first, self.count, self.private
        extra_t, extra_i, extra_j, extra_lp, extra_ld = [], [], [], [], []
        for k in np.flatnonzero(np.isin(dst, list(private))).tolist():
            colour_j, lit_j = private[int(dst[k])]
            p = int(src[k])
            for i in range(int(first[p]), int(first[p] + count[p])):
                extra_t.append(k), extra_i.append(i), extra_j.append(colour_j)
                extra_lp.append(int(self._x_lit(np.array([p]), np.array([i]))[0])), extra_ld.append(lit_j)
        if not extra_t:
            return obs_t, ci, cj, lp, ld
        return (np.concatenate([obs_t, obs[np.asarray(extra_t)]]), np.concatenate([ci, extra_i]),
                np.concatenate([cj, extra_j]), np.concatenate([lp, extra_lp]), np.concatenate([ld, extra_ld]))

    def _gap_clauses(self, cliques: dict, gap: int) -> None:
        """At most ``gap`` colours beyond the cliques (used-indicators, ordered per class)."""
        from pysat.card import ITotalizer

        act, has_var, var0, dc, clauses = self.state_class, self.has_var, self.var0, self.dc, self.clauses
        counted = []
        for c in self.classes:
            k_c = len(cliques[c])
            used = list(range(self.top + 1, self.top + 1 + gap))
            self.top += gap
            members = np.flatnonzero((act == c) & has_var)
            for g_i, u in enumerate(used):
                lits = self._x_lit(members, np.full(len(members), self.start[c] + k_c + g_i))
                clauses += np.stack([-lits, np.full(len(lits), u)], 1).tolist()
                dc_lits = var0[dc] + self.start[c] + k_c + g_i
                clauses += [[-int(l), u] for l in dc_lits]
            clauses += [[-hi, lo] for hi, lo in zip(used[1:], used[:-1])]
            counted += used
        counted += [lit for _, lit in self.private.values()]
        if len(counted) > gap:
            tot = ITotalizer(lits=counted, ubound=gap, top_id=self.top)
            self.top = tot.top_id
            clauses += tot.cnf.clauses
            clauses.append([-tot.rhs[gap]])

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


def _solve_within(clauses, budget: WorkBudget, phases=None, solver_name: str = "g4"):
    """Returns (status, model): status True/False, or None when the budget ran out. The solver's
    conflicts are the budget's operations (a conflict budget binds at the same point on any
    machine); the seconds are a safety net (an interrupt from a timer).

    ``phases``: literals the solver tries first (a hint, not a constraint).
    """
    from pysat.solvers import Solver

    remaining = budget.remaining_seconds()
    if remaining <= 0 or budget.exhausted():
        return None, None
    with Solver(name=solver_name, bootstrap_with=clauses) as solver:
        if phases:
            solver.set_phases(phases)
        conflicts = budget.remaining_operations()
        if conflicts is not None:
            solver.conf_budget(max(conflicts, 1))
        timer = threading.Timer(remaining, solver.interrupt)
        timer.start()
        try:
            status = solver.solve_limited(expect_interrupt=True)
        finally:
            timer.cancel()
        budget.spend(solver.accum_stats().get("conflicts", 0))
        if status is None and budget.bound is None:
            budget.bound = "time" if budget.remaining_seconds() <= 0 else "operations"
        return status, (solver.get_model() if status else None)


def _sat_residue(machine, ip, iq, cliques, lower, upper, budget: WorkBudget, max_gap, log, max_clauses: int,
                hint=None):
    """Ascending SAT search for closed covers with lower + gap states.

    Returns (labels or None, proven lower bound).
    """
    for gap in range(0, min(max_gap, upper - lower - 1) + 1):
        if budget.exhausted():
            break
        started = time.perf_counter()
        try:
            model = _CoverModel(machine, ip, iq, cliques, gap, budget, max_clauses)
        except _Unsat:
            log.append({"gap": gap, "status": "unsat (encoding)", "seconds": time.perf_counter() - started})
            lower = max(lower, sum(len(v) for v in cliques.values()) + gap + 1)
            continue
        except TimeoutError:
            log.append({"gap": gap, "status": "timeout (encoding)", "seconds": time.perf_counter() - started})
            break
        except _TooLarge as err:  # larger gaps only grow: the greedy cover and the clique bound stand
            log.append({"gap": gap, "status": "skipped (encoding too large)", "clauses_estimate": err.args[0],
                        "clause_limit": max_clauses, "seconds": time.perf_counter() - started})
            break
        phases = model.phases(hint, cliques) if hint is not None else None
        status, assignment = _solve_within(model.clauses, budget, phases)
        log.append({"gap": gap, "status": {True: "sat", False: "unsat", None: "timeout"}[status],
                    "variables": model.top, "clauses": len(model.clauses),
                    "seconds": time.perf_counter() - started})
        if status is None:
            break
        if status:
            return model.decode(assignment), lower
        lower = max(lower, sum(len(v) for v in cliques.values()) + gap + 1)
    return None, lower
