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

import time

import numpy as np
from tqdm.auto import tqdm

from .._codes import unique_int, unique_inverse
from ..moore import MooreMachine
from .budget import WorkBudget, check_work_limit
from .exact import MAX_CLAUSES, _sat_residue
from .incompatibility import _class_cliques, _incompatible_streamed, incompatible_pairs, state_lower_bound
from .merging import _greedy_closed_partition, _repair_for_observations, closed_partition_is_valid
from .observations import _colour_observations, _observation_clique, _refine_for_observations
from ..reduced import ReducedMooreMachine

__all__ = ["minimize", "MAX_CLAUSES", "WORK_LIMIT", "WorkBudget", "incompatible_pairs", "state_lower_bound",
           "closed_partition_is_valid"]

#: minimize()'s default operation budget per step (merge attempts, candidate moves, clique steps,
#: SAT conflicts): it binds before the default 20 s on this project's machines, so results do not
#: depend on the machine's speed or load.
WORK_LIMIT = 2_000_000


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


def minimize(machine: MooreMachine, *, time_limit: float = 20.0, work_limit: int | None = WORK_LIMIT,
             exact: bool = True, max_gap: int = 6, max_group: int | None = 64,
             max_clauses: int = MAX_CLAUSES, progress: bool = False) -> ReducedMooreMachine:
    """Reduces a recorded Moore machine to a closed cover with as few states as it can prove.

    The result always reproduces every recorded transition and action (it is verified
    before being returned). ``lower_bound`` is proven (incompatibility clique, raised by
    UNSAT answers of the exact solver), so ``proven_minimal`` is a proof, not a guess.

    Args:
        machine: the recorded machine.
        time_limit: seconds for each step (block merging, the exact SAT stage, the observation
            refinement and clique): a safety net behind ``work_limit``.
        work_limit: operations for each step (merge attempts, SAT conflicts, candidate moves,
            clique steps; :class:`WorkBudget`); ``None``: seconds only. The bounds found when a
            budget runs out are reported, and ``stats["budget"]`` says which limit bound where.
        exact: run the SAT stage when the greedy bound is above the lower bound.
        max_gap: the largest ``k`` for which the SAT stage asks for ``lower bound + k``
            states (larger models grow quickly).
        max_group: how many states (those of most evidence) are paired per recorded
            (observation, action) to derive incompatibilities; ``None`` pairs them all. The
            pairs grow with the square of a code's frequency; a subset keeps the lower
            bound valid, possibly weaker. Closure itself always uses every transition.
        max_clauses: the SAT stage's clause budget. Each encoding's clauses are estimated
            before any is built (about 0.2 KB each as Python lists); one over the budget is
            skipped (``"skipped (encoding too large)"`` in ``stats["sat"]``), and the greedy
            cover and the lower bound stand.
        progress: show a bar over the steps (lower bound, greedy cover, exact stage, observation
            groups, verification), with the bounds found so far.

    Details of the run (times, bounds of each stage, SAT answers) are in ``result.stats``.
    The same machine, ``work_limit`` and options give the same result on any machine, as long as
    no ``time_limit`` binds (``stats["budget_bound"]`` is then ``None`` or ``"operations"``); where
    one does (``"time"``), the result is still verified and its bounds still proven, but another
    run may stop elsewhere.

    Examples:
        >>> from torchrl_a2.analysis import MooreMachine, minimize, synthetic_machine_data
        >>> synth = synthetic_machine_data(n_states=8, n_actions=5, n_episodes=40, n_steps=40, seed=3)
        >>> reduced = minimize(MooreMachine.from_rollouts(synth.data))
        >>> reduced.n_states, reduced.proven_minimal
        (8, True)
    """
    _check_options(machine, time_limit, work_limit, max_clauses)
    budget, budgets = _step_budgets(work_limit, time_limit)
    t0 = time.perf_counter()
    stats: dict = {"raw_states": machine.n_states, "raw_observations": machine.n_observations}
    with tqdm(total=5, desc="minimize", disable=not progress, unit="step") as bar:
        state_group, obs_group, lower, obs_lower = _partitions(machine, budget, exact, max_gap, max_group,
                                                               max_clauses, stats, bar)
        _record_budgets(budgets, stats)
        stats["seconds_total"] = time.perf_counter() - t0
        reduced = ReducedMooreMachine.from_partition(machine, state_group, obs_group, lower, obs_lower, stats=stats)
        report = reduced.verify(machine)
        _advance(bar, states=reduced.n_states)
    if not report.ok:
        raise RuntimeError(f"internal error: the reduced machine does not reproduce its data: {report}")
    return reduced


def _partitions(machine: MooreMachine, budget, exact: bool, max_gap: int, max_group, max_clauses: int, stats: dict,
                bar) -> tuple:
    """``(state groups, observation groups, state lower bound, observation lower bound)``: the lower
    bound, the greedy cover, the exact stage where the bounds differ, then the observation groups."""
    ip, iq, cliques, lower = _lower_bound(machine, max_group, stats)
    _advance(bar, lower=lower)
    labels, confident, upper = _upper_bound(machine, budget("greedy"), stats)
    _advance(bar, lower=lower, upper=upper)
    if exact and upper > lower:
        labels, upper, lower = _exact_residue(machine, ip, iq, cliques, lower, upper, labels, confident,
                                              budget, max_gap, stats, max_clauses)
    _advance(bar, lower=lower, upper=upper)
    stats.setdefault("sat", [])
    state_group, obs_group, obs_lower = _observation_groups(machine, labels, budget, stats)
    _advance(bar, lower=lower, upper=upper)
    return state_group, obs_group, min(lower, upper), obs_lower


def _advance(bar, **bounds) -> None:
    """One step of :func:`minimize` done: the bar moves and shows the bounds found so far."""
    bar.set_postfix(bounds, refresh=False)
    bar.update()


def _check_options(machine, time_limit, work_limit, max_clauses) -> None:
    """Refuses what :func:`minimize` cannot run on: not a MooreMachine, an empty one, a bad limit."""
    if not isinstance(machine, MooreMachine):
        raise TypeError(f"minimize() takes a MooreMachine, got {type(machine).__name__}")
    if machine.n_states == 0:
        raise ValueError("cannot minimize an empty machine (no states)")
    if isinstance(max_clauses, bool) or not isinstance(max_clauses, (int, np.integer)) or max_clauses < 1:
        raise ValueError(f"max_clauses must be a positive integer, got {max_clauses!r}")
    check_work_limit("work_limit", work_limit)
    if isinstance(time_limit, bool) or not isinstance(time_limit, (int, float)) or not time_limit > 0:
        raise ValueError(f"time_limit must be a number of seconds > 0, got {time_limit!r}")


def _step_budgets(work_limit: int | None, time_limit: float):
    """``budget(step, cap=None)``, which starts a step's :class:`WorkBudget` (at most ``cap``
    seconds when given), and the dict that keeps each step's budget by name."""
    budgets: dict = {}

    def budget(step: str, cap: float | None = None) -> WorkBudget:  # one a step, from when it starts
        b = WorkBudget(work_limit, time_limit if cap is None else min(cap, time_limit))
        budgets[step] = b
        return b
    return budget, budgets


def _record_budgets(budgets: dict, stats: dict) -> None:
    """``stats["budget"]``: what each step spent; ``stats["budget_bound"]``: which limit bound, if any."""
    stats["budget"] = {step: b.record() for step, b in budgets.items()}
    bounds = {b.bound for b in budgets.values()}
    stats["budget_bound"] = "time" if "time" in bounds else ("operations" if "operations" in bounds else None)


def _lower_bound(machine: MooreMachine, max_group, stats: dict):
    """Steps 1-2: incompatible pairs ``(ip, iq)``, the clique of each action class, the bound."""
    t0 = time.perf_counter()
    ip, iq, n_constraints = _incompatible_streamed(machine, max_group)  # the constraint pairs in chunks
    stats["constraint_pairs"] = int(n_constraints)
    stats["incompatible_pairs"] = int(len(ip))
    t1 = time.perf_counter()
    cliques, clique_exact = _class_cliques(machine, ip, iq)
    lower = max(1, sum(len(v) for v in cliques.values()))
    stats.update(clique_lower_bound=lower, clique_exact=clique_exact,
                 seconds_incompatibility=t1 - t0, seconds_clique=time.perf_counter() - t1)
    return ip, iq, cliques, lower


def _upper_bound(machine: MooreMachine, budget: WorkBudget, stats: dict):
    """Step 3: the greedy closed cover, its confident blocks, and its size."""
    t2 = time.perf_counter()
    labels, confident = _greedy_closed_partition(machine, budget)
    if not closed_partition_is_valid(machine, labels):
        raise RuntimeError("internal error: the greedy partition is not a closed cover")
    upper = len(unique_int(labels))
    stats.update(greedy_states=upper, seconds_greedy=time.perf_counter() - t2)
    return labels, confident, upper


def _exact_residue(machine, ip, iq, cliques, lower, upper, labels, confident, budget, max_gap, stats,
                   max_clauses):
    """Step 4: SAT for ``lower + k`` blocks; a smaller cover replaces the greedy one (its
    unconstrained states placed again by observation evidence), UNSAT answers raise ``lower``.
    ``budget(step)`` starts a step's budget."""
    sat_budget = budget("sat")
    sat_log: list = []
    t3 = time.perf_counter()
    sat_labels, lower = _sat_residue(machine, ip, iq, cliques, lower, upper, sat_budget, max_gap, sat_log,
                                     max_clauses, hint=labels)
    if sat_labels is not None and closed_partition_is_valid(machine, sat_labels):
        n_sat = len(unique_int(sat_labels))
        if n_sat < upper:
            labels, upper = sat_labels, n_sat
            # The solver places unconstrained states anywhere: place them again by
            # observation evidence, keeping the solver's count.
            try:
                repaired = _repair_for_observations(machine, sat_labels, confident, budget("repair"))
            except TimeoutError:
                repaired = None
            if repaired is not None and len(unique_int(repaired)) <= n_sat:
                labels = repaired
                stats["repaired"] = True
    stats["seconds_sat"] = time.perf_counter() - t3
    stats["sat"] = sat_log
    return labels, upper, lower


def _observation_groups(machine: MooreMachine, labels: np.ndarray, budget, stats: dict):
    """Step 5: state groups numbered by first visit, moved where the observation groups shrink;
    the observation groups of the final state groups, and their lower bound.
    ``budget(step, cap)`` starts a step's budget (``cap``: at most that many seconds)."""
    t4 = time.perf_counter()
    visit_order = machine.episode_state_index
    refined, history = _refine_for_observations(machine, _relabel_by_first_visit(labels, visit_order),
                                                budget("refine"))
    state_group = _relabel_by_first_visit(refined, visit_order)
    n_groups = int(state_group.max()) + 1
    g_src = state_group[machine.transition_state]
    g_dst = state_group[machine.transition_next]
    # Coloured again for the renumbered groups: the colouring visits groups by number.
    obs_group, n_obs_groups = _colour_observations(
        machine.n_observations, machine.transition_observation, g_src, g_dst, n_groups)
    obs_lower = _observation_clique(machine.n_observations, machine.transition_observation, g_src, g_dst,
                                    n_groups, budget("clique", cap=10.0))
    stats["observation_refinement"] = history
    if len(machine.episode_observation_index):
        obs_group = _relabel_by_first_visit(obs_group, machine.episode_observation_index)
    stats.update(observation_groups=n_obs_groups, observation_lower_bound=obs_lower,
                 seconds_observations=time.perf_counter() - t4)
    return state_group, obs_group, obs_lower
