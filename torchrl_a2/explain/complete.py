"""A machine made complete by asking its source, and the exact minimization of a complete machine.

A recorded Moore machine knows only the (state, observation code) pairs the episodes visited. A
source with finite codes (a machine network's ternary units) can be asked for any other pair, so
:func:`complete_machine` queries it on every pair of a reachable state and an observation code
recorded anywhere, closing the states under those codes: the machine then falls back only on
observation codes never recorded. A complete machine is minimized exactly and fast by partition
refinement (:func:`minimize_complete`): two states are equivalent when they emit one action and
every code sends them to equivalent states; the initial state, which emits nothing, joins the class
whose transitions it shares.
"""
from __future__ import annotations

import time

import numpy as np
from tqdm.auto import tqdm

from torchrl_a2.analysis.minimize import _relabel_by_first_visit
from torchrl_a2.analysis.moore import MooreMachine
from torchrl_a2.analysis.reduced import ReducedMooreMachine

from .source import CodeSource

__all__ = ["complete_machine", "minimize_complete"]


def _pack(rows: np.ndarray) -> np.ndarray:
    """Ternary rows ``[N, w]`` (w <= 39) as distinct int64 keys (base 3)."""
    place = 3 ** np.arange(rows.shape[1], dtype=np.int64)
    return (rows.astype(np.int64) + 1) @ place


class _Index:
    """Rows of ternary codes to dense ids, growing; looked up a batch at a time by their packed keys."""

    def __init__(self, rows: np.ndarray):
        rows = np.asarray(rows, dtype=np.int8)
        if rows.shape[1] > 39:
            raise ValueError(f"codes of {rows.shape[1]} units are too wide to complete the machine (at most 39)")
        self.rows = [rows]
        self.ids = {int(k): i for i, k in enumerate(_pack(rows))}
        self.size = len(rows)

    def ids_of(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ids of ``rows`` (new rows get new ids) and the mask of the rows that were new."""
        keys = _pack(rows)
        uniq, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
        ids = np.empty(len(uniq), dtype=np.int64)
        new = []
        for u, key in enumerate(uniq.tolist()):
            found = self.ids.get(key)
            if found is None:
                found = self.ids[key] = self.size
                self.size += 1
                new.append(u)
            ids[u] = found
        if new:
            self.rows.append(rows[first[new]])
        fresh = np.zeros(len(uniq), dtype=bool)
        fresh[new] = True
        return ids[inverse.reshape(-1)], fresh[inverse.reshape(-1)] & (np.arange(len(keys)) == first[inverse.reshape(-1)])

    def array(self) -> np.ndarray:
        return np.concatenate(self.rows)


#: Rows (state, code pairs) a source is asked at once: a block's activations stay in the cache (a
#: hidden layer of 128 units over 16,384 rows is 8 MiB), where the 262,144 rows of a BFS chunk took
#: twice as long through the shipped hybrid machine's transition, with the same bits.
QUERY_ROWS = 1 << 14


def _query(source: CodeSource, states: np.ndarray, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``source.query`` over ``states`` a few at a time (each pair's answer is its own)."""
    per_call = max(1, QUERY_ROWS // max(len(codes), 1))
    parts = [source.query(states[i:i + per_call], codes) for i in range(0, len(states), per_call)]
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def _query_all(mmn: MooreMachine, source: CodeSource, max_states: int, block: int, max_transitions: int, bar):
    """BFS over (state, recorded code): the queried transitions, the grown state and action indexes
    (``bar`` counts the states queried out of those found so far)."""
    states, actions = _Index(mmn.hidden_codes), _Index(mmn.action_codes)
    state_action = [np.asarray(mmn.state_action, dtype=np.int64)]
    m = len(mmn.observation_codes)
    src, obs, dst = [], [], []
    done, complete = 0, True
    while done < states.size:
        if states.size > max_states or states.size * m > max_transitions:
            complete = False
            break
        chunk = np.arange(done, min(states.size, done + max(1, block // max(m, 1))))
        codes = states.array()[chunk]  # with the initial-state unit
        nxt, act = _query(source, codes, mmn.observation_codes)
        flat = np.concatenate([nxt.reshape(-1, nxt.shape[-1]), np.zeros((nxt.shape[0] * m, 1), np.int8)], 1)
        ids, fresh = states.ids_of(flat)
        action_ids, _ = actions.ids_of(act.reshape(-1, act.shape[-1]))
        state_action.append(action_ids[fresh][np.argsort(ids[fresh], kind="stable")])
        src.append(np.repeat(chunk, m)), obs.append(np.tile(np.arange(m), len(chunk))), dst.append(ids)
        bar.total = max(states.size, 1)
        bar.update(int(chunk[-1]) + 1 - done)
        done = int(chunk[-1]) + 1
    cat = (lambda parts: np.concatenate(parts) if parts else np.zeros(0, np.int64))
    return states, actions, np.concatenate(state_action), (cat(src), cat(obs), cat(dst)), complete


def _merge_recorded(mmn: MooreMachine, qs, qo, qd):
    """The queried transitions sorted by (state, code) with the recorded ones they lack, and the
    recorded counts; refuses a source that disagrees with its own recording."""
    m = np.int64(max(mmn.n_observations, 1))
    order = np.argsort(qs * m + qo, kind="stable")
    qs, qo, qd = qs[order], qo[order], qd[order]
    keys = qs * m + qo
    rk = mmn.transition_state * m + mmn.transition_observation
    pos = np.minimum(np.searchsorted(keys, rk), max(len(keys) - 1, 0))
    found = (keys[pos] == rk) if len(keys) else np.zeros(len(rk), dtype=bool)
    wrong = np.flatnonzero(found & (qd[pos] != mmn.transition_next)) if len(keys) else np.zeros(0, np.int64)
    if len(wrong):
        i = wrong[0]
        raise RuntimeError(f"the source disagrees with its own recording: state {mmn.transition_state[i]} on code "
                           f"{mmn.transition_observation[i]} was recorded going to {mmn.transition_next[i]}, the "
                           f"source answers {qd[pos[i]]} (is it the net that was recorded?)")
    if not found.all():  # recorded transitions of states never queried (an incomplete machine)
        qs = np.concatenate([qs, mmn.transition_state[~found]])
        qo = np.concatenate([qo, mmn.transition_observation[~found]])
        qd = np.concatenate([qd, mmn.transition_next[~found]])
        order = np.argsort(qs * m + qo, kind="stable")
        qs, qo, qd = qs[order], qo[order], qd[order]
    count = np.zeros(len(qs), dtype=np.int64)
    count[np.searchsorted(qs * m + qo, rk)] = mmn.transition_count
    return qs, qo, qd, count


def complete_machine(mmn: MooreMachine, source: CodeSource, max_states: int = 20_000,
                     block: int = 1 << 18, max_transitions: int = 20_000_000,
                     progress: bool = False) -> tuple[MooreMachine, dict]:
    """``mmn`` with every (reachable state, recorded code) pair asked of ``source``.

    Stops growing at ``max_states`` states or ``max_transitions`` table entries (states times
    recorded codes; memory grows with it): the machine is then complete only for the states
    queried, and ``info["complete"]`` says so. Returns the machine and ``info``: how many states and
    transitions were recorded and how many queried. Recorded counts and episodes are kept; a
    queried transition counts 0. ``progress`` shows the states queried out of those found so far.
    """
    if not source.finite:
        raise ValueError("complete_machine needs a source with finite codes (source.finite)")
    with tqdm(total=max(mmn.n_states, 1), desc="complete", disable=not progress, unit="state") as bar:
        states, actions, state_action, (qs, qo, qd), complete = _query_all(mmn, source, max_states, block,
                                                                            max_transitions, bar)
    ts, to, tn, count = _merge_recorded(mmn, qs, qo, qd)
    n = states.size
    hidden, action_codes = states.array(), actions.array()
    mean = None
    if mmn.state_mean_action is not None:
        mean = np.full((n, mmn.state_mean_action.shape[1]), np.nan)
        mean[:mmn.n_states] = mmn.state_mean_action
    machine = MooreMachine(
        hidden_codes=hidden, observation_codes=mmn.observation_codes, action_codes=action_codes,
        state_action=state_action, state_count=np.concatenate([mmn.state_count, np.zeros(n - mmn.n_states, np.int64)]),
        transition_state=ts, transition_observation=to, transition_next=tn, transition_count=count,
        episode_state_index=mmn.episode_state_index, episode_observation_index=mmn.episode_observation_index,
        episode_offsets=mmn.episode_offsets, has_initial=mmn.has_initial, state_mean_action=mean)
    info = {"complete": complete, "recorded_states": int(mmn.n_states), "queried_states": int(n - mmn.n_states),
            "recorded_transitions": int(len(mmn.transition_state)),
            "queried_transitions": int(len(ts) - len(mmn.transition_state)), "observation_codes": int(len(mmn.observation_codes))}
    return machine, info


def _refine(table: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Moore partition refinement of a complete ``table [n, m]`` from ``labels``, to the fixpoint."""
    count = len(np.unique(labels))
    while True:
        _, labels = np.unique(np.concatenate([labels[:, None], labels[table]], 1), axis=0, return_inverse=True)
        labels = labels.reshape(-1)
        new = int(labels.max()) + 1
        if new == count:
            return labels
        count = new


def minimize_complete(machine: MooreMachine) -> ReducedMooreMachine:
    """The exact minimal machine of a complete ``machine`` (every state has a transition on every
    observation code), verified. ``proven_minimal`` is a proof: its lower bound is its size."""
    t0 = time.perf_counter()
    n, m = machine.n_states, machine.n_observations
    table = np.full((n, m), -1, dtype=np.int64)
    table[machine.transition_state, machine.transition_observation] = machine.transition_next
    if (table < 0).any():
        raise ValueError("minimize_complete needs a complete machine: use minimize() for a partial one")
    silent = machine.state_action < 0  # the initial state emits nothing
    start = np.where(silent, machine.state_action.max() + 1 + np.arange(n), machine.state_action)
    labels = _refine(table, start)
    rows = labels[table]
    for s in np.flatnonzero(silent):  # join a class with the same transitions (not reached by any transition)
        same = np.flatnonzero((rows == rows[s]).all(1) & ~silent)
        if len(same):
            labels[s] = labels[same[0]]
    _, labels = np.unique(labels, return_inverse=True)
    state_group = _relabel_by_first_visit(labels.reshape(-1), machine.episode_state_index)
    n_groups = int(state_group.max()) + 1
    rep = np.zeros(n_groups, dtype=np.int64)
    rep[state_group[::-1]] = np.arange(n)[::-1]  # the lowest member of each group
    _, obs_group = np.unique(state_group[table[rep]].T, axis=0, return_inverse=True)
    obs_group = obs_group.reshape(-1)
    if len(machine.episode_observation_index):
        obs_group = _relabel_by_first_visit(obs_group, machine.episode_observation_index)
    n_obs = int(obs_group.max()) + 1
    stats = {"method": "partition refinement (complete machine)", "raw_states": n, "raw_observations": m,
             "seconds_total": time.perf_counter() - t0}
    reduced = ReducedMooreMachine.from_partition(machine, state_group, obs_group, n_groups, n_obs, stats=stats)
    report = reduced.verify(machine)
    if not report.ok:
        raise RuntimeError(f"internal error: the minimized complete machine does not reproduce it: {report}")
    return reduced
