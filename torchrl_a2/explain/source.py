"""Where an explanation's codes come from: the small protocol every route implements.

A *code source* is the thing whose Moore machine is extracted. It can

* :meth:`CodeSource.record` its codes closed-loop in an env: the ``[E, T]`` TensorDict that
  :meth:`~torchrl_a2.analysis.MooreMachine.from_rollouts` reads;
* :meth:`CodeSource.code_observation`: the observation code it would read, so the extracted
  machine can run alone in the env; :meth:`CodeSource.action_of`: the env action of an action code;
* :meth:`CodeSource.describe` a code in the env's own terms, for labels;
* when its codes are finite, :meth:`CodeSource.query` its next state for any (state, observation
  code) pair, so its machine can be made complete (:func:`~torchrl_a2.explain.complete_machine`).

:class:`MachineNetSource` is the source of the ``machine_net`` route: a
:class:`~torchrl_a2.modules.MooreMachineNet`.
"""
from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_a2.keys import ACTION_CODE, HIDDEN_CODE, OBSERVATION_CODE
from torchrl_a2.modules.moore_net import MooreMachineNet
from torchrl_a2.modules.quantization import ternary_round

from .envs import policy_env, rollout_episodes

__all__ = ["CodeSource", "MachineNetSource", "AxisMachineSource"]


class CodeSource:
    """The protocol (see the module's docstring); subclasses implement every method."""

    finite = False

    def record(self, env, episodes: int, seed: int, max_steps: int) -> tuple[TensorDict, TensorDict]:
        """``(codes [E, T], rollout [E, T])`` of ``episodes`` deterministic episodes from ``seed``."""
        raise NotImplementedError

    def code_observation(self, observation: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def decode_observation(self, code) -> torch.Tensor:
        raise NotImplementedError

    def action_of(self, action_code) -> torch.Tensor:
        raise NotImplementedError

    def describe(self, code) -> str:
        raise NotImplementedError

    def query(self, states: np.ndarray, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(next state codes [N, M, k], action codes of the next states [N, M, a])`` of recorded
        state codes ``[N, k + 1]`` (the last unit 1 for the initial state) and observation codes ``[M, w]``."""
        raise NotImplementedError


class MachineNetSource(CodeSource):
    """A :class:`~torchrl_a2.modules.MooreMachineNet` as a code source (its codes are finite).

    Its recorded ``hidden_code`` has one extra unit, 1 only for the initial (all-zero) state, which
    emits no action: the state before an episode's first step is a state of its own.
    """

    finite = True

    def __init__(self, net: MooreMachineNet, observation_key: str = "observation", action_key="action",
                 observation_names=None):
        self.net, self.observation_key, self.action_key = net.eval(), observation_key, action_key
        self.observation_names = observation_names

    def module(self):
        return self.net.policy(self.observation_key, self.action_key)

    def record(self, env, episodes: int, seed: int, max_steps: int) -> tuple[TensorDict, TensorDict]:
        module = self.module()
        td = rollout_episodes(policy_env(env, module), module, episodes, seed, max_steps)
        e, t = td.shape
        hidden = td[HIDDEN_CODE].to(torch.float32)
        k = self.net.state_units
        initial = torch.cat([torch.zeros(e, t, k), torch.ones(e, t, 1)], -1)
        codes = TensorDict(observation_code=td[OBSERVATION_CODE].to(torch.float32),
                           hidden_code=torch.cat([hidden, torch.zeros(e, t, 1)], -1),
                           action_code=td[ACTION_CODE].to(torch.float32), mask=td["valid"],
                           initial_hidden_code=initial, batch_size=[e, t])
        return codes, td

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
            action = self.net.actions.code(self.net.action_index(nxt))
        return nxt.numpy().astype(np.int8), action.numpy().astype(np.int8)


class AxisMachineSource(CodeSource):
    """The per-axis :class:`~torchrl_a2.modules.AxisMooreNet` as a finite-code source, for completing
    its machine: a state's next state on an observation code reads the previous action, which is
    the level the state emits (the zero action for the initial state, flagged by its extra unit)."""

    finite = True

    def __init__(self, net):
        self.net = net.eval()

    def query(self, states: np.ndarray, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        net = self.net
        initial = torch.as_tensor(states[:, -1] == 1)
        s = torch.as_tensor(states, dtype=torch.float32)[:, :-1]
        c = torch.as_tensor(codes, dtype=torch.float32)
        n, m = len(s), len(c)
        with torch.no_grad():
            level = net.config.bound * torch.tanh(net.head(s)).squeeze(-1)
            steps = len(net.action_levels) - 1
            index = torch.round((level + net.config.bound) / (2 * net.config.bound) * steps)
            prev = index / steps * 2 * net.config.bound - net.config.bound
            prev = torch.where(initial, torch.zeros_like(prev), prev)  # the initial state: the zero action
            decoded = net.oq.decode(c)
            inputs = torch.cat([decoded.unsqueeze(0).expand(n, m, -1),
                                (prev / net.config.bound).reshape(n, 1, 1).expand(n, m, 1),
                                s.unsqueeze(1).expand(n, m, -1)], -1)
            nxt = ternary_round(torch.tanh(net.transition(inputs)))
            a = net.config.bound * torch.tanh(net.head(nxt)).squeeze(-1)
            a_index = torch.round((a + net.config.bound) / (2 * net.config.bound) * steps)
        return nxt.numpy().astype(np.int8), net.action_code(a_index).numpy().astype(np.int8)
