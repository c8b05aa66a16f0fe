"""The reduced Moore machine run closed-loop as a TorchRL policy.

The machine replaces the recurrent network: the observation encoder (OQ) turns each
observation into a code, the machine moves between state groups on the code's observation
group, and the action decoder (AQ) turns the new group's action code into an action. Data
semantics follow :class:`~torchrl_a2.analysis.moore.MooreMachine`: at step ``t`` the policy
reads ``o_t``, moves from the group of ``h_{t-1}`` to that of ``h_t`` and emits the action
of ``h_t``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from torchrl_a2.analysis.reduced import ReducedMooreMachine

__all__ = ["MachinePolicy", "MachinePolicyKeys", "action_agreement", "check_code_widths"]


@dataclass(frozen=True)
class MachinePolicyKeys:
    """The keys a :class:`MachinePolicy` reads and writes.

    Args:
        observation: the raw observation read.
        is_init: the is-init flag read (``InitTracker``'s).
        action: where the action is written.
        state: the machine-state key (read at the root, written under ``"next"``).

    Examples:
        >>> MachinePolicyKeys(observation="pixels").state
        'machine_state'
    """

    observation: NestedKey = "observation"
    is_init: NestedKey = "is_init"
    action: NestedKey = "action"
    state: NestedKey = "machine_state"


class MachinePolicy(TensorDictModuleBase):
    """Runs a :class:`ReducedMooreMachine` closed-loop, one step per call.

    Reads ``observation`` ``[*B, Do_raw]``, ``is_init`` ``[*B, 1]`` and the current group
    ``machine_state`` (long ``[*B]``); writes ``action`` ``[*B, Da]``, ``("next", "machine_state")``
    and ``machine_fallback`` (bool ``[*B]``: the step fell back, see below). Where ``is_init`` is set, or ``machine_state`` is absent,
    the machine starts in its initial group (the most common first group of the recorded
    episodes; for a machine recorded without an initial state that is the group of ``h_0``,
    an approximation).

    Per step, with ``fallback="recorded"`` (the default for machines that keep the codes recorded
    from each group): if the encoded observation's raw code was recorded from the current group,
    the machine follows that recorded transition, exactly. Otherwise it follows the recorded
    transition from the current group whose code is nearest to this one: by decoded value
    (Euclidean) when an ``observation_decoder`` is given, else by digit distance (L1); ties go to
    one of them, always the same. A code never recorded at all counts as an *observation
    fallback*, a recorded code never recorded from this group as a *transition fallback*; a group
    with no recorded transition keeps itself. Nearest codes are searched among the transitions
    actually recorded from the group, not through the observation groups, which the minimizer
    forms by merging codes that never conflict (its don't-cares): a code's group says little about
    codes recorded from other states.

    With ``fallback="group"`` (machines saved without those codes) the machine reads the group
    tables: an unknown code is replaced by the nearest recorded code whose observation group has
    a transition from the current group, and a (group, observation group) pair never recorded
    keeps the current group.

    A group that never emitted an action (*action fallback*, e.g. an initial group reached by a
    fallback) emits the all-zero action code. :meth:`stats` reports the counts and their
    fractions of the steps.

    Args:
        machine: the reduced machine.
        observation_encoder: ``obs [*B, Do_raw] -> code [*B, Do]`` (e.g. the OQ encoder); its
            output is rounded to ternary codes.
        action_decoder: ``code [*B, Da] -> action [*B, 3]`` (e.g. the AQ decoder).
        observation_decoder: optional ``code [*B, Do] -> observation [*B, Do_raw]`` (e.g. the OQ
            decoder): unknown codes then fall back to the recorded code whose decoded value is nearest.
        observation_width: optional raw observation width, checked on every call.
        keys: the keys read and written (:class:`MachinePolicyKeys`; default ``observation``,
            ``is_init``, ``action`` and ``machine_state``).
        fallback: ``"recorded"`` or ``"group"`` (see above); default ``"recorded"`` when the
            machine has its recorded codes per group, else ``"group"``.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_a2.analysis import MooreMachine, minimize, synthetic_machine_data
        >>> synth = synthetic_machine_data(n_states=6, n_actions=4, n_symbols=4, n_episodes=30, n_steps=30,
        ...     hidden_codes_per_state=5, observation_codes_per_symbol=5, seed=0)
        >>> reduced = minimize(MooreMachine.from_rollouts(synth.data))
        >>> policy = MachinePolicy(reduced, lambda obs: obs, synth.decode_action)
        >>> obs = synth.data["observation_code"][:4, 0].float()
        >>> td = policy(TensorDict(observation=obs, is_init=torch.ones(4, 1, dtype=torch.bool), batch_size=[4]))
        >>> torch.equal(td["action"], synth.data["action"][:4, 0])
        True
        >>> policy.stats()["observation_fallbacks"]
        0
    """

    def __init__(self, machine: ReducedMooreMachine, observation_encoder: Callable[[torch.Tensor], torch.Tensor],
                 action_decoder: Callable[[torch.Tensor], torch.Tensor], *,
                 keys: MachinePolicyKeys = MachinePolicyKeys(),
                 observation_decoder: Callable[[torch.Tensor], torch.Tensor] | None = None,
                 observation_width: int | None = None, fallback: str | None = None):
        super().__init__()
        if not isinstance(machine, ReducedMooreMachine):
            raise TypeError(f"MachinePolicy runs a ReducedMooreMachine, got {type(machine).__name__}")
        if not isinstance(keys, MachinePolicyKeys):
            raise TypeError(f"keys must be a MachinePolicyKeys, got {type(keys).__name__}")
        if machine.n_states == 0 or machine.n_observations == 0:
            raise ValueError("the machine has no state or observation groups")
        self.fallback = fallback = _resolve_fallback(machine, fallback)
        self.machine = machine
        self.observation_encoder = observation_encoder
        self.action_decoder = action_decoder
        self.observation_key, self.is_init_key = keys.observation, keys.is_init
        self.state_key = keys.state
        self.in_keys = [self.observation_key, self.is_init_key, self.state_key]
        self.out_keys = [keys.action, ("next", self.state_key), "machine_fallback"]
        self.initial_group = _most_common_first_group(machine)
        self.register_buffer("group_action", torch.as_tensor(machine.group_action, dtype=torch.long),
                             persistent=False)
        codes = np.concatenate([machine.action_codes, np.zeros((1, machine.action_codes.shape[1]), np.int8)])
        # Last row: the all-zero code for groups that never emitted an action.
        self.register_buffer("action_codes", torch.as_tensor(codes, dtype=torch.float32), persistent=False)
        self.observation_decoder, self.observation_width = observation_decoder, observation_width
        # The recorded observation codes for the nearest-code fallback, built on first use: as
        # thermometer codes (digit distance) or decoded (decoded value).
        self._known_thermometer: torch.Tensor | None = None
        self._known_decoded: np.ndarray | None = None
        if fallback == "recorded":  # the recorded (group, code) pairs as sorted keys, and their groups
            self._pair_group = np.repeat(np.arange(machine.n_states), np.diff(machine.recorded_offsets))
            self._pair_keys = self._pair_group * len(machine.observation_codes) + machine.recorded_observations
        self._recorded_coordinates: np.ndarray | None = None  # where each recorded pair's code is compared
        self.reset_stats()

    @classmethod
    def from_quantized(cls, machine: ReducedMooreMachine, qnet, device=None, **kwargs) -> "MachinePolicy":
        """The machine run with a quantized net's OQ encoder/decoder and AQ decoder.

        ``device`` (``cpu``, ``auto``, ``cuda[:N]``; default: where ``qnet`` lives) is where the
        quantizers run and the actions are written; the machine's tables stay in host memory (its
        lookups are NumPy). Refuses a machine recorded with other quantizers (other code widths),
        naming both widths.
        """
        check_code_widths(machine, qnet.oq.code_width, qnet.aq.code_width, writer="the net's {role} quantizer",
                          why="the machine was recorded with other quantizers")

        from torchrl_a2.core.devices import module_device, on_device, resolve_device

        device = module_device(qnet.oq) if device is None else resolve_device(device)
        oq, aq = on_device(qnet.oq, device), on_device(qnet.aq, device)

        def encode(obs):
            with torch.no_grad():
                return oq.encode(obs.to(device))

        def decode_obs(code):
            with torch.no_grad():
                return oq.decode(torch.as_tensor(code, dtype=torch.float32, device=device))

        def decode_action(code):
            with torch.no_grad():
                return aq.decode(torch.as_tensor(code, dtype=torch.float32, device=device))
        return cls(machine, encode, decode_action, observation_decoder=decode_obs,
                   observation_width=qnet.oq.in_features, **kwargs).to(device)

    # ------------------------------------------------------------------ statistics
    def reset_stats(self) -> None:
        self.n_steps = 0
        self.observation_fallbacks = 0
        self.transition_fallbacks = 0
        self.action_fallbacks = 0

    def stats(self) -> dict:
        """Counts of steps and fallbacks, with the fallbacks' fractions of the steps."""
        n = max(self.n_steps, 1)
        return {
            "steps": self.n_steps,
            "observation_fallbacks": self.observation_fallbacks,
            "transition_fallbacks": self.transition_fallbacks,
            "action_fallbacks": self.action_fallbacks,
            "observation_fallback_fraction": self.observation_fallbacks / n,
            "transition_fallback_fraction": self.transition_fallbacks / n,
            "action_fallback_fraction": self.action_fallbacks / n,
        }

    # ------------------------------------------------------------------ TorchRL plumbing
    def make_tensordict_primer(self):
        """A ``TensorDictPrimer`` adding ``machine_state`` (long, shape ``()`` per env) to the env.

        Reset rows start in the initial group. Use it with ``InitTracker``:
        ``TransformedEnv(env, Compose(InitTracker(), policy.make_tensordict_primer()))``.
        """
        # Imported here: the analysis subpackage needs torchrl for this method only.
        from torchrl.data import Unbounded
        from torchrl.envs import TensorDictPrimer

        return TensorDictPrimer({self.state_key: Unbounded(shape=(), dtype=torch.long)},
                                default_value=float(self.initial_group), expand_specs=True)

    # ------------------------------------------------------------------ stepping
    def _recorded_next(self, codes: np.ndarray, groups: np.ndarray) -> np.ndarray:
        """Next group of each row (``fallback="recorded"``), counting the fallbacks."""
        m = self.machine
        n_obs = len(m.observation_codes)
        raw = m.observation_index.lookup(codes)
        pair_keys = self._pair_keys
        keys = groups * n_obs + raw
        if len(pair_keys):
            pos = np.minimum(np.searchsorted(pair_keys, keys), len(pair_keys) - 1)
            exact = (raw >= 0) & (pair_keys[pos] == keys)
        else:  # a machine without a single recorded transition
            exact = np.zeros(len(keys), dtype=bool)
        self.observation_fallbacks += int((raw < 0).sum())
        self.transition_fallbacks += int(((raw >= 0) & ~exact).sum())
        self._fell_back = ~exact
        chosen = np.where(exact, raw, -1)
        search = ~exact & (m.recorded_offsets[groups + 1] > m.recorded_offsets[groups])
        if search.any():
            chosen[search] = self._nearest_recorded(codes[search], groups[search])
        nxt = m.transition[groups, m.observation_group[np.maximum(chosen, 0)]]
        return np.where(chosen >= 0, nxt, groups)  # nothing recorded from this group: stay in it

    def _coordinates(self, codes: np.ndarray) -> np.ndarray:
        """Where codes are compared: decoded observations, else thermometer codes (their squared
        Euclidean distance is the digit distance)."""
        if self.observation_decoder is not None:
            return self._decode_observations(codes).double().numpy()
        return _thermometer(codes).double().numpy()

    def _nearest_recorded(self, codes: np.ndarray, groups: np.ndarray) -> np.ndarray:
        """For each row, the raw code recorded from its group nearest to its code (ties: the first
        recorded). Searched exhaustively per group, one distance matrix for all the rows of a group.
        No k-d tree: SciPy's tree build crashed (SIGSEGV) in processes with flush-to-zero set, and a
        library cannot assume its caller's floating-point mode."""
        m = self.machine
        if self._recorded_coordinates is None:
            self._recorded_coordinates = self._coordinates(m.observation_codes)[m.recorded_observations]
        coords = self._recorded_coordinates
        query = self._coordinates(codes)
        idx = np.empty(len(groups), dtype=np.int64)
        for g in np.unique(groups):
            rows = np.flatnonzero(groups == g)
            lo, hi = m.recorded_offsets[g], m.recorded_offsets[g + 1]
            idx[rows] = lo + nearest_rows(query[rows], coords[lo:hi])
        return m.recorded_observations[idx]

    def _observation_groups(self, codes: np.ndarray, groups: np.ndarray) -> np.ndarray:
        raw = self.machine.observation_index.lookup(codes)
        unknown = np.flatnonzero(raw < 0)
        if len(unknown):
            nearest = self._nearest_decoded if self.observation_decoder is not None else self._nearest_l1
            raw[unknown] = nearest(codes[unknown], groups[unknown])
        self.observation_fallbacks += len(unknown)
        self._fell_back = raw < 0
        self._fell_back[unknown] = True
        return self.machine.observation_group[raw]

    def _nearest_l1(self, codes: np.ndarray, groups: np.ndarray) -> np.ndarray:
        """For each unknown code, the nearest recorded code (L1, ties: lowest index) among those whose
        group has a recorded transition from the row's current group; among all codes when there is
        none. One batched distance matrix per step: a per-query search was the bottleneck of
        closed-loop runs."""
        if self._known_thermometer is None:
            self._known_thermometer = _thermometer(self.machine.observation_index.codes)
        known, query = self._known_thermometer, _thermometer(codes)
        # L1 between ternary codes = squared distance between their 0/1 thermometer codes: a matmul.
        dist = (query.sum(1, keepdim=True) + known.sum(1) - 2.0 * query @ known.T).round()
        defined = torch.from_numpy(self.machine.transition[groups] >= 0)
        allowed = defined[:, torch.from_numpy(self.machine.observation_group)]
        best = dist.masked_fill(~allowed, float("inf")).argmin(1)
        none = ~allowed.any(1)
        best[none] = dist[none].argmin(1)
        return best.numpy()

    def _nearest_decoded(self, codes: np.ndarray, groups: np.ndarray) -> np.ndarray:
        """For each unknown code, the recorded code whose decoded observation is nearest (Euclidean;
        ties: the lowest index) among those whose observation group has a transition from the row's
        current group, else among all. Exhaustive, in blocks of rows (see :func:`nearest_rows`)."""
        if self._known_decoded is None:
            self._known_decoded = self._decode_observations(self.machine.observation_index.codes).double().numpy()
        known = self._known_decoded
        query = self._decode_observations(codes).double().numpy()
        defined = self.machine.transition[groups] >= 0  # [n, n_groups]
        allowed = defined[:, self.machine.observation_group]  # [n, n_known]
        allowed[~allowed.any(1)] = True  # no transition at all from this group: the nearest code overall
        return nearest_rows(query, known, allowed)

    def _decode_observations(self, codes: np.ndarray) -> torch.Tensor:
        # In blocks: the recorded codes of thousands of episodes decode to millions of rows.
        parts = []
        for start in range(0, len(codes), 1 << 16):
            with torch.no_grad():
                out = self.observation_decoder(torch.as_tensor(codes[start:start + (1 << 16)], dtype=torch.float32))
            parts.append(torch.as_tensor(out, dtype=torch.float32).reshape(len(out), -1).cpu())
        return torch.cat(parts) if parts else torch.zeros(0, self.observation_width or 0)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.observation_key)
        if self.observation_width is not None and (obs.ndim == 0 or obs.shape[-1] != self.observation_width):
            raise ValueError(f"{self.observation_key!r} must have width {self.observation_width} (last dim), "
                             f"got shape {list(obs.shape)}")
        if not bool(torch.isfinite(obs).all()):
            raise ValueError(f"{self.observation_key!r} holds NaN or infinite values (shape {list(obs.shape)})")
        batch_shape = obs.shape[:-1]
        device = obs.device
        state = tensordict.get(self.state_key, None)
        if state is None:
            state = torch.full(batch_shape, self.initial_group, dtype=torch.long, device=device)
        else:
            state = state.to(torch.long).reshape(batch_shape)
        is_init = tensordict.get(self.is_init_key, None)
        if is_init is not None:
            state = torch.where(is_init.reshape(batch_shape).to(torch.bool), self.initial_group, state)
        flat_state = state.reshape(-1).cpu().numpy()
        if len(flat_state) and (flat_state.min() < 0 or flat_state.max() >= self.machine.n_states):
            bad = flat_state[(flat_state < 0) | (flat_state >= self.machine.n_states)][0]
            raise ValueError(f"{self.state_key} holds group {bad}, outside 0..{self.machine.n_states - 1}")

        with torch.no_grad():
            code = self.observation_encoder(obs)
        codes = _ternary_rows(code, self.machine.observation_index.width)
        if self.fallback == "recorded":
            nxt = self._recorded_next(codes, flat_state)
        else:
            obs_group = self._observation_groups(codes, flat_state)
            nxt = self.machine.transition[flat_state, obs_group]
            missing = nxt < 0
            nxt = np.where(missing, flat_state, nxt)  # never recorded: stay in the current group
            self.transition_fallbacks += int(missing.sum())
            self._fell_back = self._fell_back | missing
        nxt_t = torch.as_tensor(nxt, device=self.group_action.device)
        action_index = self.group_action[nxt_t]
        no_action = action_index < 0
        self.action_fallbacks += int(no_action.sum())
        action_index = torch.where(no_action, len(self.action_codes) - 1, action_index)
        self.n_steps += len(nxt)

        action_code = self.action_codes[action_index].to(device).reshape(*batch_shape, -1)
        with torch.no_grad():
            action = self.action_decoder(action_code)
        tensordict.set(self.out_keys[0], torch.as_tensor(action).to(device))
        tensordict.set(self.out_keys[1], nxt_t.to(device).reshape(batch_shape))
        # Per row: did this step fall back (a code or a transition never recorded)? Lets a caller
        # count fallbacks on the steps it keeps (those before an episode's end, say).
        tensordict.set("machine_fallback", torch.as_tensor(self._fell_back, device=device).reshape(batch_shape))
        return tensordict


def _most_common_first_group(machine: ReducedMooreMachine) -> int:
    first = machine.episode_group_index[machine.episode_offsets[:-1]]
    if len(first) == 0:
        return 0
    return int(np.argmax(np.bincount(first, minlength=machine.n_states)))  # ties: lowest group


def _resolve_fallback(machine: ReducedMooreMachine, fallback: str | None) -> str:
    """``fallback`` checked against what ``machine`` kept (``None``: ``"recorded"`` when it kept the
    codes recorded from each group, else ``"group"``)."""
    has_recorded = machine.recorded_offsets is not None
    fallback = ("recorded" if has_recorded else "group") if fallback is None else fallback
    if fallback not in ("recorded", "group"):
        raise ValueError(f"fallback must be 'recorded' or 'group', got {fallback!r}")
    if fallback == "recorded" and not has_recorded:
        raise ValueError("fallback='recorded' needs the codes recorded from each group, which this machine was "
                         "saved without (an older reduced.json?); use fallback='group'")
    return fallback


def nearest_rows(query: np.ndarray, points: np.ndarray, allowed: np.ndarray | None = None,
                 block: int = 1 << 22) -> np.ndarray:
    """Index of the nearest row of ``points`` ``[P, D]`` to each row of ``query`` ``[Q, D]``
    (Euclidean, computed from differences in float64; ties: the lowest index), among the points
    ``allowed`` ``[Q, P]`` marks for that row when given (each row must allow at least one).

    Exhaustive, ``block`` distances at a time, so memory stays bounded and the answer does not
    depend on the caller's floating-point mode (flush-to-zero included) or on a tree's build.

    Examples:
        >>> nearest_rows(np.array([[0.0, 0.9], [5.0, 5.0]]), np.array([[0.0, 0.0], [0.0, 1.0], [4.0, 4.0]]))
        array([1, 2])
        >>> nearest_rows(np.array([[0.0, 0.9]]), np.array([[0.0, 0.0], [0.0, 1.0]]), np.array([[True, False]]))
        array([0])
    """
    query, points = np.asarray(query, dtype=np.float64), np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        raise ValueError("nearest_rows: no points to search")
    out = np.empty(len(query), dtype=np.int64)
    step = max(1, block // len(points))
    p = torch.from_numpy(points)
    for start in range(0, len(query), step):
        q = torch.from_numpy(query[start:start + step])
        dist = torch.cdist(q, p, compute_mode="donot_use_mm_for_euclid_dist")
        if allowed is not None:
            dist = dist.masked_fill(~torch.from_numpy(np.asarray(allowed[start:start + step], dtype=bool)),
                                    float("inf"))
        out[start:start + step] = dist.argmin(1).numpy()
    return out


def _thermometer(codes: np.ndarray) -> torch.Tensor:
    """Ternary rows as 0/1 rows, two units a trit (-1 -> 00, 0 -> 10, 1 -> 11)."""
    c = torch.from_numpy(np.asarray(codes, dtype=np.float32))
    return torch.cat([(c >= 0).float(), (c >= 1).float()], 1)


def _ternary_rows(code: torch.Tensor, width: int) -> np.ndarray:
    arr = torch.as_tensor(code).detach().cpu().to(torch.float64).numpy()
    if arr.ndim == 0 or arr.shape[-1] != width:
        raise ValueError(f"the observation encoder must return codes of width {width}, got shape {list(arr.shape)}")
    rows = np.rint(arr.reshape(-1, width))
    if ((rows < -1) | (rows > 1)).any():
        raise ValueError("the observation encoder must return ternary codes in {-1, 0, 1}")
    return rows.astype(np.int8)


def check_code_widths(machine: ReducedMooreMachine, observation_width: int, action_width: int, writer: str,
                      why: str) -> None:
    """Refuses to run ``machine`` with codes of other widths than it was recorded with, naming both:
    ``writer`` (formatted with ``role``) is what writes the codes now, ``why`` what a mismatch means."""
    widths = {"observation": (machine.observation_index.width, observation_width),
              "action": (machine.action_codes.shape[1], action_width)}
    for role, (recorded, given) in widths.items():
        if recorded != given:
            raise ValueError(f"the machine's {role} codes have width {recorded} but {writer.format(role=role)} "
                             f"writes width {given}: {why}")


def action_agreement(machine_actions, network_actions, atol: float = 1e-6, mask=None) -> float:
    """Fraction of steps where the machine's action equals the network's (every component within ``atol``).

    Args:
        machine_actions, network_actions: ``[*B, Da]`` tensors or arrays of the same shape.
        atol: absolute tolerance per component.
        mask: optional ``[*B]`` (or ``[*B, 1]``) boolean of the steps to compare.

    Examples:
        >>> action_agreement(torch.tensor([[2.0, 0.0], [2.0, -2.0]]), torch.tensor([[2.0, 0.0], [2.0, 2.0]]))
        0.5
    """
    a = torch.as_tensor(np.asarray(machine_actions) if not isinstance(machine_actions, torch.Tensor)
                        else machine_actions).to(torch.float64)
    b = torch.as_tensor(np.asarray(network_actions) if not isinstance(network_actions, torch.Tensor)
                        else network_actions).to(torch.float64)
    if a.shape != b.shape:
        raise ValueError(f"action shapes differ: {list(a.shape)} vs {list(b.shape)}")
    agree = ((a - b).abs() <= atol).all(-1) if a.ndim else (a - b).abs() <= atol
    if mask is not None:
        mask = torch.as_tensor(mask, dtype=torch.bool).reshape(agree.shape)
        agree = agree[mask]
    if agree.numel() == 0:
        raise ValueError("no steps to compare")
    return float(agree.to(torch.float64).mean())
