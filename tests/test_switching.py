"""Cyclic switchings: converged cycles, canonical rotation, simple cycles, the cycle report."""
import json

import pytest
import torch

from torchrl_a2.analysis.keymachine import KeyMooreMachine
from torchrl_a2.analysis.switching import (
    CycleReport,
    analyse_cycles,
    canonical_cycle,
    converged_cycle,
    periodic_tail,
    simple_cycles_in,
)

torch.set_num_threads(1)


def key_machine(visits):
    """A KMMN given only its per-episode (uncollapsed) key visits."""
    n_keys = max(max(v) for v in visits) + 1
    return KeyMooreMachine([], attention=[len(visits)] * n_keys, initial_states=[0], episodes=range(len(visits)),
                           threshold=1.0, episode_key_visits=visits,
                           episode_key_steps=[list(range(len(v))) for v in visits], observed_transitions=[])


def test_canonical_cycle():
    assert canonical_cycle([3, 1, 2]) == (1, 2, 3)
    assert canonical_cycle((2, 3, 1)) == (1, 2, 3)
    # Ties on the smallest element: the lexicographically smallest rotation wins.
    assert canonical_cycle([0, 2, 0, 1]) == (0, 1, 0, 2)
    assert canonical_cycle([5]) == (5,)
    assert canonical_cycle([]) == ()


def test_converged_cycle_after_transient():
    assert converged_cycle([0, 4, 4, 1, 2, 3, 1, 2, 3]) == (1, 2, 3)
    assert periodic_tail([0, 4, 4, 1, 2, 3, 1, 2, 3]) == (3, 3)
    # Ends mid-cycle: the tail 3 1 2 | 3 1 2 | 3 is still two full periods.
    assert converged_cycle([0, 3, 1, 2, 3, 1, 2, 3]) == (1, 2, 3)
    # Canonical rotation of a cycle entered at its largest element.
    assert converged_cycle([0, 5, 2, 4, 5, 2, 4]) == (2, 4, 5)


def test_converged_cycle_shortest_period():
    assert converged_cycle([0, 1, 2, 1, 2, 1, 2, 1, 2]) == (1, 2)  # not (1, 2, 1, 2)
    # A constant tail is the cycle (k,) on an uncollapsed sequence.
    assert converged_cycle([0, 1, 3, 3]) == (3,)


def test_no_convergence():
    assert converged_cycle([0, 1, 2, 3, 4]) is None
    assert converged_cycle([0, 1, 2, 1, 3]) is None  # the last switching breaks the pattern
    assert converged_cycle([]) is None
    assert converged_cycle([7]) is None
    assert converged_cycle([0, 1, 2, 1, 2], min_repeats=3) is None
    assert converged_cycle([1, 2, 1, 2, 1, 2], min_repeats=3) == (1, 2)
    with pytest.raises(ValueError, match="min_repeats must be >= 1"):
        converged_cycle([1, 2], min_repeats=0)


def test_simple_cycles():
    seq = [0, 1, 2, 3, 1, 2, 3, 1, 4, 1, 4, 0]
    assert simple_cycles_in(seq) == {(1, 2, 3): 4, (1, 4): 2}
    # 0 ... 0 encloses repeated states: not simple.
    assert (0, 1, 2, 3, 4) not in simple_cycles_in(seq, min_count=1)
    assert simple_cycles_in([0, 1, 2, 0], min_count=1) == {(0, 1, 2): 1}
    assert simple_cycles_in([0, 1, 2, 0]) == {}
    assert simple_cycles_in([0, 1, 2]) == {}


def test_cycle_report_counts_patterns():
    visits = [
        [0, 1, 2, 1, 2, 1, 2],        # (1, 2)
        [0, 3, 2, 1, 2, 1],           # (1, 2), entered the other way
        [0, 1, 1, 3, 4, 1, 3, 4, 1],  # (1, 3, 4); the repeated 1 collapses
        [0, 1, 2, 3, 4],              # no convergence
        [0, 2, 2, 2, 2],              # parked in one key state: collapses to [0, 2], not cyclic
    ]
    report = analyse_cycles(key_machine(visits))
    assert report.converged == [(1, 2), (1, 2), (1, 3, 4), None, None]
    assert report.transient == [1, 2, 1, None, None]
    assert report.n_cyclic == 3 and report.cyclic_fraction == pytest.approx(3 / 5)
    assert report.patterns == {(1, 2): 2, (1, 3, 4): 1}
    assert list(report.patterns) == [(1, 2), (1, 3, 4)]  # most common first
    assert report.simple_cycles[(1, 2)] == (6, 2)  # occurrences, episodes
    assert report.simple_cycles[(1, 3, 4)] == (4, 1)
    assert report.cycle_of(2) == (1, 3, 4)
    with pytest.raises(ValueError, match="not among the studied"):
        report.cycle_of(9)
    d = report.to_dict()
    assert json.loads(json.dumps(d)) == d
    assert d["patterns"] == [{"cycle": [1, 2], "episodes": 2}, {"cycle": [1, 3, 4], "episodes": 1}]
    assert d["cyclic_fraction"] == pytest.approx(0.6) and d["converged"][3] is None
    assert "3 of 5 episodes (60%)" in report.summary()


def test_cycle_report_min_repeats_and_ids():
    report = CycleReport.from_sequences([[0, 1, 2, 1, 2], [0, 1, 2, 1, 2, 1, 2]], episodes=[4, 9], min_repeats=3)
    assert report.converged == [None, (1, 2)] and report.episodes == [4, 9]
    assert report.cyclic_fraction == 0.5
    with pytest.raises(ValueError, match="2 episode ids for 1 sequences"):
        CycleReport.from_sequences([[0, 1]], episodes=[0, 1])
