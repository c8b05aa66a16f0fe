"""Cyclic switchings: does an episode's key-state sequence settle into a repeating pattern? (A² step 9)

Conventions:

* A *cycle* is a tuple of key indices read cyclically; its canonical form is its
  lexicographically smallest rotation (so it starts with its smallest element), which makes
  ``(2, 0, 1)``, ``(0, 1, 2)`` and ``(1, 2, 0)`` the same pattern.
* The functions here take a sequence as given. :func:`analyse_cycles` feeds them the
  *collapsed* key sequences of a :class:`~torchrl_a2.analysis.keymachine.KeyMooreMachine`
  (consecutive duplicates merged: a key state held for several steps, or left for relay
  states and re-entered, is one visit). So in the report a converged cycle is a true
  switching pattern of length >= 2: an episode that ends parked in one key state is not
  counted as cyclic. On an uncollapsed sequence a constant tail is the cycle ``(k,)``.

Three definitions of a cyclic episode are measured (all in a run's report):

* *strict* (:func:`converged_cycle`): the key sequence ends on at least two full repetitions of one
  cycle, in the same order each lap.
* *paper* (:func:`recurrent_tail`): the key sequence ends on a closed walk that keeps going around
  the cycles of its transition graph: from the first visit of the final key state on, the walk
  returns to it at least twice, through at least two key states, whatever the order of each lap.
  This is what the paper's per-episode transition graphs show.
* *per axis* (:func:`axis_switchings`): each axis's control switches between its two saturations,
  high and low, at least three times (one and a half periods); what the synchronisation figure
  shows by eye.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

__all__ = ["canonical_cycle", "converged_cycle", "periodic_tail", "recurrent_tail", "simple_cycles_in", "axis_switchings",
           "CycleReport", "AxisSwitchingReport", "analyse_cycles"]


def canonical_cycle(cycle: Sequence[int]) -> tuple[int, ...]:
    """The lexicographically smallest rotation of ``cycle`` (it starts with the smallest element).

    Examples:
        >>> canonical_cycle([2, 0, 1])
        (0, 1, 2)
        >>> canonical_cycle([1, 0, 2, 0])
        (0, 1, 0, 2)
    """
    items = tuple(int(v) for v in cycle)
    if not items:
        return items
    return min(items[i:] + items[:i] for i in range(len(items)))


def periodic_tail(sequence: Sequence[int], min_repeats: int = 2) -> tuple[int, int] | None:
    """``(period, start)`` of the shortest period the sequence ends on, or None.

    ``sequence[start:]`` is the longest suffix with that period and holds at least
    ``min_repeats`` full periods; ``sequence[:start]`` is the transient prefix.
    """
    if min_repeats < 1:
        raise ValueError(f"min_repeats must be >= 1, got {min_repeats}")
    seq = np.asarray(sequence, dtype=np.int64).reshape(-1)
    n = len(seq)
    for period in range(1, n // min_repeats + 1):
        same = seq[period:] == seq[:-period]
        # Trailing run of positions i (counted from the end) with seq[i] == seq[i - period].
        mismatch = np.flatnonzero(~same)
        run = len(same) if not len(mismatch) else len(same) - 1 - int(mismatch[-1])
        length = run + period
        if length // period >= min_repeats:
            return period, int(n - length)
    return None


def converged_cycle(sequence: Sequence[int], min_repeats: int = 2) -> tuple[int, ...] | None:
    """The cycle the sequence converges to, canonical, or None.

    The shortest ``c`` such that the sequence ends with at least ``min_repeats`` full
    repetitions of (a rotation of) ``c``, after any transient prefix.

    Examples:
        >>> converged_cycle([0, 3, 1, 2, 1, 2, 1, 2])  # transient 0, 3
        (1, 2)
        >>> converged_cycle([0, 5, 3, 4, 5, 3, 4, 5])  # ends mid-cycle: rotation (5, 3, 4) -> (3, 4, 5)
        (3, 4, 5)
        >>> converged_cycle([0, 1, 2, 3]) is None
        True
        >>> converged_cycle([1, 2, 1, 2], min_repeats=3) is None
        True
    """
    tail = periodic_tail(sequence, min_repeats)
    if tail is None:
        return None
    period, _ = tail
    return canonical_cycle(list(sequence)[len(sequence) - period:])


def recurrent_tail(sequence: Sequence[int], min_returns: int = 2) -> tuple[int, ...] | None:
    """The closed walk a sequence ends on, if it keeps going around it (the paper's cyclic episode).

    From the first occurrence of the sequence's final state, the rest of the sequence is a closed
    walk; it counts when it returns to that state at least ``min_returns`` times and visits at least
    two states. Returns the walk's distinct states, sorted, or None. Unlike
    :func:`converged_cycle`, the laps may take different orders through the walk's graph.

    Examples:
        >>> recurrent_tail([0, 3, 1, 2, 1, 4, 1])  # laps 1-2-1 and 1-4-1
        (1, 2, 4)
        >>> recurrent_tail([0, 1, 2, 1]) is None  # one return only
        True
        >>> converged_cycle([0, 3, 1, 2, 1, 4, 1]) is None  # the strict definition asks the same lap twice
        True
    """
    if min_returns < 1:
        raise ValueError(f"min_returns must be >= 1, got {min_returns}")
    seq = [int(v) for v in sequence]
    if not seq:
        return None
    start = seq.index(seq[-1])
    walk = seq[start:]
    if walk.count(seq[-1]) < min_returns + 1 or len(set(walk)) < 2:
        return None
    return tuple(sorted(set(walk)))


def axis_switchings(actions, bound: float = 2.0, level: float = 0.9) -> np.ndarray:
    """Switches between the two saturations per episode and axis: ``[E, A]`` ints.

    ``actions [E, T, A]``: a step is *high* where ``a >= level * bound``, *low* where
    ``a <= -level * bound``, else *linear* (ignored); a switch is a high followed by a low, or a low
    by a high, with any linear steps between them.

    Examples:
        >>> a = np.array([[[2.0], [1.0], [-2.0], [-2.0], [0.0], [2.0]]])
        >>> axis_switchings(a).tolist()
        [[2]]
    """
    a = np.asarray(actions, dtype=np.float64)
    if a.ndim != 3:
        raise ValueError(f"actions must be [episodes, steps, axes], got shape {list(a.shape)}")
    label = np.where(a >= level * bound, 1, np.where(a <= -level * bound, -1, 0))
    out = np.zeros(a.shape[::2], dtype=np.int64)
    for e in range(a.shape[0]):
        for k in range(a.shape[2]):
            sat = label[e, :, k][label[e, :, k] != 0]
            out[e, k] = int(np.count_nonzero(sat[1:] != sat[:-1]))
    return out


@dataclass
class AxisSwitchingReport:
    """Per-axis switching between saturations of the studied episodes (the per-axis cyclic episodes).

    Attributes:
        switches: ``[E, A]`` switches between saturations per episode and axis.
        min_switches: switches an axis needs to count as cycling (3: one and a half periods).
        saturated_fraction: ``[A]`` fraction of steps at a saturation per axis.

    Examples:
        >>> rep = AxisSwitchingReport.from_actions(np.array([[[2.0], [-2.0], [2.0], [-2.0]], [[2.0]] * 4]))
        >>> rep.cyclic_axes.tolist(), rep.n_cyclic
        ([[True], [False]], 1)
    """

    switches: np.ndarray
    min_switches: int = 3
    saturated_fraction: np.ndarray | None = None

    @classmethod
    def from_actions(cls, actions, bound: float = 2.0, level: float = 0.9, min_switches: int = 3):
        a = np.asarray(actions, dtype=np.float64)
        sat = (np.abs(a) >= level * bound).reshape(-1, a.shape[-1]).mean(0)
        return cls(axis_switchings(a, bound, level), int(min_switches), sat)

    @property
    def cyclic_axes(self) -> np.ndarray:
        return self.switches >= self.min_switches

    @property
    def n_cyclic(self) -> int:
        """Episodes in which every axis cycles between its saturations."""
        return int(self.cyclic_axes.all(1).sum())

    def to_dict(self) -> dict:
        return {"min_switches": self.min_switches, "n_cyclic": self.n_cyclic, "episodes": int(self.switches.shape[0]),
                "cyclic_per_axis": self.cyclic_axes.sum(0).tolist(),
                "mean_switches_per_axis": self.switches.mean(0).round(3).tolist(),
                "saturated_fraction_per_axis": None if self.saturated_fraction is None
                else np.round(self.saturated_fraction, 4).tolist(),
                "switches": self.switches.tolist()}


def simple_cycles_in(sequence: Sequence[int], min_count: int = 2) -> dict[tuple[int, ...], int]:
    """Recurring simple cycles of a sequence, canonical, with how often each occurs.

    A simple cycle is a return to a state with no state repeated in between: each position
    ``i`` whose previous occurrence ``j`` of the same state encloses distinct states gives
    the cycle ``sequence[j:i]``. Only cycles seen at least ``min_count`` times are kept;
    most frequent first (ties: by cycle).

    Examples:
        >>> simple_cycles_in([0, 1, 2, 1, 2, 1, 3, 1, 3])
        {(1, 2): 3, (1, 3): 2}
        >>> simple_cycles_in([0, 1, 2, 0], min_count=1)
        {(0, 1, 2): 1}
    """
    counts: Counter = Counter()
    last: dict[int, int] = {}
    seq = [int(v) for v in sequence]
    for i, s in enumerate(seq):
        j = last.get(s)
        if j is not None:
            window = seq[j:i]
            if len(set(window)) == len(window):
                counts[canonical_cycle(window)] += 1
        last[s] = i
    kept = [(c, n) for c, n in counts.items() if n >= min_count]
    return dict(sorted(kept, key=lambda cn: (-cn[1], len(cn[0]), cn[0])))


@dataclass
class CycleReport:
    """Cyclic switchings of the studied episodes of a KMMN.

    Attributes:
        episodes: the studied episode ids.
        sequences: the collapsed key sequences the cycles were read from.
        converged: per episode, its converged cycle (canonical) or None.
        transient: per episode, the length of the prefix before the cycle (None if none).
        patterns: ``{cycle: number of episodes}`` of the distinct converged cycles, most common first.
        simple_cycles: ``{cycle: (occurrences, episodes)}`` of the simple cycles occurring at
            least twice over all studied episodes.
        recurrent: per episode, the states of the closed walk it ends on (:func:`recurrent_tail`,
            the paper's definition) or None.
        min_repeats: repetitions asked of a converged cycle.

    Examples:
        >>> report = CycleReport.from_sequences([[0, 1, 2, 1, 2], [0, 2, 1, 2, 1], [0, 1, 3]], episodes=[0, 1, 2])
        >>> report.converged, round(report.cyclic_fraction, 3), report.patterns
        ([(1, 2), (1, 2), None], 0.667, {(1, 2): 2})
    """

    episodes: list
    sequences: list
    converged: list
    transient: list
    patterns: dict
    simple_cycles: dict
    min_repeats: int = 2
    extras: dict = field(default_factory=dict)
    recurrent: list = field(default_factory=list)

    @classmethod
    def from_sequences(cls, sequences: Sequence[Sequence[int]], episodes: Sequence[int] | None = None,
                       min_repeats: int = 2) -> "CycleReport":
        sequences = [[int(v) for v in s] for s in sequences]
        episodes = list(range(len(sequences))) if episodes is None else [int(e) for e in episodes]
        if len(episodes) != len(sequences):
            raise ValueError(f"{len(episodes)} episode ids for {len(sequences)} sequences")
        converged, transient = [], []
        for seq in sequences:
            tail = periodic_tail(seq, min_repeats)
            converged.append(None if tail is None else canonical_cycle(seq[len(seq) - tail[0]:]))
            transient.append(None if tail is None else tail[1])
        patterns = Counter(c for c in converged if c is not None)
        patterns = dict(sorted(patterns.items(), key=lambda cn: (-cn[1], len(cn[0]), cn[0])))
        occurrences: Counter = Counter()
        in_episodes: Counter = Counter()
        for seq in sequences:
            found = simple_cycles_in(seq, min_count=1)
            occurrences.update(found)
            in_episodes.update(found.keys())
        simple = {c: (n, in_episodes[c]) for c, n in occurrences.items() if n >= 2}
        simple = dict(sorted(simple.items(), key=lambda cn: (-cn[1][0], len(cn[0]), cn[0])))
        recurrent = [recurrent_tail(seq) for seq in sequences]
        return cls(episodes, sequences, converged, transient, patterns, simple, min_repeats, recurrent=recurrent)

    @property
    def n_episodes(self) -> int:
        return len(self.episodes)

    @property
    def n_cyclic(self) -> int:
        return sum(c is not None for c in self.converged)

    @property
    def n_recurrent(self) -> int:
        """Episodes cyclic by the paper's definition (:func:`recurrent_tail`)."""
        return sum(c is not None for c in self.recurrent)

    @property
    def cyclic_fraction(self) -> float:
        """Episodes whose key sequence converged to a cycle, over the studied episodes."""
        return self.n_cyclic / self.n_episodes if self.n_episodes else 0.0

    def cycle_of(self, episode: int) -> tuple[int, ...] | None:
        """Converged cycle of an episode id."""
        try:
            return self.converged[self.episodes.index(int(episode))]
        except ValueError:
            raise ValueError(f"episode {episode} is not among the studied episodes") from None

    def summary(self) -> str:
        shown = ", ".join(f"{list(c)} x{n}" for c, n in self.patterns.items()) or "none"
        return (f"{self.n_cyclic} of {self.n_episodes} episodes ({self.cyclic_fraction:.0%}) converged to a cycle; "
                f"{len(self.patterns)} distinct patterns: {shown}")

    def to_dict(self) -> dict:
        """JSON-friendly form (cycles as lists)."""
        return {
            "episodes": list(self.episodes),
            "min_repeats": self.min_repeats,
            "n_cyclic": self.n_cyclic,
            "cyclic_fraction": self.cyclic_fraction,
            "converged": [None if c is None else list(c) for c in self.converged],
            "transient": list(self.transient),
            "patterns": [{"cycle": list(c), "episodes": n} for c, n in self.patterns.items()],
            "simple_cycles": [{"cycle": list(c), "count": n, "episodes": m}
                              for c, (n, m) in self.simple_cycles.items()],
            "sequences": [list(s) for s in self.sequences],
            "n_recurrent": self.n_recurrent,
            "recurrent": [None if c is None else list(c) for c in self.recurrent],
        }


def analyse_cycles(key_machine, min_repeats: int = 2) -> CycleReport:
    """Converged cycles and recurring simple cycles of a KMMN's studied episodes.

    Reads the machine's state paths (:meth:`~torchrl_a2.analysis.machine.MachineGraph.state_sequences`;
    for a KMMN its key-state visits), consecutive repeats collapsed, see the module notes.

    Examples:
        >>> from torchrl_a2.analysis.keymachine import KeyMooreMachine
        >>> kmmn = KeyMooreMachine([], attention=[2, 2, 2], initial_states=[0], episodes=[0, 1], threshold=1.0,
        ...     episode_key_visits=[[0, 1, 2, 1, 2], [0, 1, 1, 2]], episode_key_steps=[[0, 1, 2, 3, 4], [0, 2, 3, 4]],
        ...     observed_transitions=[])
        >>> analyse_cycles(kmmn).converged
        [(1, 2), None]
    """
    sequences = [_switchings(path) for path in key_machine.state_sequences()]
    return CycleReport.from_sequences(sequences, key_machine.episodes, min_repeats)


def _switchings(path) -> list[int]:
    """A state path with consecutive repeats merged: the switchings between states."""
    v = np.asarray(path, dtype=np.int64)
    return (v[np.concatenate([[True], v[1:] != v[:-1]])] if len(v) else v).tolist()
