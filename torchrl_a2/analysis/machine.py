"""The read-only interface every state machine of the analysis offers.

:class:`~torchrl_a2.analysis.moore.MooreMachine` (raw codes) and
:class:`~torchrl_a2.analysis.reduced.ReducedMooreMachine` (state and observation groups) both
are a :class:`MachineGraph`: states with their actions and visit counts, edges labelled by
observations, initial states and per-episode state paths. The key machine, the diagrams, the
cycles and the export read machines through it, so they take either kind unchanged.

Examples:
    >>> from torchrl_a2.analysis import MooreMachine, minimize, synthetic_machine_data
    >>> data = synthetic_machine_data(n_states=6, n_actions=4, n_episodes=20, n_steps=20, seed=0).data
    >>> raw = MooreMachine.from_rollouts(data)
    >>> reduced = minimize(raw)
    >>> [m.edges().source.shape == m.edges().count.shape for m in (raw, reduced)]
    [True, True]
    >>> len(reduced.state_sequences()) == raw.n_episodes
    True
"""
from __future__ import annotations

from dataclasses import fields
from typing import NamedTuple

import numpy as np

from ._codes import codes_to_strs

__all__ = ["MachineGraph", "Edges"]


def tables_of(owner: str, table_type: type, tables, given: dict):
    """The tables a machine's constructor was given: ``tables`` (a ``table_type``) or, in the
    keyword form, a ``table_type`` built from the keywords ``given``. A missing or unknown keyword
    is the :class:`TypeError` a signature would raise, naming ``owner``'s constructor."""
    if tables is not None:
        if not isinstance(tables, table_type):
            raise TypeError(f"{owner}() takes a {table_type.__name__}, got {type(tables).__name__}")
        if given:
            raise TypeError(f"{owner}() takes a {table_type.__name__} or keywords, not both: got {sorted(given)}")
        return tables
    try:
        return table_type(**given)
    except TypeError as err:
        raise TypeError(str(err).replace(f"{table_type.__qualname__}.__init__()",
                                         f"{owner}.__init__()")) from None


def adopt_tables(machine, tables, renamed: dict | None = None) -> None:
    """Sets each field of ``tables`` as the attribute of ``machine`` of the same name (or of its
    name in ``renamed``), so machines keep their plain, public attributes."""
    for f in fields(tables):
        setattr(machine, (renamed or {}).get(f.name, f.name), getattr(tables, f.name))


def int8_array(value) -> np.ndarray:
    return np.asarray(value, dtype=np.int8)


def int64_array(value) -> np.ndarray:
    return np.asarray(value, dtype=np.int64)


def optional_int64_array(value) -> np.ndarray | None:
    return None if value is None else np.asarray(value, dtype=np.int64)


def optional_float64_array(value) -> np.ndarray | None:
    return None if value is None else np.asarray(value, dtype=np.float64)


def convert_fields(tables, convert: dict) -> None:
    """Sets each field ``name`` of the frozen dataclass ``tables`` to ``convert[name](value)``."""
    for name, to in convert.items():
        object.__setattr__(tables, name, to(getattr(tables, name)))


class Edges(NamedTuple):
    """The recorded transitions ``source --observation--> target`` and how often each was seen."""

    source: np.ndarray
    observation: np.ndarray
    target: np.ndarray
    count: np.ndarray


class MachineGraph:
    """States, their actions, edges, initial states and per-episode paths (all read-only).

    Subclasses provide ``n_states``, ``n_observations``, ``action_codes``, :attr:`state_actions`,
    :attr:`state_counts`, :attr:`state_mean_actions`, :attr:`initial_states`, :meth:`edges`,
    :meth:`episode_states` and :meth:`state_hidden_code`.
    """

    n_states: int
    n_observations: int
    n_episodes: int
    action_codes: np.ndarray

    @property
    def state_actions(self) -> np.ndarray:
        """Action index of each state (a row of ``action_codes``), -1 where none was recorded."""
        raise NotImplementedError

    @property
    def state_counts(self) -> np.ndarray:
        """How often each state was visited in the recorded data."""
        raise NotImplementedError

    @property
    def state_mean_actions(self) -> np.ndarray | None:
        """Mean decoded action of each state (NaN where none was recorded), or None."""
        raise NotImplementedError

    @property
    def initial_states(self) -> np.ndarray:
        """The states the episodes start in (sorted, unique)."""
        raise NotImplementedError

    def edges(self) -> Edges:
        raise NotImplementedError

    def episode_states(self, episode: int) -> np.ndarray:
        raise NotImplementedError

    def state_hidden_code(self, state: int) -> np.ndarray:
        """A raw hidden code of ``state`` (a group's most visited one)."""
        raise NotImplementedError

    def state_sequences(self, n_episodes: int | None = None) -> list[np.ndarray]:
        """The state path of each recorded episode (the first ``n_episodes``)."""
        n = self.n_episodes if n_episodes is None else min(n_episodes, self.n_episodes)
        return [self.episode_states(e) for e in range(n)]

    def hidden_code_strings(self) -> list[str | None]:
        """:meth:`state_hidden_code` of every state as a string (None without codes)."""
        if not self.n_states:
            return []
        return codes_to_strs(np.stack([self.state_hidden_code(s) for s in range(self.n_states)]))
