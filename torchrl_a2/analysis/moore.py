"""The Moore machine network (MMN) recorded from the codes of a quantized recurrent policy."""
from __future__ import annotations

from dataclasses import dataclass, fields as dataclass_fields
from pathlib import Path

import numpy as np
from tensordict import TensorDictBase


from torchrl_a2.errors import RecordedConflictError, RecordsError
from torchrl_a2.keys import HIDDEN_CODE

from ._codes import codes_to_strs, hash_keys, pack_codes, strs_to_codes, unique_int, unique_inverse, unique_rows, unique_rows_of
from ._data import Rollouts, read_rollouts
from ._json import (MachineFileError, as_ints, check_type, dump_json, read_bool, read_field, read_ints,
                    read_codes, read_machine, read_mean_action, read_offsets)
from .machine import (Edges, MachineGraph, adopt_tables, convert_fields, int8_array, int64_array,
                      optional_float64_array, tables_of)

__all__ = ["MooreMachine", "MooreTables", "Conflict", "recorded_transitions"]


@dataclass(frozen=True)
class Conflict:
    """A contradiction in the recorded data.

    ``kind == "action"``: state ``state`` was seen emitting several actions (``values`` are
    action indices, ``counts`` how often each was seen). ``kind == "transition"``: the pair
    (``state``, ``observation``) was seen with several successor states (``values``).
    """

    kind: str
    state: int
    observation: int
    values: tuple
    counts: tuple

    def __str__(self) -> str:
        seen = ", ".join(f"{v} x{c}" for v, c in zip(self.values, self.counts))
        if self.kind == "action":
            return f"state {self.state} emits actions {seen}"
        return f"state {self.state} on observation {self.observation} goes to {seen}"


def recorded_transitions(rollouts: Rollouts, hidden: np.ndarray, observation: np.ndarray,
                         initial: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(source, observation, successor) index triples of the steps of ``rollouts``.

    ``hidden``/``observation`` are per-step state and observation indices; ``initial`` the
    per-episode index of the state before step 0, or None. At step ``t`` the net reads
    ``o_t`` and moves from ``h_{t-1}`` to ``h_t``: so step 0 is a transition only from the
    initial state.
    """
    first = rollouts.is_first_step()
    later = ~first
    src = np.empty(rollouts.n_steps, dtype=np.int64)
    src[1:] = hidden[:-1]
    src = src[later]
    obs = observation[later]
    dst = hidden[later]
    if initial is not None:
        src = np.concatenate([initial, src])
        obs = np.concatenate([observation[first], obs])
        dst = np.concatenate([hidden[first], dst])
    return src, obs, dst


def _group_conflicts(key_a: np.ndarray, key_b: np.ndarray, value: np.ndarray, n_values: int):
    """Unique (key, value) with counts, the majority value per key and the conflicting keys."""
    n_b = int(key_b.max()) + 1 if len(key_b) else 1
    key = key_a * n_b + key_b
    if len(key) and (int(key.max()) + 1) * int(n_values) < 2 ** 62:
        # (key, value) as one integer: one sort of the values, no stable argsort.
        combo = np.sort(key * np.int64(n_values) + value)
        head = np.empty(len(combo), dtype=bool)
        head[0] = True
        np.not_equal(combo[1:], combo[:-1], out=head[1:])
        starts = np.flatnonzero(head)
        uniq, counts = combo[starts], np.diff(np.append(starts, len(combo)))
        del combo, head
        ukey, uval = uniq // n_values, uniq % n_values
    else:
        # (key, value) through the key's dense rank: key * n_values would overflow int64 with
        # millions of states, observations and successors (8M each: 5e20).
        key_first, key_rank = unique_inverse(key)
        combo = key_rank * np.int64(n_values) + value
        first, _, counts = unique_inverse(combo, return_counts=True)
        uniq = combo[first]
        ukey, uval = key[key_first][uniq // n_values], uniq % n_values
    return _majority(ukey, uval, counts, n_b)


def _majority(ukey: np.ndarray, uval: np.ndarray, counts: np.ndarray, n_b: int):
    """:func:`_group_conflicts` from the unique (key, value) pairs, sorted by (key, value)."""
    if len(ukey) > 1 and bool((ukey[1:] == ukey[:-1]).any()):
        # Majority per key: sort by (key, -count), first row of each key wins (ties: lowest value).
        order = np.lexsort((uval, -counts, ukey))
        ukey, uval, counts = ukey[order], uval[order], counts[order]
    else:  # one value per key (no conflict): already in that order
        return ukey // n_b, ukey % n_b, uval, counts, []
    head = np.ones(len(ukey), dtype=bool)
    head[1:] = ukey[1:] != ukey[:-1]
    starts = np.flatnonzero(head)
    sizes = np.diff(np.append(starts, len(ukey)))
    total = np.add.reduceat(counts, starts) if len(starts) else counts[:0]
    conflicts = []
    for s, size in zip(starts[sizes > 1], sizes[sizes > 1]):
        conflicts.append((int(ukey[s]), tuple(int(v) for v in uval[s:s + size]),
                          tuple(int(c) for c in counts[s:s + size])))
    return ukey[head] // n_b, ukey[head] % n_b, uval[head], total, conflicts


#: Steps per chunk of episodes that :meth:`MooreMachine.from_rollouts` reads at a time: per-step
#: codes (and decoded actions) are only ever held for one chunk, as compact integer ids beyond it.
CHUNK_STEPS = 1 << 17


class _Collision(Exception):
    """Two different codes share a 64-bit hash: the build falls back to sorting the full codes."""


class _CodeTable:
    """The distinct codes of one key met so far, looked up by a 64-bit key each: the packed code
    itself for codes of up to 32 trits, else its hash, checked against the full packed code (a
    collision raises :class:`_Collision`). A code gets a slot when first met; :meth:`ids` numbers
    the codes by first position, as :func:`unique_rows_of` does."""

    def __init__(self, width: int):
        self.width, self.n = width, 0
        self.sorted_keys, self.sorted_slot = np.zeros(0, np.uint64), np.zeros(0, np.int64)
        self.packed, self.rows, self.first = [], [], []

    def add(self, codes: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """Slots of the rows of ``codes`` ``[n, D]``, found at global ``positions`` (increasing)."""
        packed = pack_codes(codes)
        key = packed[:, 0] if packed.shape[1] == 1 else hash_keys(packed)
        slot = np.full(len(key), -1, dtype=np.int64)
        if self.n:
            at = np.minimum(np.searchsorted(self.sorted_keys, key), self.n - 1)
            hit = self.sorted_keys[at] == key
            slot[hit] = self.sorted_slot[at[hit]]
            np.minimum.at(self.first_pos, slot[hit], positions[hit])  # an initial code of a later chunk
        miss = np.flatnonzero(slot < 0)
        if len(miss):
            first, inverse = unique_inverse(key[miss])
            slot[miss] = self.n + inverse
            new = miss[first]  # sorted by key; each its first row among the misses
            self.packed.append(packed[new])
            self.rows.append(np.asarray(codes[new], dtype=np.int8))
            self.first.append(positions[new])
            keys = np.concatenate([self.sorted_keys, key[new]])
            order = np.argsort(keys, kind="stable")
            self.sorted_keys = keys[order]
            self.sorted_slot = np.concatenate([self.sorted_slot, self.n + np.arange(len(new))])[order]
            self.n += len(new)
            self.packed, self.rows, self.first = ([np.concatenate(x)] for x in (self.packed, self.rows, self.first))
        if packed.shape[1] > 1 and not (self.packed[0][slot] == packed).all():
            raise _Collision
        return slot

    @property
    def first_pos(self) -> np.ndarray:
        return self.first[0]

    def ids(self) -> tuple[np.ndarray, np.ndarray]:
        """The codes numbered by first position (``[U, D]``) and the id of each slot."""
        if not self.n:
            return np.zeros((0, self.width), dtype=np.int8), np.zeros(0, dtype=np.int64)
        order = np.argsort(self.first_pos, kind="stable")
        id_of_slot = np.empty(self.n, dtype=np.int64)
        id_of_slot[order] = np.arange(self.n)
        return self.rows[0][order], id_of_slot


@dataclass
class _Indexed:
    """The recorded steps as compact integer ids: what :meth:`MooreMachine.from_rollouts` builds on."""

    offsets: np.ndarray  # [E + 1] episode offsets of the valid steps
    hidden_codes: np.ndarray
    hidden_index: np.ndarray  # [N]
    init_index: np.ndarray | None  # [E]
    observation_codes: np.ndarray
    obs_index: np.ndarray  # [N]
    action_codes: np.ndarray
    action_index: np.ndarray  # [E + N] with initial action codes, else [N]
    has_initial_action: bool
    mean_action: np.ndarray | None  # [states, D]


def _index_in_memory(data: TensorDictBase) -> _Indexed:
    """:class:`_Indexed` of ``data`` read whole (flat layouts, and the exact path after a collision)."""
    rollouts = read_rollouts(data)
    n_ep = rollouts.n_episodes
    init = rollouts.initial_hidden_code
    # The parts are uniqued without concatenating them: the steps' codes may be a memory map.
    hidden_codes, hidden_index = unique_rows_of([rollouts.hidden_code] if init is None
                                                else [init, rollouts.hidden_code])
    init_index = None
    if init is not None:
        init_index, hidden_index = hidden_index[:n_ep], hidden_index[n_ep:]
    observation_codes, obs_index = unique_rows(rollouts.observation_code)
    action_all = rollouts.action_code
    if rollouts.initial_action_code is not None:
        action_all = np.concatenate([rollouts.initial_action_code, action_all])
    action_codes, action_index = unique_rows(action_all)
    mean_action = None
    if "action" in rollouts.extras and rollouts.extras["action"].ndim == 2:
        act = rollouts.extras["action"]
        mean_action = np.zeros((len(hidden_codes), act.shape[1]))
        np.add.at(mean_action, hidden_index, act)
    return _Indexed(rollouts.offsets, hidden_codes, hidden_index, init_index, observation_codes, obs_index,
                    action_codes.reshape(-1, rollouts.action_code.shape[1]), action_index,
                    rollouts.initial_action_code is not None, mean_action)


def _episode_chunks(data: TensorDictBase):
    """``data`` as consecutive ranges of episodes, each about :data:`CHUNK_STEPS` steps (slices of
    the TensorDict: a memory-mapped record is read range by range); None for a flat ``[N]`` layout."""
    if not isinstance(data, TensorDictBase):
        return None
    probe = data.get(HIDDEN_CODE, None)
    if data.batch_dims == 2:
        n_ep, n_t = data.batch_size
    elif data.batch_dims == 1 and probe is not None and probe.ndim == 3:
        n_ep, n_t = probe.shape[:2]
    else:
        return None
    if n_ep == 0 or n_t == 0:
        return None
    per = max(1, CHUNK_STEPS // n_t)
    return [(e, data[e:e + per]) for e in range(0, n_ep, per)]


def _read_chunk(data: TensorDictBase, chunk: TensorDictBase) -> Rollouts:
    """:func:`read_rollouts` of a chunk; refused data is refused as the whole would be (same message)."""
    try:
        return read_rollouts(chunk)
    except RecordsError:
        read_rollouts(data)  # raises the error the whole data gives, with its episode numbers
        raise


def _index_streamed(data: TensorDictBase, chunks) -> _Indexed:
    """:class:`_Indexed` read chunk by chunk: per step only a slot (int64) per key is kept; the ids
    are the slots numbered by first appearance, so the result is :func:`_index_in_memory`'s."""
    n_ep = len(data) if data.batch_dims == 1 else data.batch_size[0]
    # Slots per key and chunk; "i"/"j": of the initial hidden/action codes (before every step, as read whole).
    tables, slots, lengths, sums = {}, {"h": [], "o": [], "a": [], "i": [], "j": []}, [], [None, 0]
    has_init, has_init_action, steps = False, False, 0
    for e0, chunk in chunks:
        ro = _read_chunk(data, chunk)
        if not tables:
            has_init, has_init_action = ro.initial_hidden_code is not None, ro.initial_action_code is not None
            tables = {k: _CodeTable(c.shape[1]) for k, c in
                      (("h", ro.hidden_code), ("o", ro.observation_code), ("a", ro.action_code))}
        pos = n_ep + steps + np.arange(ro.n_steps)
        eps = e0 + np.arange(ro.n_episodes)
        if has_init:
            slots["i"].append(tables["h"].add(ro.initial_hidden_code, eps))
        if has_init_action:
            slots["j"].append(tables["a"].add(ro.initial_action_code, eps))
        slots["h"].append(tables["h"].add(ro.hidden_code, pos))
        slots["o"].append(tables["o"].add(ro.observation_code, pos - n_ep))
        slots["a"].append(tables["a"].add(ro.action_code, pos))
        act = ro.extras.get("action")
        if act is not None and act.ndim == 2:
            sums = [_slot_sums(sums[0], slots["h"][-1], act, tables["h"].n), sums[1] + 1]
        lengths.append(ro.lengths)
        steps += ro.n_steps
    return _indexed_from_slots(tables, slots, lengths, sums, has_init_action)


def _slot_sums(acc: np.ndarray | None, slot: np.ndarray, act: np.ndarray, n_slots: int) -> np.ndarray:
    """``acc`` (per slot sums of the decoded actions so far, grown to ``n_slots``) plus a chunk's,
    added step after step as ``np.add.at`` over all steps would (the same floating-point sums)."""
    out = np.zeros((n_slots, act.shape[1]))
    if acc is not None:
        out[:len(acc)] = acc
    for c in range(act.shape[1]):
        np.add.at(out[:, c], slot, act[:, c])
    return out


def _indexed_from_slots(tables, slots, lengths, sums, has_init_action) -> _Indexed:
    """The slots of :func:`_index_streamed` as ids numbered by first appearance."""
    (h_codes, h_id), (o_codes, o_id), (a_codes, a_id) = (tables[k].ids() for k in "hoa")
    # Per step a slot becomes an id: in place, chunk by chunk (no second [N] array per key).
    hidden_index, obs_index, action_index = (_map_inplace(slots[k], ids) for k, ids in
                                             (("h", h_id), ("o", o_id), ("a", a_id)))
    init_index = _map_inplace(slots["i"], h_id) if slots["i"] else None
    if slots["j"]:
        action_index = np.concatenate([_map_inplace(slots["j"], a_id), action_index])
    mean_action = None
    if sums[1] and sums[1] == len(lengths):  # decoded actions in every chunk
        mean_action = np.zeros((len(h_codes), sums[0].shape[1]))
        mean_action[h_id[:len(sums[0])]] = sums[0]
    offsets = np.concatenate([[0], np.cumsum(np.concatenate(lengths))]).astype(np.int64)
    return _Indexed(offsets, h_codes, hidden_index, init_index, o_codes, obs_index, a_codes, action_index,
                    has_init_action, mean_action)


def _map_inplace(parts: list, id_of_slot: np.ndarray) -> np.ndarray:
    for part in parts:
        part[:] = id_of_slot[part]
    return np.concatenate(parts) if len(parts) != 1 else parts[0]


def _index(data: TensorDictBase) -> _Indexed:
    """The recorded steps as ids: streamed chunk by chunk where the layout allows, else read whole."""
    chunks = _episode_chunks(data)
    if chunks is None:
        return _index_in_memory(data)
    try:
        return _index_streamed(data, chunks)
    except _Collision:  # about 1e-6 for millions of codes: sort the full codes instead, exact either way
        return _index_in_memory(data)


def _state_actions(ix: _Indexed, n_states: int) -> tuple[np.ndarray, list[Conflict]]:
    """The action each state emits (-1 where none was recorded; the most frequent where several
    were) and the states that emitted several."""
    emit_state = ix.hidden_index
    if ix.has_initial_action:
        emit_state = np.concatenate([ix.init_index, ix.hidden_index])
    s_keys, _, s_action, _, action_conflicts = _group_conflicts(
        emit_state, np.zeros_like(emit_state), ix.action_index, max(1, len(ix.action_codes)))
    state_action = np.full(n_states, -1, dtype=np.int64)
    state_action[s_keys] = s_action
    return state_action, [Conflict("action", k, -1, v, c) for k, v, c in action_conflicts]


def _transitions(rollouts: Rollouts, ix: _Indexed, n_states: int) -> tuple[tuple, list[Conflict]]:
    """The recorded transitions ``(state, observation, successor, count)`` (the most frequent
    successor where several were, counted by its own steps only) and the pairs that had several."""
    src, obs, dst = recorded_transitions(rollouts, ix.hidden_index, ix.obs_index, ix.init_index)
    t_state, t_obs, t_next, t_count, trans_conflicts = _group_conflicts(src, obs, dst, n_states)
    conflicts = []
    if trans_conflicts:
        n_obs_max = int(obs.max()) + 1
        conflicts = [Conflict("transition", k // n_obs_max, k % n_obs_max, v, c) for k, v, c in trans_conflicts]
        # Counts of a conflicting pair: only the kept successor's.
        kept = {(c.state, c.observation): c.counts[0] for c in conflicts}
        for i in range(len(t_state)):
            key = (int(t_state[i]), int(t_obs[i]))
            if key in kept:
                t_count[i] = kept[key]
    return (t_state, t_obs, t_next, t_count), conflicts


def _refuse_conflicts(conflicts: list[Conflict]) -> None:
    """Raises the :class:`~torchrl_a2.errors.RecordedConflictError` listing (the first five of) the
    data's contradictions (a ``ValueError``, as before)."""
    shown = "; ".join(str(c) for c in conflicts[:5])
    raise RecordedConflictError(
        f"the recorded data contradicts itself in {len(conflicts)} place(s): {shown}"
        f"{' ...' if len(conflicts) > 5 else ''}. A deterministic quantized policy should "
        f"not produce this; pass on_conflict='majority' to keep the most frequent choice "
        f"(the conflicts are then listed in `machine.conflicts`)"
    )


def _episode_sequences(rollouts: Rollouts, ix: _Indexed) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-episode state and observation sequences, flat, and their offsets (initial state first
    when recorded)."""
    hidden_index, init_index, obs_index = ix.hidden_index, ix.init_index, ix.obs_index
    if init_index is None:
        later = ~rollouts.is_first_step()
        return hidden_index, obs_index[later], rollouts.offsets
    lengths = rollouts.lengths
    ep_offsets = np.concatenate([[0], np.cumsum(lengths + 1)])
    episode_states = np.empty(ep_offsets[-1], dtype=np.int64)
    pos = np.arange(rollouts.n_steps) + np.repeat(np.arange(rollouts.n_episodes), lengths) + 1
    episode_states[pos] = hidden_index
    episode_states[ep_offsets[:-1]] = init_index
    return episode_states, obs_index, ep_offsets


def _state_mean_actions(ix: _Indexed, n_states: int) -> np.ndarray | None:
    """The mean decoded action of each state (NaN where none was recorded), from the per-state sums
    in ``ix`` (divided in place); None without decoded actions."""
    mean_action = ix.mean_action
    if mean_action is not None:
        counts = np.bincount(ix.hidden_index, minlength=n_states)
        mean_action[counts > 0] /= counts[counts > 0, None]
        mean_action[counts == 0] = np.nan
    return mean_action


@dataclass(frozen=True, kw_only=True, eq=False)
class MooreTables:
    """The arrays of a :class:`MooreMachine` (converted to their dtypes when built).

    Codes are ``int8`` rows, indices and counts ``int64``. The per-episode sequences are flat: the
    states of episode ``e`` are ``episode_state_index[episode_offsets[e]:episode_offsets[e + 1]]``.
    """

    hidden_codes: np.ndarray
    observation_codes: np.ndarray
    action_codes: np.ndarray
    state_action: np.ndarray
    state_count: np.ndarray
    transition_state: np.ndarray
    transition_observation: np.ndarray
    transition_next: np.ndarray
    transition_count: np.ndarray
    episode_state_index: np.ndarray
    episode_observation_index: np.ndarray
    episode_offsets: np.ndarray
    has_initial: bool = False
    conflicts: list = ()
    state_mean_action: np.ndarray | None = None

    def __post_init__(self):
        convert_fields(self, {**dict.fromkeys(("hidden_codes", "observation_codes", "action_codes"), int8_array),
                              **dict.fromkeys(MooreMachine._ARRAYS[3:], int64_array),
                              "has_initial": bool, "conflicts": list, "state_mean_action": optional_float64_array})


class MooreMachine(MachineGraph):
    """A Moore machine recorded from rollouts: raw codes indexed, transitions as observed.

    States are the unique hidden codes, observations the unique observation codes, actions
    the unique action codes; each state emits one action (``state_action``, -1 where never
    recorded, e.g. the initial state), and each recorded (state, observation) pair has one
    successor. The machine is incompletely specified: most pairs are never recorded.

    Build it with :meth:`from_rollouts`. Per-episode state sequences are kept
    (:meth:`episode_states`): with ``initial_hidden_code`` in the data, sequence ``e`` starts
    with the initial state. ``episode_observations(e)[k]`` is the observation read on the
    transition from ``episode_states(e)[k]`` to ``episode_states(e)[k + 1]``.

    Examples:
        >>> from torchrl_a2.analysis import MooreMachine, synthetic_machine_data
        >>> data = synthetic_machine_data(n_states=6, n_actions=4, n_episodes=8, n_steps=20, seed=0).data
        >>> mmn = MooreMachine.from_rollouts(data)
        >>> mmn.n_states > 6
        True
    """

    def __init__(self, tables: MooreTables | None = None, /, **given):
        """From a :class:`MooreTables`, or from its fields as keywords (``MooreMachine(hidden_codes=...,
        ...)``); each field becomes the attribute of the same name."""
        adopt_tables(self, tables_of("MooreMachine", MooreTables, tables, given))

    @property
    def tables(self) -> MooreTables:
        """The machine's arrays as a :class:`MooreTables` (``MooreMachine(m.tables) == m``)."""
        return MooreTables(**{f.name: getattr(self, f.name) for f in dataclass_fields(MooreTables)})

    # ------------------------------------------------------------------ building
    @classmethod
    def from_rollouts(cls, data: TensorDictBase, *, on_conflict: str = "raise") -> "MooreMachine":
        """Builds the machine from recorded codes.

        Args:
            data: TensorDict ``[E, T]`` with ``observation_code``, ``hidden_code``,
                ``action_code``, optional ``mask``, ``initial_hidden_code``,
                ``initial_action_code`` and ``action`` (decoded actions, averaged per state
                for tables). A flat ``[N]`` TensorDict with an episode id key is reshaped.
            on_conflict: ``"raise"`` (default) refuses data where a state emits two actions
                or a (state, observation) pair has two successors, listing them;
                ``"majority"`` keeps the most frequent choice and lists the others in
                :attr:`conflicts`.
        """
        if on_conflict not in ("raise", "majority"):
            raise ValueError(f"on_conflict must be 'raise' or 'majority', got {on_conflict!r}")
        ix = _index(data)
        rollouts = Rollouts(observation_code=None, hidden_code=None, action_code=None, offsets=ix.offsets)
        n_states = len(ix.hidden_codes)
        state_action, conflicts = _state_actions(ix, n_states)
        (t_state, t_obs, t_next, t_count), transition_conflicts = _transitions(rollouts, ix, n_states)
        conflicts += transition_conflicts
        if conflicts and on_conflict == "raise":
            _refuse_conflicts(conflicts)
        init_index = ix.init_index
        visits = ix.hidden_index if init_index is None else np.concatenate([init_index, ix.hidden_index])
        episode_states, episode_obs, ep_offsets = _episode_sequences(rollouts, ix)
        return cls(hidden_codes=ix.hidden_codes, observation_codes=ix.observation_codes,
                   action_codes=ix.action_codes, state_action=state_action,
                   state_count=np.bincount(visits, minlength=n_states), transition_state=t_state,
                   transition_observation=t_obs, transition_next=t_next, transition_count=t_count,
                   episode_state_index=episode_states, episode_observation_index=episode_obs,
                   episode_offsets=ep_offsets, has_initial=init_index is not None, conflicts=conflicts,
                   state_mean_action=_state_mean_actions(ix, n_states))

    # ------------------------------------------------------------------ views
    @property
    def n_states(self) -> int:
        return len(self.hidden_codes)

    @property
    def n_observations(self) -> int:
        return len(self.observation_codes)

    @property
    def n_actions(self) -> int:
        return len(self.action_codes)

    @property
    def n_transitions(self) -> int:
        """Number of recorded (state, observation) pairs."""
        return len(self.transition_state)

    @property
    def n_episodes(self) -> int:
        return len(self.episode_offsets) - 1

    @property
    def initial_states(self) -> np.ndarray:
        """The states the episodes start in (sorted, unique)."""
        return unique_int(self.episode_state_index[self.episode_offsets[:-1]])

    def episode_states(self, episode: int) -> np.ndarray:
        return self.episode_state_index[self.episode_offsets[episode]:self.episode_offsets[episode + 1]]

    def episode_observations(self, episode: int) -> np.ndarray:
        start = self.episode_offsets[episode] - episode
        stop = self.episode_offsets[episode + 1] - episode - 1
        return self.episode_observation_index[start:stop]

    # ------------------------------------------------------------------ MachineGraph
    @property
    def state_actions(self) -> np.ndarray:
        return self.state_action

    @property
    def state_counts(self) -> np.ndarray:
        return self.state_count

    @property
    def state_mean_actions(self) -> np.ndarray | None:
        return self.state_mean_action

    def edges(self) -> Edges:
        return Edges(self.transition_state, self.transition_observation, self.transition_next, self.transition_count)

    def state_hidden_code(self, state: int) -> np.ndarray:
        return self.hidden_codes[state]

    def successor(self, state: int, observation: int) -> int:
        """Recorded successor of (state, observation), -1 if never recorded."""
        hit = np.flatnonzero((self.transition_state == state) & (self.transition_observation == observation))
        return int(self.transition_next[hit[0]]) if len(hit) else -1

    def state_action_code(self, state: int) -> np.ndarray | None:
        a = int(self.state_action[state])
        return None if a < 0 else self.action_codes[a]

    def summary(self) -> str:
        lines = [
            f"MooreMachine: {self.n_states} states, {self.n_observations} observations, "
            f"{self.n_actions} actions, {self.n_transitions} recorded transitions, "
            f"{self.n_episodes} episodes"
        ]
        if self.conflicts:
            lines.append(f"  {len(self.conflicts)} conflicts kept by majority, e.g. {self.conflicts[0]}")
        return "\n".join(lines)

    def __repr__(self) -> str:
        return (f"MooreMachine(n_states={self.n_states}, n_observations={self.n_observations}, "
                f"n_actions={self.n_actions}, n_transitions={self.n_transitions}, n_episodes={self.n_episodes})")

    # ------------------------------------------------------------------ equality / JSON
    _ARRAYS = ("hidden_codes", "observation_codes", "action_codes", "state_action", "state_count",
               "transition_state", "transition_observation", "transition_next", "transition_count",
               "episode_state_index", "episode_observation_index", "episode_offsets")

    def __eq__(self, other) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        if self.has_initial != other.has_initial or self.conflicts != other.conflicts:
            return False
        if not all(np.array_equal(getattr(self, k), getattr(other, k)) for k in self._ARRAYS):
            return False
        if (self.state_mean_action is None) != (other.state_mean_action is None):
            return False
        return self.state_mean_action is None or np.allclose(
            self.state_mean_action, other.state_mean_action, equal_nan=True)

    __hash__ = None

    def to_aalpy(self, initial: int | None = None):
        """This machine as an ``aalpy.automata.MooreMachine`` (:func:`~torchrl_a2.analysis.exchange.to_aalpy`)."""
        from .exchange import to_aalpy
        return to_aalpy(self, initial)

    @classmethod
    def from_aalpy(cls, automaton) -> "MooreMachine":
        """An AALpy ``MooreMachine`` read back as a MooreMachine (:func:`~torchrl_a2.analysis.exchange.from_aalpy`)."""
        from .exchange import from_aalpy
        return from_aalpy(automaton)

    def to_dict(self) -> dict:
        out = {"type": "MooreMachine", "version": 1, "has_initial": self.has_initial}
        for k in ("hidden_codes", "observation_codes", "action_codes"):
            arr = getattr(self, k)
            out[k] = {"width": int(arr.shape[1]), "codes": codes_to_strs(arr)}
        for k in self._ARRAYS[3:]:
            out[k] = getattr(self, k).tolist()
        out["conflicts"] = [{"kind": c.kind, "state": c.state, "observation": c.observation,
                             "values": list(c.values), "counts": list(c.counts)} for c in self.conflicts]
        out["state_mean_action"] = None if self.state_mean_action is None else [
            [None if np.isnan(v) else float(v) for v in row] for row in self.state_mean_action]
        return out

    @classmethod
    def from_dict(cls, d: dict) -> "MooreMachine":
        """The machine :meth:`to_dict` wrote; every field is checked first (:class:`MachineFileError`
        naming the field and what was expected), so a malformed file is refused before use."""
        check_type(d, "MooreMachine")
        has_initial = read_bool(d, "has_initial")
        codes = {k: read_codes(d, k) for k in ("hidden_codes", "observation_codes", "action_codes")}
        n_states, n_obs, n_actions = (len(codes[k]) for k in ("hidden_codes", "observation_codes", "action_codes"))
        arrays = {"state_action": read_ints(d, "state_action", length=n_states, lo=-1, hi=n_actions),
                  "state_count": read_ints(d, "state_count", length=n_states, lo=0),
                  **_read_transitions(d, n_states, n_obs), **_read_episodes(d, n_states, n_obs)}
        conflicts = _read_conflicts(d, n_states, n_obs, n_actions)
        sma = read_mean_action(d, "state_mean_action", n_states)
        return cls(**codes, **arrays, has_initial=has_initial, conflicts=conflicts, state_mean_action=sma)

    def to_json(self, path: str | Path | None = None) -> str:
        """JSON text of the machine; also written to ``path`` when given."""
        return dump_json(self.to_dict(), path)

    @classmethod
    def from_json(cls, text_or_path: str | Path) -> "MooreMachine":
        """Reads :meth:`to_json` output (JSON text or a path), refusing a malformed file by name."""
        return read_machine(cls, text_or_path)


# ---------------------------------------------------------------------- reading JSON
def _read_transitions(d: dict, n_states: int, n_obs: int) -> dict:
    """The recorded transitions: four lists of one length, states and observations in range, each
    (state, observation) pair once, counts non-negative."""
    n = read_field(d, "transition_state", "a list of states")
    n = len(n) if isinstance(n, list) else -1
    out = {"transition_state": read_ints(d, "transition_state", lo=0, hi=n_states),
           "transition_observation": read_ints(d, "transition_observation", length=n, lo=0, hi=n_obs),
           "transition_next": read_ints(d, "transition_next", length=n, lo=0, hi=n_states),
           "transition_count": read_ints(d, "transition_count", length=n, lo=0)}
    pairs = out["transition_state"] * max(n_obs, 1) + out["transition_observation"]
    if len(unique_int(pairs)) != len(pairs):
        raise MachineFileError("fields 'transition_state', 'transition_observation': a (state, observation) "
                               "pair is listed twice (a recorded pair has one successor)")
    return out


def _read_episodes(d: dict, n_states: int, n_obs: int) -> dict:
    """The per-episode sequences: offsets into the state sequence, one observation fewer per episode."""
    states = read_ints(d, "episode_state_index", lo=0, hi=n_states)
    offsets = read_offsets(d, "episode_offsets", len(states))
    n_read = len(states) - (len(offsets) - 1)  # an episode of k states reads k - 1 observations
    observations = read_ints(d, "episode_observation_index", length=n_read, lo=0, hi=n_obs)
    return {"episode_state_index": states, "episode_offsets": offsets, "episode_observation_index": observations}


def _read_conflicts(d: dict, n_states: int, n_obs: int, n_actions: int) -> list[Conflict]:
    """The conflicts kept by majority: kinds, states, observations and values in range."""
    items = d.get("conflicts", [])
    if not isinstance(items, list):
        raise MachineFileError(f"field 'conflicts': expected a list, got {type(items).__name__}")
    out = []
    for i, c in enumerate(items):
        key = f"conflicts[{i}]"
        kind = read_field(c, "kind", "'action' or 'transition'") if isinstance(c, dict) else None
        if kind not in ("action", "transition"):
            raise MachineFileError(f"field {key!r}: expected an object of kind 'action' or 'transition'")
        action = kind == "action"
        state = as_ints([read_field(c, "state", "a state")], f"{key}.state", lo=0, hi=n_states)[0]
        obs = as_ints([read_field(c, "observation", "an observation")], f"{key}.observation",
                      lo=-1 if action else 0, hi=0 if action else n_obs)[0]
        values = as_ints(read_field(c, "values", "a list"), f"{key}.values", lo=0, hi=n_actions if action else n_states)
        counts = as_ints(read_field(c, "counts", "a list"), f"{key}.counts", lo=0)
        if len(values) != len(counts):
            raise MachineFileError(f"field {key!r}: expected as many counts as values")
        out.append(Conflict(kind, int(state), int(obs), tuple(values.tolist()), tuple(counts.tolist())))
    return out
