"""The reduced (minimized) Moore machine: groups of raw states and observations."""
from __future__ import annotations

from dataclasses import dataclass, field, fields as dataclass_fields
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase

from ._codes import CodeIndex, codes_to_strs, strs_to_codes, unique_int
from ._data import read_rollouts
from .machine import (Edges, MachineGraph, adopt_tables, convert_fields, int8_array, int64_array,
                      optional_float64_array, optional_int64_array, tables_of)
from ._json import (MAX_DENSE_CELLS, MachineFileError, as_ints, check_type, dump_json, read_bool, read_field,
                    read_int, read_ints, read_codes, read_machine, read_mean_action, read_offsets)
from .moore import MooreMachine, recorded_transitions

__all__ = ["ReducedMooreMachine", "ReducedTables", "VerificationReport"]


@dataclass
class VerificationReport:
    """Outcome of :meth:`ReducedMooreMachine.verify`: truthy when everything is reproduced."""

    n_transitions: int
    n_actions: int
    transition_mismatches: int
    action_mismatches: int
    unknown_codes: int
    examples: list = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.transition_mismatches == 0 and self.action_mismatches == 0 and self.unknown_codes == 0

    def __bool__(self) -> bool:
        return self.ok

    def __str__(self) -> str:
        if self.ok:
            return (f"verified: all {self.n_transitions} recorded transitions and "
                    f"{self.n_actions} recorded actions are reproduced")
        return (f"NOT verified: {self.transition_mismatches} transition and {self.action_mismatches} "
                f"action mismatches, {self.unknown_codes} unknown codes "
                f"(of {self.n_transitions} transitions, {self.n_actions} actions); e.g. "
                + "; ".join(self.examples[:3]))


def _map_codes(index: CodeIndex, codes, name: str):
    """Maps codes ``[*B, D]`` (tensor or array) to row indices ``[*B]`` of ``index``."""
    is_tensor = isinstance(codes, torch.Tensor)
    arr = codes.detach().cpu().numpy() if is_tensor else np.asarray(codes)
    if arr.ndim == 0 or arr.shape[-1] != index.width:
        raise ValueError(f"{name} codes must have width {index.width}, got shape {list(arr.shape)}")
    rows = np.rint(arr.reshape(-1, index.width)).astype(np.int8)
    out = index.lookup(rows).reshape(arr.shape[:-1])
    return torch.from_numpy(out) if is_tensor else out


@dataclass(frozen=True, kw_only=True, eq=False)
class ReducedTables:
    """The arrays of a :class:`ReducedMooreMachine` (converted to their dtypes when built), its
    proven bounds, its ``stats`` and the raw machine it came from (``source``, or None).

    ``recorded_offsets`` / ``recorded_observations``: the raw observation codes recorded from each
    group (CSR: group g's are ``recorded_observations[recorded_offsets[g]:recorded_offsets[g + 1]]``,
    sorted), for a machine policy that follows recorded transitions; None for machines saved without
    them.
    """

    hidden_codes: np.ndarray
    state_group: np.ndarray
    observation_codes: np.ndarray
    observation_group: np.ndarray
    action_codes: np.ndarray
    group_action: np.ndarray
    transition: np.ndarray
    transition_count: np.ndarray
    group_count: np.ndarray
    episode_group_index: np.ndarray
    episode_offsets: np.ndarray
    has_initial: bool
    lower_bound: int
    observation_lower_bound: int
    group_mean_action: np.ndarray | None = None
    stats: dict | None = None
    source: MooreMachine | None = None
    recorded_offsets: np.ndarray | None = None
    recorded_observations: np.ndarray | None = None

    def __post_init__(self):
        codes = ("hidden_codes", "observation_codes", "action_codes")
        convert_fields(self, {name: int8_array if name in codes else int64_array
                              for name in ReducedMooreMachine._ARRAYS})
        convert_fields(self, {"has_initial": bool, "lower_bound": int, "observation_lower_bound": int,
                              "group_mean_action": optional_float64_array, "stats": lambda v: dict(v or {}),
                              "recorded_offsets": optional_int64_array, "recorded_observations": optional_int64_array})
        n_states = self.transition.shape[0]
        if self.recorded_offsets is not None and (len(self.recorded_offsets) != n_states + 1
                                                  or self.recorded_offsets[-1] != len(self.recorded_observations)):
            raise ValueError(f"recorded_offsets must have {n_states + 1} entries ending at "
                             f"{len(self.recorded_observations)}, got {len(self.recorded_offsets)}")


class ReducedMooreMachine(MachineGraph):
    """A minimized Moore machine: state groups, observation groups and their transitions.

    Every recorded raw hidden code belongs to one state group (:meth:`state_group_of`),
    every recorded raw observation code to one observation group
    (:meth:`observation_group_of`). Group ``g`` emits ``action_codes[group_action[g]]`` and,
    on observation group ``x``, moves to ``transition[g, x]`` (-1: never recorded, a
    don't-care). :meth:`verify` checks, on any recorded data, that every transition and
    action is reproduced. ``lower_bound`` is a proven lower bound on the number of states
    of any machine reproducing the source data, so ``proven_minimal`` means no smaller
    machine exists. Groups are numbered by first visit, so the initial state is group 0.

    Built by :func:`~torchrl_a2.analysis.minimize`.

    Examples:
        >>> from torchrl_a2.analysis import MooreMachine, minimize, synthetic_machine_data
        >>> synth = synthetic_machine_data(n_states=6, n_actions=4, n_episodes=30, n_steps=30, seed=0)
        >>> reduced = minimize(MooreMachine.from_rollouts(synth.data))
        >>> bool(reduced.verify(synth.data)), reduced.n_states >= reduced.lower_bound
        (True, True)
    """

    def __init__(self, tables: ReducedTables | None = None, /, **given):
        """From a :class:`ReducedTables`, or from its fields as keywords
        (``ReducedMooreMachine(hidden_codes=..., ...)``); each field becomes the attribute of the same name."""
        adopt_tables(self, tables_of("ReducedMooreMachine", ReducedTables, tables, given))
        self._hidden_index: CodeIndex | None = None
        self._observation_index: CodeIndex | None = None
        self._action_index: CodeIndex | None = None

    @property
    def tables(self) -> ReducedTables:
        """The machine's arrays as a :class:`ReducedTables` (``ReducedMooreMachine(r.tables) == r``)."""
        return ReducedTables(**{f.name: getattr(self, f.name) for f in dataclass_fields(ReducedTables)})

    @classmethod
    def from_partition(cls, machine: MooreMachine, state_group: np.ndarray, observation_group: np.ndarray,
                       lower_bound: int, observation_lower_bound: int, stats: dict | None = None
                       ) -> "ReducedMooreMachine":
        """The machine ``machine`` reduces to under a closed cover: raw state ``s`` in group
        ``state_group[s]``, raw observation ``o`` in ``observation_group[o]`` (both numbered from 0).

        Group transitions, actions, counts and mean actions are read off the raw machine; the
        bounds are what the caller proved. :meth:`verify` checks the result against the data.
        """
        state_group = np.asarray(state_group, dtype=np.int64)
        observation_group = np.asarray(observation_group, dtype=np.int64)
        n_groups, n_obs_groups = int(state_group.max()) + 1, int(observation_group.max()) + 1
        g_src, g_dst = state_group[machine.transition_state], state_group[machine.transition_next]
        x = observation_group[machine.transition_observation]
        transition = np.full((n_groups, n_obs_groups), -1, dtype=np.int64)
        count = np.zeros((n_groups, n_obs_groups), dtype=np.int64)
        transition[g_src, x] = g_dst
        np.add.at(count, (g_src, x), machine.transition_count)
        group_action = np.full(n_groups, -1, dtype=np.int64)
        defined = machine.state_action >= 0
        group_action[state_group[defined]] = machine.state_action[defined]
        group_count = np.bincount(state_group, weights=machine.state_count, minlength=n_groups).astype(np.int64)
        pairs = unique_int(g_src * len(observation_group) + machine.transition_observation)  # sorted by group, code
        recorded_offsets = np.searchsorted(pairs // len(observation_group), np.arange(n_groups + 1))
        return cls(hidden_codes=machine.hidden_codes, state_group=state_group,
                   observation_codes=machine.observation_codes, observation_group=observation_group,
                   action_codes=machine.action_codes, group_action=group_action, transition=transition,
                   transition_count=count, group_count=group_count,
                   episode_group_index=state_group[machine.episode_state_index],
                   episode_offsets=machine.episode_offsets, has_initial=machine.has_initial, lower_bound=lower_bound,
                   observation_lower_bound=observation_lower_bound,
                   group_mean_action=_group_mean_action(machine, state_group), stats=stats, source=machine,
                   recorded_offsets=recorded_offsets, recorded_observations=pairs % len(observation_group))

    # ------------------------------------------------------------------ sizes and bounds
    @property
    def n_states(self) -> int:
        return self.transition.shape[0]

    @property
    def n_observations(self) -> int:
        return self.transition.shape[1]

    @property
    def n_actions(self) -> int:
        return len(self.action_codes)

    @property
    def n_episodes(self) -> int:
        return len(self.episode_offsets) - 1

    @property
    def proven_minimal(self) -> bool:
        """True when the number of state groups equals the proven lower bound."""
        return self.n_states <= self.lower_bound

    @property
    def observation_proven_minimal(self) -> bool:
        """True when the observation grouping (given the state groups) is proven minimal."""
        return self.n_observations <= self.observation_lower_bound

    @property
    def initial_groups(self) -> np.ndarray:
        """Groups the episodes start in."""
        return np.unique(self.episode_group_index[self.episode_offsets[:-1]])

    # ------------------------------------------------------------------ raw-code maps
    @property
    def hidden_index(self) -> CodeIndex:
        if self._hidden_index is None:
            self._hidden_index = CodeIndex(self.hidden_codes)
        return self._hidden_index

    @property
    def observation_index(self) -> CodeIndex:
        if self._observation_index is None:
            self._observation_index = CodeIndex(self.observation_codes)
        return self._observation_index

    @property
    def action_index(self) -> CodeIndex:
        if self._action_index is None:
            self._action_index = CodeIndex(self.action_codes)
        return self._action_index

    def state_group_of(self, hidden_code):
        """Group of each raw hidden code ``[*B, Dh]`` -> ``[*B]`` (-1 for a code never recorded)."""
        raw = _map_codes(self.hidden_index, hidden_code, "hidden")
        table = torch.from_numpy(self.state_group) if isinstance(raw, torch.Tensor) else self.state_group
        return _gather(table, raw)

    def observation_group_of(self, observation_code):
        """Group of each raw observation code ``[*B, Do]`` -> ``[*B]`` (-1 if never recorded)."""
        raw = _map_codes(self.observation_index, observation_code, "observation")
        table = torch.from_numpy(self.observation_group) if isinstance(raw, torch.Tensor) else self.observation_group
        return _gather(table, raw)

    def state_groups(self) -> dict[str, int]:
        """``{code string: group}`` for every recorded raw hidden code ('-', '0', '+' per trit)."""
        return dict(zip(codes_to_strs(self.hidden_codes), self.state_group.tolist()))

    def observation_groups(self) -> dict[str, int]:
        """``{code string: group}`` for every recorded raw observation code."""
        return dict(zip(codes_to_strs(self.observation_codes), self.observation_group.tolist()))

    def group_members(self, group: int) -> np.ndarray:
        """Raw state indices (rows of ``hidden_codes``) in ``group``."""
        return np.flatnonzero(self.state_group == group)

    def representative_hidden_code(self, group: int) -> np.ndarray:
        """The group's most visited raw hidden code (when the source is known), else its first."""
        members = self.group_members(group)
        if self.source is not None and len(self.source.state_count) == len(self.state_group):
            members = members[np.argsort(-self.source.state_count[members], kind="stable")]
        return self.hidden_codes[members[0]]

    def episode_states(self, episode: int) -> np.ndarray:
        """Group sequence of a recorded episode (initial state first when recorded)."""
        return self.episode_group_index[self.episode_offsets[episode]:self.episode_offsets[episode + 1]]

    # ------------------------------------------------------------------ MachineGraph
    @property
    def state_actions(self) -> np.ndarray:
        return self.group_action

    @property
    def state_counts(self) -> np.ndarray:
        return self.group_count

    @property
    def state_mean_actions(self) -> np.ndarray | None:
        return self.group_mean_action

    @property
    def initial_states(self) -> np.ndarray:
        return self.initial_groups

    def edges(self) -> Edges:
        g, x = np.nonzero(self.transition >= 0)
        return Edges(g, x, self.transition[g, x], self.transition_count[g, x])

    def state_hidden_code(self, state: int) -> np.ndarray:
        return self.representative_hidden_code(state)

    # ------------------------------------------------------------------ verification
    def verify(self, data: TensorDictBase | MooreMachine | None = None) -> VerificationReport:
        """Checks that every recorded transition and action is reproduced by the groups.

        Args:
            data: recorded rollouts (TensorDict) or a :class:`MooreMachine`; default the
                machine this one was minimized from.

        Returns a :class:`VerificationReport` (truthy when all is reproduced).
        """
        if data is None:
            if self.source is None:
                raise ValueError("verify() needs data: this machine has no source machine (loaded from JSON?)")
            data = self.source
        if isinstance(data, MooreMachine):
            recorded = self._ids_of_machine(data)
        elif isinstance(data, TensorDictBase):
            recorded = self._ids_of_rollouts(data)
        else:
            raise TypeError(f"verify() takes a TensorDict or a MooreMachine, got {type(data).__name__}")
        return self._check(*recorded)

    def _ids_of_machine(self, data: MooreMachine) -> tuple:
        """The transitions ``(source, observation, successor)`` and actions ``(state, action)`` that
        ``data`` recorded, as raw ids of this machine (-1: a code it never recorded)."""
        raw_h = self.hidden_index.lookup(data.hidden_codes)
        raw_o = self.observation_index.lookup(data.observation_codes)
        raw_a = self.action_index.lookup(data.action_codes) if data.n_actions else np.zeros(0, np.int64)
        src, obs, dst = (raw_h[data.transition_state], raw_o[data.transition_observation],
                         raw_h[data.transition_next])
        emitted = np.flatnonzero(data.state_action >= 0)
        return src, obs, dst, raw_h[emitted], raw_a[data.state_action[emitted]]

    def _ids_of_rollouts(self, data: TensorDictBase) -> tuple:
        """:meth:`_ids_of_machine` of recorded rollouts: every step, the initial state's when recorded."""
        rollouts = read_rollouts(data)
        hidden = self.hidden_index.lookup(rollouts.hidden_code)
        observation = self.observation_index.lookup(rollouts.observation_code)
        initial = None
        if rollouts.initial_hidden_code is not None:
            initial = self.hidden_index.lookup(rollouts.initial_hidden_code)
        src, obs, dst = recorded_transitions(rollouts, hidden, observation, initial)
        act_state, act_code = hidden, self.action_index.lookup(rollouts.action_code)
        if rollouts.initial_action_code is not None and initial is not None:
            act_state = np.concatenate([initial, act_state])
            act_code = np.concatenate([self.action_index.lookup(rollouts.initial_action_code), act_code])
        return src, obs, dst, act_state, act_code

    def _check(self, src, obs, dst, act_state, act_code) -> VerificationReport:
        """How many of the recorded transitions and actions (raw ids) the groups do not reproduce."""
        examples = []
        unknown_t = (src < 0) | (obs < 0) | (dst < 0)
        unknown_a = (act_state < 0) | (act_code < 0)
        if unknown_t.any():
            examples.append(f"{int(unknown_t.sum())} transitions use codes never recorded by this machine")
        ok_t = ~unknown_t
        g_src = self.state_group[src[ok_t]]
        x_obs = self.observation_group[obs[ok_t]]
        predicted = self.transition[g_src, x_obs]
        expected = self.state_group[dst[ok_t]]
        bad_t = predicted != expected
        if bad_t.any():
            i = np.flatnonzero(bad_t)[0]
            examples.append(f"group {g_src[i]} on observation group {x_obs[i]} goes to "
                            f"{predicted[i]}, recorded {expected[i]}")
        ok_a = ~unknown_a
        predicted_a = self.group_action[self.state_group[act_state[ok_a]]]
        bad_a = predicted_a != act_code[ok_a]
        if bad_a.any():
            i = np.flatnonzero(bad_a)[0]
            examples.append(f"group {self.state_group[act_state[ok_a]][i]} emits action {predicted_a[i]}, "
                            f"recorded {act_code[ok_a][i]}")
        return VerificationReport(
            n_transitions=len(src), n_actions=len(act_state),
            transition_mismatches=int(bad_t.sum()), action_mismatches=int(bad_a.sum()),
            unknown_codes=int(unknown_t.sum() + unknown_a.sum()), examples=examples)

    # ------------------------------------------------------------------ text
    def summary(self) -> str:
        state = "proven minimal" if self.proven_minimal else f"lower bound {self.lower_bound}"
        obs = ("proven minimal" if self.observation_proven_minimal
               else f"lower bound {self.observation_lower_bound}")
        return (f"ReducedMooreMachine: {self.n_states} state groups ({state}), "
                f"{self.n_observations} observation groups ({obs}), {self.n_actions} actions, "
                f"from {len(self.hidden_codes)} raw states and {len(self.observation_codes)} raw observations")

    def __repr__(self) -> str:
        return (f"ReducedMooreMachine(n_states={self.n_states}, n_observations={self.n_observations}, "
                f"lower_bound={self.lower_bound}, proven_minimal={self.proven_minimal})")

    # ------------------------------------------------------------------ equality / JSON
    _ARRAYS = ("hidden_codes", "state_group", "observation_codes", "observation_group", "action_codes",
               "group_action", "transition", "transition_count", "group_count", "episode_group_index",
               "episode_offsets")

    def __eq__(self, other) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        same = (self.has_initial == other.has_initial and self.lower_bound == other.lower_bound
                and self.observation_lower_bound == other.observation_lower_bound)
        same = same and all(np.array_equal(getattr(self, k), getattr(other, k)) for k in self._ARRAYS)
        if not same or (self.group_mean_action is None) != (other.group_mean_action is None):
            return False
        return self.group_mean_action is None or np.allclose(
            self.group_mean_action, other.group_mean_action, equal_nan=True)

    __hash__ = None

    def to_aalpy(self, initial: int | None = None):
        """This machine as an ``aalpy.automata.MooreMachine`` (:func:`~torchrl_a2.analysis.exchange.to_aalpy`)."""
        from .exchange import to_aalpy
        return to_aalpy(self, initial)

    @classmethod
    def from_aalpy(cls, automaton) -> "ReducedMooreMachine":
        """An AALpy ``MooreMachine`` read back as a ReducedMooreMachine (:func:`~torchrl_a2.analysis.exchange.reduced_from_aalpy`)."""
        from .exchange import reduced_from_aalpy
        return reduced_from_aalpy(automaton)

    #: The field :func:`~torchrl_a2.analysis._json.load_json` reads as an array: millions of numbers.
    JSON_TABLES = ("transitions",)

    def to_dict(self) -> dict:
        """The machine as JSON lists and numbers (what :meth:`to_json` writes)."""
        out = self._json_fields()
        for k in ("state_group", "observation_group", "group_action", "group_count", "episode_group_index",
                  "episode_offsets", "transitions"):
            out[k] = out[k].tolist()
        if "recorded_observations" in out:
            out["recorded_observations"] = {k: v.tolist() for k, v in out["recorded_observations"].items()}
        return out

    def _json_fields(self) -> dict:
        """:meth:`to_dict` with its integer lists left as arrays (:func:`dump_json` writes them the same)."""
        out = {"type": "ReducedMooreMachine", "version": 1, "has_initial": self.has_initial,
               "lower_bound": self.lower_bound, "observation_lower_bound": self.observation_lower_bound,
               "stats": _jsonable(self.stats)}
        for k in ("hidden_codes", "observation_codes", "action_codes"):
            arr = getattr(self, k)
            out[k] = {"width": int(arr.shape[1]), "codes": codes_to_strs(arr)}
        for k in ("state_group", "observation_group", "group_action", "group_count",
                  "episode_group_index", "episode_offsets"):
            out[k] = getattr(self, k)
        out["transition_shape"] = list(self.transition.shape)
        # Sparse transitions: (group, observation group, successor, count).
        g, x = np.nonzero(self.transition >= 0)
        out["transitions"] = np.stack([g, x, self.transition[g, x], self.transition_count[g, x]], 1)
        if self.recorded_offsets is not None:
            out["recorded_observations"] = {"offsets": self.recorded_offsets,
                                            "observations": self.recorded_observations}
        out["group_mean_action"] = None if self.group_mean_action is None else [
            [None if np.isnan(v) else float(v) for v in row] for row in self.group_mean_action]
        return out

    @classmethod
    def from_dict(cls, d: dict) -> "ReducedMooreMachine":
        """The machine :meth:`to_dict` wrote; every field is checked first (:class:`MachineFileError`
        naming the field and what was expected): ``transition_shape`` must match the group lists
        given before its table is allocated, and every index must be in range."""
        check_type(d, "ReducedMooreMachine")
        has_initial = read_bool(d, "has_initial")
        codes = {k: read_codes(d, k) for k in ("hidden_codes", "observation_codes", "action_codes")}
        groups = _read_groups(d, len(codes["hidden_codes"]), len(codes["observation_codes"]), len(codes["action_codes"]))
        n_groups, n_obs_groups = groups["transition"].shape
        episode_groups = read_ints(d, "episode_group_index", lo=0, hi=n_groups)
        return cls(**codes, **groups, episode_group_index=episode_groups,
                   episode_offsets=read_offsets(d, "episode_offsets", len(episode_groups)), has_initial=has_initial,
                   lower_bound=read_int(d, "lower_bound", 0, n_groups),
                   observation_lower_bound=read_int(d, "observation_lower_bound", 0, n_obs_groups),
                   group_mean_action=read_mean_action(d, "group_mean_action", n_groups), stats=_read_stats(d),
                   **_read_recorded(d, n_groups, len(codes["observation_codes"])))

    def to_json(self, path: str | Path | None = None) -> str:
        """JSON text of the machine (without its source); also written to ``path`` when given."""
        return dump_json(self._json_fields(), path)

    @classmethod
    def from_json(cls, text_or_path: str | Path) -> "ReducedMooreMachine":
        """Reads :meth:`to_json` output (JSON text or a path), refusing a malformed file by name."""
        return read_machine(cls, text_or_path)


# ---------------------------------------------------------------------- reading JSON
def _read_shape(d: dict, n_groups: int, observation_group: np.ndarray) -> tuple[int, int]:
    """``transition_shape``: [groups, observation groups], checked against the lists actually given
    (``group_action`` has one entry per group, observation groups are numbered from 0) and
    against :data:`~torchrl_a2.analysis.io.MAX_DENSE_CELLS` before any table is allocated."""
    shape = read_field(d, "transition_shape", "[groups, observation groups]")
    n_obs_groups = int(observation_group.max()) + 1 if len(observation_group) else 0
    expected = [n_groups, n_obs_groups]
    if shape != expected or not all(type(v) is int for v in shape):
        raise MachineFileError(f"field 'transition_shape': expected {expected} (the {n_groups} entries of "
                               f"'group_action', the observation groups of 'observation_group'), got {shape!r}"[:300])
    if n_groups * n_obs_groups > MAX_DENSE_CELLS:
        raise MachineFileError(f"field 'transition_shape': {shape} is {n_groups * n_obs_groups} cells, more than "
                               f"the {MAX_DENSE_CELLS} a reduced machine may hold")
    return n_groups, n_obs_groups


def _read_groups(d: dict, n_raw: int, n_raw_obs: int, n_actions: int) -> dict:
    """Group memberships, actions and counts, and the dense transition table built from the sparse
    ``transitions`` rows (each in range, each (group, observation group) pair once)."""
    group_action = read_ints(d, "group_action", lo=-1, hi=n_actions)
    n_groups = len(group_action)
    observation_group = read_ints(d, "observation_group", length=n_raw_obs, lo=0)
    n_groups, n_obs_groups = _read_shape(d, n_groups, observation_group)
    state_group = read_ints(d, "state_group", length=n_raw, lo=0, hi=n_groups)
    if n_raw and int(state_group.max()) + 1 != n_groups:
        raise MachineFileError(f"field 'state_group': expected groups numbered 0 to {n_groups - 1} (one per "
                               f"entry of 'group_action'), found {int(state_group.max()) + 1} groups")
    rows = as_ints(read_field(d, "transitions", "rows [group, observation group, successor, count]"),
                   "transitions", ndim=2, width=4, lo=0)
    for col, (name, bound) in enumerate((("group", n_groups), ("observation group", n_obs_groups),
                                         ("successor", n_groups))):
        if len(rows) and int(rows[:, col].max()) >= bound:
            raise MachineFileError(f"field 'transitions': a {name} is {int(rows[:, col].max())}, expected < {bound}")
    if len(unique_int(rows[:, 0] * max(n_obs_groups, 1) + rows[:, 1])) != len(rows):
        raise MachineFileError("field 'transitions': a (group, observation group) pair is listed twice")
    transition = np.full((n_groups, n_obs_groups), -1, dtype=np.int64)
    count = np.zeros((n_groups, n_obs_groups), dtype=np.int64)
    transition[rows[:, 0], rows[:, 1]] = rows[:, 2]
    count[rows[:, 0], rows[:, 1]] = rows[:, 3]
    return {"state_group": state_group, "observation_group": observation_group, "group_action": group_action,
            "transition": transition, "transition_count": count,
            "group_count": read_ints(d, "group_count", length=n_groups, lo=0)}


def _read_recorded(d: dict, n_groups: int, n_raw_obs: int) -> dict:
    """The optional raw observations recorded from each group (CSR offsets and observation ids)."""
    recorded = d.get("recorded_observations")
    if recorded is None:
        return {}
    if not isinstance(recorded, dict):
        raise MachineFileError("field 'recorded_observations': expected an object with 'offsets' and 'observations'")
    observations = read_ints(recorded, "observations", lo=0, hi=n_raw_obs)
    offsets = read_ints(recorded, "offsets", length=n_groups + 1, lo=0)
    if offsets[0] != 0 or offsets[-1] != len(observations) or (np.diff(offsets) < 0).any():
        raise MachineFileError(f"field 'recorded_observations.offsets': expected non-decreasing offsets from 0 "
                               f"to {len(observations)}")
    return {"recorded_offsets": offsets, "recorded_observations": observations}


def _read_stats(d: dict) -> dict | None:
    stats = d.get("stats")
    if stats is not None and not isinstance(stats, dict):
        raise MachineFileError(f"field 'stats': expected an object or null, got {type(stats).__name__}")
    return stats


def _group_mean_action(machine: MooreMachine, state_group: np.ndarray) -> np.ndarray | None:
    """The count-weighted mean decoded action of each group (NaN where none was recorded)."""
    if machine.state_mean_action is None:
        return None
    sma = machine.state_mean_action
    n_groups = int(state_group.max()) + 1
    ok = ~np.isnan(sma).any(1) & (machine.state_count > 0)
    w = machine.state_count[ok].astype(np.float64)
    mean_action = np.zeros((n_groups, sma.shape[1]))
    np.add.at(mean_action, state_group[ok], sma[ok] * w[:, None])
    weight = np.bincount(state_group[ok], weights=w, minlength=n_groups)
    mean_action[weight > 0] /= weight[weight > 0, None]
    mean_action[weight == 0] = np.nan
    return mean_action


def _gather(table, raw):
    if isinstance(raw, torch.Tensor):
        out = torch.full_like(raw, -1)
        known = raw >= 0
        out[known] = table[raw[known]]
        return out
    out = np.full(raw.shape, -1, dtype=np.int64)
    known = raw >= 0
    out[known] = table[raw[known]]
    return out


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value
