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
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

__all__ = ["canonical_cycle", "converged_cycle", "periodic_tail", "simple_cycles_in", "CycleReport", "analyse_cycles"]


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
        return cls(episodes, sequences, converged, transient, patterns, simple, min_repeats)

    @property
    def n_episodes(self) -> int:
        return len(self.episodes)

    @property
    def n_cyclic(self) -> int:
        return sum(c is not None for c in self.converged)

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
