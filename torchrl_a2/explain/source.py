"""Where an explanation's codes come from: the small protocol every route implements.

A *code source* is the thing whose Moore machine is extracted. It can

* :meth:`CodeSource.record` its codes closed-loop (in a TorchRL env, or on the platform's
  fixed-seed episodes): the ``[R, T]`` TensorDict that
  :meth:`~torchrl_a2.analysis.MooreMachine.from_rollouts` reads, and the rollout it came from;
* :meth:`CodeSource.machine_policy`: the extracted machine run ALONE as a TorchRL policy (it reads
  the env's observation, codes it as the source does, and writes the env action of its state);
* :meth:`CodeSource.fidelity`: that machine on held-out episodes beside the policy it explains;
* :meth:`CodeSource.describe` a code in the env's own terms, for labels;
* when its codes are finite, :meth:`CodeSource.query` its next state for any (state, observation
  code) pair, so its machine can be made complete (:func:`~torchrl_a2.explain.complete_machine`).

:class:`MachineNetSource` is the source of the ``machine_net`` route: a
:class:`~torchrl_a2.modules.MooreMachineNet`. The platform's nets have theirs in
:mod:`~torchrl_a2.explain.platform` and :mod:`~torchrl_a2.explain.hybrid`.
"""
from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_a2.keys import ACTION_CODE, HIDDEN_CODE, OBSERVATION_CODE
from torchrl_a2.modules.moore_net import MooreMachineNet
from torchrl_a2.modules.quantization import ternary_round

from .envs import policy_env, rollout_episodes

__all__ = ["CodeSource", "MachineNetSource", "per_distinct_row", "record_codes"]


def record_codes(module, where, episodes: int, seed: int, max_steps: int, action_key="action") -> tuple[TensorDict, TensorDict]:
    """``(codes [E, T], rollout [E, T])`` of ``module`` (writing ``observation_code``, ``hidden_code``
    and ``action_code``) on ``episodes`` episodes of ``seed``. The recorded ``hidden_code`` gets one
    extra unit, 1 only for the initial state (before an episode's first step), which emits no action."""
    td = rollout_episodes(policy_env(where, module), module, episodes, seed, max_steps)
    e, t = td.shape
    hidden = td[HIDDEN_CODE].to(torch.float32)
    initial = torch.cat([torch.zeros(e, t, hidden.shape[-1]), torch.ones(e, t, 1)], -1)
    codes = TensorDict(observation_code=td[OBSERVATION_CODE].to(torch.float32),
                       hidden_code=torch.cat([hidden, torch.zeros(e, t, 1)], -1),
                       action_code=td[ACTION_CODE].to(torch.float32).reshape(e, t, -1), mask=td["valid"],
                       initial_hidden_code=initial, batch_size=[e, t])
    codes["action"] = td[action_key].to(torch.float32).reshape(e, t, -1)
    return codes, td


class CodeSource:
    """The protocol (see the module's docstring).

    Attributes:
        finite: whether :meth:`query` is defined (the machine can then be completed).
        route: how the codes came about (``"machine_net"``, ``"quantize"``).
        label: how a report names the thing explained.
        on_conflict: what :meth:`~torchrl_a2.analysis.MooreMachine.from_rollouts` does with a state
            recorded emitting two actions (``"raise"``: a deterministic source never does).
    """

    finite = False
    route = "machine_net"
    label = "policy"
    on_conflict = "raise"

    @property
    def policy(self):
        """The source as a TorchRL policy (the thing whose codes are recorded)."""
        raise NotImplementedError

    def record(self, where, episodes: int, seed: int, max_steps: int, path=None) -> tuple[TensorDict, TensorDict]:
        """``(codes [R, T], rollout [E, T])`` of ``episodes`` deterministic episodes from ``seed``
        (``R = E`` rows, or one row per factor of each episode); ``path``: where a source that
        streams its codes writes them (memory-mapped)."""
        raise NotImplementedError

    def machine_policy(self, reduced):
        """``reduced`` run alone as a TorchRL policy writing the env action and ``machine_fallback``."""
        raise NotImplementedError

    def action_match(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """Per action entry: whether two env actions are the same choice (``bool [..., k]``)."""
        raise NotImplementedError

    def fidelity(self, reduced, policy, where, episodes: int, seed: int, max_steps: int) -> dict:
        """:meth:`machine_policy` on ``episodes`` held-out episodes of ``seed`` beside ``policy``
        (:func:`~torchrl_a2.explain.machine_fidelity`)."""
        from .fidelity import machine_fidelity

        return machine_fidelity(self.machine_policy(reduced), policy, where, self.action_match,
                                getattr(self, "action_key", "action"), episodes, seed, max_steps)

    def describe(self, code) -> str:
        raise NotImplementedError

    def query(self, states: np.ndarray, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(next state codes [N, M, k], action codes of the next states [N, M, a])`` of recorded
        state codes ``[N, k + 1]`` (the last unit 1 for the initial state) and observation codes ``[M, w]``."""
        raise NotImplementedError

    def save(self, path) -> None:
        """The source's weights, as a checkpoint of its kind (:func:`torchrl_a2.core.checkpoint.load` reads it)."""
        raise NotImplementedError


def per_distinct_row(fn, rows: torch.Tensor) -> torch.Tensor:
    """``fn(rows)`` for ternary ``rows [..., k]``, computed once per distinct row and copied to its
    repeats: the completion's next states repeat (2.1 million pairs reach 2,700 states of the
    shipped hybrid machine), and each row's answer is its own."""
    k = rows.shape[-1]
    flat = rows.reshape(-1, k)
    if k > 39 or len(flat) == 0:  # base-3 keys of more units overflow an int64
        out = fn(flat)
    else:
        keys = ((flat.to(torch.int64) + 1) * 3 ** torch.arange(k, dtype=torch.int64)).sum(-1)
        uniq, inverse = torch.unique(keys, return_inverse=True)
        first = torch.full((len(uniq),), len(flat), dtype=torch.int64).scatter_reduce(
            0, inverse, torch.arange(len(flat)), "amin")
        out = fn(flat[first])[inverse]
    return out.reshape(*rows.shape[:-1], *out.shape[1:])


class MachineNetSource(CodeSource):
    """A :class:`~torchrl_a2.modules.MooreMachineNet` as a code source (its codes are finite).

    Its recorded ``hidden_code`` has one extra unit, 1 only for the initial (all-zero) state, which
    emits no action: the state before an episode's first step is a state of its own.
    """

    finite = True
    label = "Moore machine network"

    def __init__(self, net: MooreMachineNet, observation_key: str = "observation", action_key="action",
                 observation_names=None):
        self.net, self.observation_key, self.action_key = net.eval(), observation_key, action_key
        self.observation_names = observation_names

    @property
    def policy(self):
        return self.net.policy(self.observation_key, self.action_key)

    def module(self):
        return self.policy

    def record(self, where, episodes: int, seed: int, max_steps: int, path=None) -> tuple[TensorDict, TensorDict]:
        return record_codes(self.policy, where, episodes, seed, max_steps, self.action_key)

    def machine_policy(self, reduced):
        """The reduced machine as a TorchRL policy: it reads the env's observation, codes it with the
        net's observation code, and writes the env action of its state's action code."""
        from .machine_policy import MachinePolicy, MachinePolicyKeys

        return MachinePolicy(reduced, self.code_observation, self.action_of, observation_decoder=self.decode_observation,
                             observation_width=self.net.observation_size,
                             keys=MachinePolicyKeys(observation=self.observation_key, action=self.action_key))

    def action_match(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        from .fidelity import same_level
        return same_level(self.net.actions)(a, b)

    def code_observation(self, observation: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.net.oq.encode(observation.to(torch.float32))

    def decode_observation(self, code) -> torch.Tensor:
        with torch.no_grad():
            return self.net.oq.decode(torch.as_tensor(code, dtype=torch.float32))

    def action_of(self, action_code) -> torch.Tensor:
        code = torch.as_tensor(action_code, dtype=torch.float32)
        return self.net.actions.value(self.net.actions.index_of_code(code))

    def describe(self, code) -> str:
        """The observation a code stands for (its decoded value), entry by entry."""
        value = self.decode_observation(code).reshape(-1).tolist()
        names = self.observation_names or [f"o{i}" for i in range(len(value))]
        return ", ".join(f"{n}={v:.3g}" for n, v in zip(names, value))

    def query(self, states: np.ndarray, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = torch.as_tensor(states, dtype=torch.float32)[:, :-1]  # the initial state is the zero state
        c = torch.as_tensor(codes, dtype=torch.float32)
        n, m = len(s), len(c)
        with torch.no_grad():
            decoded = self.net.oq.decode(c)
            nxt = ternary_round(torch.tanh(self.net.f(torch.cat([decoded.unsqueeze(0).expand(n, m, -1),
                                                                 s.unsqueeze(1).expand(n, m, -1)], -1))))
            action = self.net.actions.code(per_distinct_row(self.net.action_index, nxt))
        return nxt.numpy().astype(np.int8), action.numpy().astype(np.int8)

    def save(self, path) -> None:
        from torchrl_a2.modules.moore_net import save_moore_machine_net
        save_moore_machine_net(path, self.net)
