"""The key Moore machine network (KMMN): the states most episodes pass through (A² step 8).

The *attention* of a state is the number of studied episodes that visit it. A *key state* has
sufficient attention (visited by at least ``threshold`` of the studied episodes; the paper
uses 85% of 20 episodes, i.e. 17) or starts an episode; every other state is a *relay* state.
The KMMN keeps the key states and connects them through the relay states between them.

Works on a recorded :class:`~torchrl_a2.analysis.moore.MooreMachine` (raw states) or on a
:class:`~torchrl_a2.analysis.reduced.ReducedMooreMachine` (state groups: each episode's raw
state sequence read as its sequence of groups).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np


from ._json import (MachineFileError, as_ints, check_type, dump_json, is_int, read_field, read_ints, read_machine)
from ._codes import str_to_code, unique_int
from .machine import Edges, MachineGraph, adopt_tables, convert_fields, int64_array, tables_of
from .moore import MooreMachine
from .reduced import ReducedMooreMachine

__all__ = ["KeyState", "KeyTransition", "KeyMooreMachine", "KeyTables", "DEFAULT_THRESHOLD", "DEFAULT_EPISODES"]

DEFAULT_THRESHOLD = 0.85
DEFAULT_EPISODES = 20
# Floating point: 0.56 * 100 is 56.00000000000001; a state seen in 56 of 100 episodes is key at 0.56.
_TOLERANCE = 1e-9


@dataclass(frozen=True)
class KeyState:
    """A key state of the KMMN.

    Attributes:
        index: dense key index (initial key states first, then by underlying state id).
        state: the underlying state (raw state of a MooreMachine, group of a reduced machine).
        attention: number of studied episodes visiting the state.
        initial: whether some studied episode starts in it.
        action_code: the action code the state emits (None when never recorded).
        action: the mean decoded action of the state (None when the machine has no decoded
            actions or the state was never seen emitting).
        hidden_code: the state's hidden code as a ``'-0+'`` string (a group's most visited code).
    """

    index: int
    state: int
    attention: int
    initial: bool
    action_code: tuple | None
    action: tuple | None
    hidden_code: str | None = None


@dataclass(frozen=True)
class KeyTransition:
    """A KMMN transition ``source -> target`` between key indices.

    Attributes:
        count: how often the studied episodes went from ``source`` to ``target`` with only
            relay states (or nothing) in between; 0 for a structural-only transition.
        n_episodes: in how many studied episodes that happened.
        min_relays: fewest relay states between them: on the observed passages for an
            observed transition, on the machine's transition graph for a structural one.
    """

    source: int
    target: int
    count: int
    n_episodes: int
    min_relays: int


def _check_threshold(threshold) -> float:
    value = float(threshold)
    if not 0.0 < value <= 1.0:
        raise ValueError(f"threshold must be in (0, 1] (a fraction of the studied episodes), got {threshold!r}")
    return value


def _studied_episodes(episodes, n_available: int) -> list[int]:
    """The episode ids to study: None -> the first 20 (or all), int n -> the first n, or a list."""
    if n_available == 0:
        raise ValueError("the machine has no recorded episodes")
    if episodes is None:
        return list(range(min(DEFAULT_EPISODES, n_available)))
    if isinstance(episodes, (int, np.integer)):
        n = int(episodes)
        if not 1 <= n <= n_available:
            raise ValueError(f"cannot study the first {n} episodes: the machine has {n_available} episodes")
        return list(range(n))
    chosen = [int(e) for e in episodes]
    if not chosen:
        raise ValueError("the episode list is empty: study at least one episode")
    seen = set()
    for e in chosen:
        if not 0 <= e < n_available:
            raise ValueError(f"episode index {e} is out of range: the machine has {n_available} episodes "
                             f"(0..{n_available - 1})")
        if e in seen:
            raise ValueError(f"episode {e} is listed twice; each studied episode counts once")
        seen.add(e)
    return chosen


def _machine_view(machine):
    """What the KMMN needs of a machine: per-state actions and the transition graph."""
    if not isinstance(machine, MachineGraph) or isinstance(machine, KeyMooreMachine):
        raise TypeError(f"a KMMN is built from a MooreMachine or a ReducedMooreMachine, got {type(machine).__name__}")
    edges = machine.edges()
    hidden = machine.hidden_code_strings() if len(machine.hidden_codes) else [None] * machine.n_states
    return (machine.n_states, machine.state_actions, machine.action_codes, machine.state_mean_actions,
            edges.source, edges.target, hidden)


def _successor_lists(n_states: int, src: np.ndarray, dst: np.ndarray) -> list[np.ndarray]:
    """Distinct successors of each state (the MMN's transition graph, observations dropped)."""
    pairs = np.unique(np.stack([src, dst], 1), axis=0) if len(src) else np.zeros((0, 2), np.int64)
    starts = np.searchsorted(pairs[:, 0], np.arange(n_states + 1))
    return [pairs[starts[s]:starts[s + 1], 1] for s in range(n_states)]


def _structural_links(key_states: np.ndarray, is_key: np.ndarray, successors) -> dict:
    """``{(k, k'): fewest relays}`` for key states joined by a chain through relay states only.

    One breadth-first search per key state; a key state ends a chain (the search does not
    pass through it), so each link found has only relay states inside.
    """
    links = {}
    for k in key_states:
        depth = {}
        frontier = deque()
        for nxt in successors[k]:
            if is_key[nxt]:
                links.setdefault((int(k), int(nxt)), 0)
            elif nxt not in depth:
                depth[nxt] = 1
                frontier.append(nxt)
        while frontier:
            s = frontier.popleft()
            for nxt in successors[s]:
                if is_key[nxt]:
                    pair = (int(k), int(nxt))
                    if pair not in links:  # BFS order: the first hit has the fewest relays
                        links[pair] = depth[s]
                elif nxt not in depth:
                    depth[nxt] = depth[s] + 1
                    frontier.append(nxt)
    return links


@dataclass(frozen=True, kw_only=True, eq=False)
class KeyTables:
    """The fields of a :class:`KeyMooreMachine` (converted when built; ``threshold`` checked).

    ``episode_key_visits[i]``: the key index of every key-state visit of studied episode ``i``, in
    order, uncollapsed; ``episode_key_steps[i]``: the position of that visit in the episode's state
    sequence. ``initial_states`` are the underlying machine's (the attribute ``machine_initial_states``).
    """

    key_states: Sequence[KeyState]
    attention: np.ndarray
    initial_states: np.ndarray
    episodes: Sequence[int]
    threshold: float
    episode_key_visits: Sequence[Sequence[int]]
    episode_key_steps: Sequence[Sequence[int]]
    observed_transitions: Sequence[KeyTransition]
    structural_transitions: Sequence[KeyTransition] | None = None
    machine_type: str = "MooreMachine"

    def __post_init__(self):
        def arrays(seqs):
            return [np.asarray(v, dtype=np.int64) for v in seqs]

        convert_fields(self, {"key_states": list, "attention": int64_array, "initial_states": int64_array,
                              "episodes": lambda v: [int(e) for e in v], "threshold": _check_threshold,
                              "episode_key_visits": arrays, "episode_key_steps": arrays,
                              "observed_transitions": list,
                              "structural_transitions": lambda v: None if v is None else list(v)})


#: Fields of :class:`KeyTables` kept under another attribute name on a :class:`KeyMooreMachine`.
_RENAMED = {"initial_states": "machine_initial_states"}


class KeyMooreMachine(MachineGraph):
    """The key Moore machine network: key states and the transitions between them.

    Build it with :meth:`from_machine`. Two kinds of KMMN transition:

    * observed (always computed): in each studied episode, every pair of consecutive
      key-state visits ``k -> k'`` with only relay states between them, counted (``count``)
      and by episode (``n_episodes``). ``k == k'`` is counted too, both for a direct
      self-transition (the state repeats) and for a return through relay states;
    * structural (``structural=True``): ``k -> k'`` whenever a chain of recorded MMN
      transitions through relay states connects them, on the whole recorded machine (all
      episodes, not only the studied ones) — the paper's definition. Every observed
      transition is structural; structural ones never observed have ``count == 0``.

    :attr:`transitions` are the structural ones when computed, else the observed ones.

    Examples:
        >>> from torchrl_a2.analysis import MooreMachine, minimize, synthetic_machine_data
        >>> synth = synthetic_machine_data(n_states=6, n_actions=4, n_symbols=4, n_episodes=30,
        ...     n_steps=30, hidden_codes_per_state=5, observation_codes_per_symbol=5, seed=0)
        >>> reduced = minimize(MooreMachine.from_rollouts(synth.data))
        >>> kmmn = KeyMooreMachine.from_machine(reduced, threshold=0.85)
        >>> kmmn.n_episodes, kmmn.key_states[0].initial
        (20, True)
        >>> all(k.attention >= 17 or k.initial for k in kmmn.key_states)
        True
        >>> sweep = kmmn.threshold_sweep([0.5, 0.85, 1.0])
        >>> sweep[0.5] >= sweep[0.85] >= sweep[1.0]
        True
    """

    def __init__(self, key_states: Sequence[KeyState] | KeyTables | None = None, /, **given):
        """From a :class:`KeyTables`, or from the key states and the other fields as keywords
        (``KeyMooreMachine(keys, attention=..., ...)``); each field becomes the attribute of the same
        name, ``initial_states`` the attribute ``machine_initial_states``."""
        tables = key_states if isinstance(key_states, KeyTables) else None
        if key_states is not None and tables is None:
            given = {"key_states": key_states, **given}
        adopt_tables(self, tables_of("KeyMooreMachine", KeyTables, tables, given), _RENAMED)

    @property
    def tables(self) -> KeyTables:
        """The KMMN's fields as a :class:`KeyTables` (``KeyMooreMachine(k.tables) == k``)."""
        return KeyTables(**{f.name: getattr(self, _RENAMED.get(f.name, f.name)) for f in fields(KeyTables)})

    # ------------------------------------------------------------------ building
    @classmethod
    def from_machine(cls, machine: MooreMachine | ReducedMooreMachine, episodes: int | Iterable[int] | None = None,
                     *, threshold: float = DEFAULT_THRESHOLD, structural: bool = False) -> "KeyMooreMachine":
        """Finds the key states of ``machine`` on the studied episodes.

        Args:
            machine: a MooreMachine (raw states) or ReducedMooreMachine (state groups).
            episodes: the studied episodes: None for the first 20 (all when fewer), an int
                ``n`` for the first ``n``, or a list of episode ids.
            threshold: a state is key when ``attention >= threshold * n_episodes``; in (0, 1].
            structural: also compute the structural transitions (BFS through relay states).
        """
        threshold = _check_threshold(threshold)
        n_states, action_index, action_codes, mean_action, src, dst, hidden = _machine_view(machine)
        studied = _studied_episodes(episodes, machine.n_episodes)
        sequences = [np.asarray(machine.episode_states(e), dtype=np.int64) for e in studied]
        if any(len(s) == 0 for s in sequences):
            raise ValueError("a studied episode has an empty state sequence")
        attention = np.bincount(np.concatenate([np.unique(s) for s in sequences]), minlength=n_states)
        initial_states = np.unique([s[0] for s in sequences])
        is_key = attention >= threshold * len(studied) - _TOLERANCE
        is_key[initial_states] = True
        is_initial = np.zeros(n_states, dtype=bool)
        is_initial[initial_states] = True
        # Initial key states first, then the others by state id (first-visit order).
        key_ids = np.concatenate([initial_states, np.flatnonzero(is_key & ~is_initial)])
        key_of = np.full(n_states, -1, dtype=np.int64)
        key_of[key_ids] = np.arange(len(key_ids))

        key_states = []
        for k, s in enumerate(key_ids):
            a = int(action_index[s])
            code = None if a < 0 else tuple(int(v) for v in action_codes[a])
            mean = None
            if mean_action is not None and a >= 0 and not np.isnan(mean_action[s]).any():
                mean = tuple(float(v) for v in mean_action[s])
            key_states.append(KeyState(k, int(s), int(attention[s]), bool(is_initial[s]), code, mean, hidden[s]))

        visits, steps = [], []
        for seq in sequences:
            pos = np.flatnonzero(is_key[seq])
            visits.append(key_of[seq[pos]])
            steps.append(pos)
        observed = _observed_transitions(visits, steps)
        structural_list = None
        if structural:
            links = _structural_links(key_ids, is_key, _successor_lists(n_states, src, dst))
            by_pair = {(t.source, t.target): t for t in observed}
            structural_list = []
            for (s, d), relays in sorted(links.items(), key=lambda kv: (key_of[kv[0][0]], key_of[kv[0][1]])):
                ks, kd = int(key_of[s]), int(key_of[d])
                seen = by_pair.get((ks, kd))
                structural_list.append(KeyTransition(ks, kd, seen.count if seen else 0,
                                                     seen.n_episodes if seen else 0, int(relays)))
        return cls(key_states, attention=attention, initial_states=initial_states, episodes=studied,
                   threshold=threshold, episode_key_visits=visits, episode_key_steps=steps,
                   observed_transitions=observed, structural_transitions=structural_list,
                   machine_type=type(machine).__name__)

    # ------------------------------------------------------------------ views
    @property
    def n_key_states(self) -> int:
        return len(self.key_states)

    @property
    def n_episodes(self) -> int:
        """Number of studied episodes."""
        return len(self.episodes)

    @property
    def n_machine_states(self) -> int:
        """Number of states of the underlying machine."""
        return len(self.attention)

    # ------------------------------------------------------------------ MachineGraph (over key states)
    @property
    def n_states(self) -> int:
        """Number of key states (the states of this machine; :attr:`n_machine_states` for the underlying one)."""
        return len(self.key_states)

    n_observations = 0  # key transitions pass through relay states: they carry no observation

    def _distinct_action_codes(self) -> list[tuple]:
        return list(dict.fromkeys(k.action_code for k in self.key_states if k.action_code is not None))

    @property
    def action_codes(self) -> np.ndarray:
        """The distinct action codes of the key states, in order of first appearance."""
        codes = self._distinct_action_codes()
        return np.asarray(codes, dtype=np.int8).reshape(len(codes), len(codes[0]) if codes else 0)

    @property
    def state_actions(self) -> np.ndarray:
        index = {code: i for i, code in enumerate(self._distinct_action_codes())}
        return np.asarray([index.get(k.action_code, -1) for k in self.key_states], dtype=np.int64)

    @property
    def state_counts(self) -> np.ndarray:
        """Attention of each key state: the studied episodes that visit it."""
        return np.asarray([k.attention for k in self.key_states], dtype=np.int64)

    @property
    def state_mean_actions(self) -> np.ndarray:
        width = max((len(k.action) for k in self.key_states if k.action is not None), default=0)
        return np.asarray([k.action if k.action is not None else (np.nan,) * width for k in self.key_states],
                          dtype=np.float64).reshape(len(self.key_states), width)

    @property
    def initial_states(self) -> np.ndarray:
        """Key indices of the initial key states (:attr:`machine_initial_states` for the underlying ids)."""
        return np.asarray([k.index for k in self.key_states if k.initial], dtype=np.int64)

    def edges(self) -> Edges:
        t = self.transitions
        return Edges(np.asarray([x.source for x in t], dtype=np.int64), np.full(len(t), -1, dtype=np.int64),
                     np.asarray([x.target for x in t], dtype=np.int64), np.asarray([x.count for x in t], dtype=np.int64))

    def episode_states(self, episode: int) -> np.ndarray:
        """Key indices visited by the ``episode``-th studied episode, in order (uncollapsed)."""
        return self.episode_key_visits[episode]

    def state_hidden_code(self, state: int) -> np.ndarray:
        code = self.key_states[state].hidden_code
        return np.zeros(0, dtype=np.int8) if code is None else str_to_code(code)

    @property
    def structural(self) -> bool:
        return self.structural_transitions is not None

    @property
    def transitions(self) -> list[KeyTransition]:
        """The structural transitions when computed, else the observed ones."""
        return self.structural_transitions if self.structural else self.observed_transitions

    @property
    def key_of_state(self) -> dict[int, int]:
        """``{underlying state: key index}``."""
        return {k.state: k.index for k in self.key_states}

    @property
    def relay_states(self) -> np.ndarray:
        """Underlying states visited by a studied episode that are not key states."""
        visited = np.flatnonzero(self.attention > 0)
        return visited[~np.isin(visited, [k.state for k in self.key_states])]

    def threshold_sweep(self, thresholds: Iterable[float]) -> dict[float, int]:
        """Number of key states at each threshold, from the attention counts (initial states included).

        Examples:
            >>> kmmn = KeyMooreMachine([], attention=[4, 4, 3, 1], initial_states=[0], episodes=range(4),
            ...     threshold=1.0, episode_key_visits=[], episode_key_steps=[], observed_transitions=[])
            >>> kmmn.threshold_sweep([0.25, 0.75, 1.0])
            {0.25: 4, 0.75: 3, 1.0: 2}
        """
        thresholds = [_check_threshold(t) for t in thresholds]
        if not thresholds:
            return {}
        t = np.asarray(thresholds, dtype=np.float64)
        above = self.attention[None, :] >= t[:, None] * self.n_episodes - _TOLERANCE
        above[:, self.machine_initial_states] = True
        return dict(zip(thresholds, above.sum(1).tolist()))

    def _position(self, episode: int) -> int:
        try:
            return self.episodes.index(int(episode))
        except ValueError:
            raise ValueError(f"episode {episode} is not among the studied episodes "
                             f"({_short(self.episodes)})") from None

    def key_sequence(self, episode: int, collapse: bool = True) -> list[int]:
        """Key indices visited by ``episode`` (an id of the underlying machine), in order.

        With ``collapse`` (default) consecutive duplicates are merged: ``k``, relays, ``k``
        and a repeated ``k`` both read as one ``k``, so the sequence lists key *switchings*.
        """
        return _collapse(self.episode_key_visits[self._position(episode)], collapse)

    def key_sequences(self, collapse: bool = True) -> list[list[int]]:
        """:meth:`key_sequence` of every studied episode, in the order of :attr:`episodes`."""
        return [_collapse(v, collapse) for v in self.episode_key_visits]

    def key_steps(self, episode: int) -> np.ndarray:
        """Positions in the episode's state sequence at which key states are visited (uncollapsed)."""
        return self.episode_key_steps[self._position(episode)]

    # ------------------------------------------------------------------ text
    def key_state_table(self, markdown: bool = True) -> str:
        """The paper's Table 1: key index, initial, attention, action code, decoded action.

        Examples:
            >>> kmmn = KeyMooreMachine([KeyState(0, 3, 20, True, (0, 1), (0.0, 1.996))], attention=[0, 0, 0, 20],
            ...     initial_states=[3], episodes=range(20), threshold=0.85, episode_key_visits=[],
            ...     episode_key_steps=[], observed_transitions=[])
            >>> print(kmmn.key_state_table())
            | key | initial | attention | action code | action |
            | --- | --- | --- | --- | --- |
            | 0 | yes | 20/20 | [0, 1] | [0.00, 2.00] |
        """
        header = ["key", "initial", "attention", "action code", "action"]
        rows = []
        for k in self.key_states:
            code = "-" if k.action_code is None else "[" + ", ".join(str(v) for v in k.action_code) + "]"
            act = "-" if k.action is None else "[" + ", ".join(f"{v:.2f}" for v in k.action) + "]"
            rows.append([str(k.index), "yes" if k.initial else "no", f"{k.attention}/{self.n_episodes}", code, act])
        if markdown:
            lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
            lines += ["| " + " | ".join(r) + " |" for r in rows]
            return "\n".join(lines)
        widths = [max(len(r[i]) for r in [header] + rows) for i in range(len(header))]
        return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in [header] + rows)

    def summary(self) -> str:
        kind = "structural" if self.structural else "observed"
        return (f"KeyMooreMachine: {self.n_key_states} key states of {self.n_machine_states} "
                f"({len(self.relay_states)} relay states visited), {len(self.transitions)} {kind} transitions, "
                f"threshold {self.threshold:g} of {self.n_episodes} episodes")

    def __repr__(self) -> str:
        return (f"KeyMooreMachine(n_key_states={self.n_key_states}, n_episodes={self.n_episodes}, "
                f"threshold={self.threshold}, structural={self.structural})")

    # ------------------------------------------------------------------ AALpy
    def to_aalpy(self, initial: int | None = None):
        """This machine as an ``aalpy.automata.MooreMachine`` (:func:`~torchrl_a2.analysis.exchange.to_aalpy`)."""
        from .exchange import to_aalpy
        return to_aalpy(self, initial)

    @classmethod
    def from_aalpy(cls, automaton) -> "KeyMooreMachine":
        """An AALpy ``MooreMachine`` read back as a KeyMooreMachine (:func:`~torchrl_a2.analysis.exchange.key_from_aalpy`)."""
        from .exchange import key_from_aalpy
        return key_from_aalpy(automaton)

    # ------------------------------------------------------------------ equality / JSON
    def to_dict(self) -> dict:
        def trans(ts):
            return None if ts is None else [asdict(t) for t in ts]

        return {
            "type": "KeyMooreMachine", "version": 1, "machine_type": self.machine_type,
            "threshold": self.threshold, "episodes": list(self.episodes),
            "attention": self.attention.tolist(), "initial_states": self.machine_initial_states.tolist(),
            "key_states": [{**asdict(k), "action_code": None if k.action_code is None else list(k.action_code),
                            "action": None if k.action is None else list(k.action)} for k in self.key_states],
            "episode_key_visits": [v.tolist() for v in self.episode_key_visits],
            "episode_key_steps": [v.tolist() for v in self.episode_key_steps],
            "observed_transitions": trans(self.observed_transitions),
            "structural_transitions": trans(self.structural_transitions),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "KeyMooreMachine":
        """The KMMN :meth:`to_dict` wrote; every field is checked first (:class:`MachineFileError`
        naming the field and what was expected): key states, visits and transitions must index the
        states and key states the file holds."""
        check_type(d, "KeyMooreMachine")
        machine_type = d.get("machine_type", "MooreMachine")
        if machine_type not in ("MooreMachine", "ReducedMooreMachine"):
            raise MachineFileError(f"field 'machine_type': expected 'MooreMachine' or 'ReducedMooreMachine', "
                                   f"got {machine_type!r}"[:200])
        threshold = _read_threshold(d)
        episodes = read_ints(d, "episodes", lo=0)
        if len(unique_int(episodes)) != len(episodes):
            raise MachineFileError("field 'episodes': an episode is listed twice")
        attention = read_ints(d, "attention", lo=0, hi=len(episodes) + 1)
        initial_states = read_ints(d, "initial_states", lo=0, hi=len(attention))
        keys = _read_key_states(d, attention)
        visits, steps = _read_key_visits(d, len(episodes), len(keys))
        structural = d.get("structural_transitions")
        return cls(keys, attention=attention, initial_states=initial_states, episodes=episodes.tolist(),
                   threshold=threshold, episode_key_visits=visits, episode_key_steps=steps,
                   observed_transitions=_read_transitions(d, "observed_transitions", len(keys)),
                   structural_transitions=None if structural is None else _read_transitions(
                       d, "structural_transitions", len(keys)),
                   machine_type=machine_type)

    def to_json(self, path: str | Path | None = None) -> str:
        """JSON text of the KMMN; also written (atomically) to ``path`` when given."""
        return dump_json(self.to_dict(), path)

    @classmethod
    def from_json(cls, text_or_path: str | Path) -> "KeyMooreMachine":
        """Reads :meth:`to_json` output: JSON text or the path of a file holding it (a malformed file
        is refused by name)."""
        return read_machine(cls, text_or_path)

    def __eq__(self, other) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    __hash__ = None


# ---------------------------------------------------------------------- reading JSON
def _read_threshold(d: dict) -> float:
    value = read_field(d, "threshold", "a number in (0, 1]")
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 < value <= 1.0:
        raise MachineFileError(f"field 'threshold': expected a number in (0, 1], got {value!r}"[:200])
    return float(value)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _read_key_state(k, i: int, attention: np.ndarray) -> KeyState:
    """Key state ``i``: its own index, a state of the machine (once), its attention as recorded."""
    key = f"key_states[{i}]"
    if not isinstance(k, dict) or set(k) - {f.name for f in fields(KeyState)}:
        raise MachineFileError(f"field {key!r}: expected an object with the fields of a KeyState")
    state = read_field(k, "state", "a state")
    if not is_int(state) or not 0 <= state < len(attention):
        raise MachineFileError(f"field {key + '.state'!r}: expected a state in [0, {len(attention)}), got {state!r}"[:200])
    if type(read_field(k, "index", "its position")) is not int or k["index"] != i:
        raise MachineFileError(f"field {key + '.index'!r}: expected {i}, got {k['index']!r}"[:200])
    # the type first: a list compared with a numpy int is an array, whose truth is ambiguous (fuzz-found)
    if type(read_field(k, "attention", "an integer")) is not int or k["attention"] != attention[state]:
        raise MachineFileError(f"field {key + '.attention'!r}: expected {int(attention[state])} (attention[{state}]), "
                               f"got {k['attention']!r}"[:200])
    initial = read_field(k, "initial", "true or false")
    code, action, hidden = k.get("action_code"), k.get("action"), k.get("hidden_code")
    if (not isinstance(initial, bool) or not (code is None or (isinstance(code, list) and all(
            is_int(v) and -1 <= v <= 1 for v in code))) or not (action is None or (isinstance(action, list) and all(
            _is_number(v) for v in action))) or not (hidden is None or (isinstance(hidden, str) and set(hidden) <= set("-0+")))):
        raise MachineFileError(f"field {key!r}: expected initial true/false, action_code null or trits, action null "
                               f"or finite numbers, hidden_code null or a '-0+' string")
    return KeyState(i, state, int(attention[state]), initial, None if code is None else tuple(code),
                    None if action is None else tuple(float(v) for v in action), hidden)


def _read_key_states(d: dict, attention: np.ndarray) -> list[KeyState]:
    items = read_field(d, "key_states", "a list of key states")
    if not isinstance(items, list):
        raise MachineFileError(f"field 'key_states': expected a list, got {type(items).__name__}")
    keys = [_read_key_state(k, i, attention) for i, k in enumerate(items)]
    if len({k.state for k in keys}) != len(keys):
        raise MachineFileError("field 'key_states': a state is listed twice")
    for attr in ("action_code", "action"):
        if len({len(getattr(k, attr)) for k in keys if getattr(k, attr) is not None}) > 1:
            raise MachineFileError(f"field 'key_states': every {attr} must have the same width")
    return keys


def _read_key_visits(d: dict, n_episodes: int, n_keys: int) -> tuple[list, list]:
    """Per studied episode, the key indices visited and the positions of those visits."""
    out = []
    for name, hi in (("episode_key_visits", n_keys), ("episode_key_steps", None)):
        items = read_field(d, name, "one list per studied episode")
        if not isinstance(items, list) or len(items) != n_episodes:
            raise MachineFileError(f"field {name!r}: expected {n_episodes} lists (one per studied episode)")
        out.append([as_ints(v, f"{name}[{e}]", lo=0, hi=hi) for e, v in enumerate(items)])
    if any(len(v) != len(s) for v, s in zip(*out)):
        raise MachineFileError("fields 'episode_key_visits', 'episode_key_steps': expected one step per visit")
    return out[0], out[1]


def _read_transitions(d: dict, name: str, n_keys: int) -> list[KeyTransition]:
    """Key transitions: objects of a KeyTransition's integer fields, between key indices."""
    items = read_field(d, name, "a list of transitions")
    names = [f.name for f in fields(KeyTransition)]
    if not isinstance(items, list):
        raise MachineFileError(f"field {name!r}: expected a list, got {type(items).__name__}")
    out = []
    for i, t in enumerate(items):
        if not isinstance(t, dict) or sorted(t) != sorted(names) or not all(is_int(t[n]) and t[n] >= 0 for n in names):
            raise MachineFileError(f"field '{name}[{i}]': expected an object of non-negative integers {names}")
        if t["source"] >= n_keys or t["target"] >= n_keys:
            raise MachineFileError(f"field '{name}[{i}]': source and target must be key indices < {n_keys}")
        out.append(KeyTransition(**t))
    return out


def _observed_transitions(visits: list[np.ndarray], steps: list[np.ndarray]) -> list[KeyTransition]:
    """Counts consecutive key visits ``k -> k'`` per episode (relays between them skipped)."""
    rows = []
    for e, (v, p) in enumerate(zip(visits, steps)):
        if len(v) > 1:
            rows.append(np.stack([v[:-1], v[1:], p[1:] - p[:-1] - 1, np.full(len(v) - 1, e)], 1))
    if not rows:
        return []
    rows = np.concatenate(rows)
    pairs, inverse, counts = np.unique(rows[:, :2], axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    min_relays = np.full(len(pairs), np.iinfo(np.int64).max)
    np.minimum.at(min_relays, inverse, rows[:, 2])
    n_episodes = np.bincount(np.unique(np.stack([inverse, rows[:, 3]], 1), axis=0)[:, 0], minlength=len(pairs))
    return [KeyTransition(int(s), int(d), int(c), int(n), int(r))
            for (s, d), c, n, r in zip(pairs, counts, n_episodes, min_relays)]


def _collapse(visits, collapse: bool) -> list[int]:
    v = np.asarray(visits, dtype=np.int64)
    if collapse and len(v):
        v = v[np.concatenate([[True], v[1:] != v[:-1]])]
    return v.tolist()


def _short(items: list, n: int = 10) -> str:
    return ", ".join(map(str, items[:n])) + (", ..." if len(items) > n else "")
