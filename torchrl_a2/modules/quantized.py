"""The quantized DOB-net: a DOB-net with its observation, action and hidden-state quantizers."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.modules import set_recurrent_mode

from torchrl_a2.core.checkpoint import build_module, check_config_fields, load_checkpoint, probe_module, save_checkpoint
from torchrl_a2.core.devices import module_device, resolve_device
from torchrl_a2.modules.graph import insert_quantizers
from torchrl_a2.modules import DOBNet, DOBNetConfig
from torchrl_a2.modules.quantization import Quantizer

__all__ = ["QuantizedDOBNet", "QuantizedDOBNetConfig", "save_quantized", "load_quantized"]


@dataclass(frozen=True)
class QuantizedDOBNetConfig:
    """The DOB-net config plus each quantizer's config (``None``: not inserted)."""

    net: dict
    observation: dict | None = None
    action: dict | None = None
    hidden: dict | None = None

    def to_dict(self) -> dict:
        return {"net": self.net, "observation": self.observation, "action": self.action, "hidden": self.hidden}


class QuantizedDOBNet(nn.Module):
    """A DOB-net with OQ (on ``observation``), AQ (on ``action_mean``) and HQ (inside the GRU).

    ``policy``/``actor`` are the DOB-net's with the quantizers inserted by
    :func:`~torchrl_a2.modules.graph.insert_quantizers` (parameters shared); ``step`` and
    ``observe_sequence`` run that same policy on tensors (straight-through gradients), for the
    recipes that finetune by imitation or through the dynamics.

    Examples:
        >>> from torchrl_a2.modules import DOBNetConfig, action_quantizer, observation_quantizer
        >>> net = DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,)))
        >>> q = QuantizedDOBNet(net, observation_quantizer(seed=0), action_quantizer(seed=0))
        >>> sorted(k for k in q.policy.out_keys if str(k).endswith("_code"))
        ['action_code', 'observation_code']
    """

    def __init__(self, net: DOBNet, observation: Quantizer | None = None, action: Quantizer | None = None,
                 hidden: Quantizer | None = None):
        super().__init__()
        self.net, self.oq, self.aq, self.hq = net, observation, action, hidden

    @property
    def config(self) -> QuantizedDOBNetConfig:
        cfg = lambda q: None if q is None else q.to_config()  # noqa: E731
        return QuantizedDOBNetConfig(self.net.config.to_dict(), cfg(self.oq), cfg(self.aq), cfg(self.hq))

    def with_hidden(self, hidden: Quantizer | None) -> "QuantizedDOBNet":
        """The same net and OQ/AQ with another HQ (parameters shared)."""
        return QuantizedDOBNet(self.net, self.oq, self.aq, hidden)

    @property
    def policy(self):
        return insert_quantizers(self.net.policy, observation=self.oq, action=self.aq, hidden=self.hq)

    @property
    def actor(self):
        return insert_quantizers(self.net.actor, observation=self.oq, action=self.aq, hidden=self.hq)

    @property
    def critic(self):
        return self.net.critic

    def _graph(self):
        """:attr:`policy`, built once per set of quantizers (the tensor API runs it every step)."""
        key = (id(self.oq), id(self.aq), id(self.hq))
        cached = self.__dict__.get("_graph_cache")
        if cached is None or cached[0] != key:
            cached = (key, self.policy)
            self.__dict__["_graph_cache"] = cached
        return cached[1]

    def _inputs(self, observation: torch.Tensor, prev_action: torch.Tensor, state: torch.Tensor | None,
                batch_dims: int) -> TensorDict:
        batch = observation.shape[:batch_dims]
        is_init = torch.zeros(*batch, 1, dtype=torch.bool, device=observation.device)
        if state is None:  # the episode starts here: every row of one step, column 0 of a sequence
            is_init[(slice(None), 0) if batch_dims == 2 else slice(None)] = True
            layers = self.net.observer.gru.num_layers
            state = observation.new_zeros(*batch, layers, self.net.config.hidden_size)
        return TensorDict(observation=observation, prev_action=prev_action, recurrent_state=state, is_init=is_init,
                          batch_size=batch)

    def step(self, observation: torch.Tensor, prev_action: torch.Tensor, state: torch.Tensor | None):
        """One policy step on tensors: ``(action [B, 3], state [B, 1, H])``; ``state`` None at t = 0.

        It runs :attr:`policy` itself (the TensorDict graph that rollouts, evaluation and extraction
        run), so the training recipes and the analysis see one quantized step; gradients pass
        straight through the quantizers.
        """
        td = self._graph()(self._inputs(observation, prev_action, state, 1))
        return td["action"], td["next", "recurrent_state"]

    def observe_sequence(self, observation: torch.Tensor, prev_action: torch.Tensor) -> torch.Tensor:
        """GRU features ``[B, T, H]`` over ``[B, T]`` inputs from the zero state, OQ and HQ applied.

        :attr:`policy` in recurrent mode: with HQ the recurrence is unrolled step by step (the
        quantized state is what the next step receives); without it the GRU runs over the whole
        sequence at once.
        """
        state = None
        td = self._inputs(observation, prev_action, state, 2)
        with set_recurrent_mode(True):
            td = self._graph()(td)
        return td[self.net.observer.out_keys[0]]

    def act(self, features: torch.Tensor, quantize: bool = True) -> torch.Tensor:
        """The head's action on ``features``, through AQ when ``quantize`` (and AQ is inserted)."""
        action = self.net.act(features)
        return action if self.aq is None or not quantize else self.aq(action)[0]

    def initial_hidden_code(self, batch: int = 1) -> torch.Tensor | None:
        """HQ's code of the all-zero state every episode starts from (None without HQ)."""
        if self.hq is None:
            return None
        with torch.no_grad():
            return self.hq.encode(torch.zeros(batch, self.hq.in_features, device=module_device(self.hq)))


def save_quantized(path, qnet: QuantizedDOBNet, **extra) -> None:
    """Saves the quantized DOB-net (weights of the net and every quantizer, with their configs)."""
    save_checkpoint(path, "quantized_dobnet", qnet.config.to_dict(), {"state_dict": qnet.state_dict()}, **extra)


def load_quantized(path, device=None) -> tuple[QuantizedDOBNet, dict]:
    """Loads :func:`save_quantized`'s file: ``(qnet, payload)`` with the net on ``device`` (``cpu``,
    ``auto``, ``cuda[:N]``), refusing other kinds or shapes."""
    device = resolve_device(device)
    payload = load_checkpoint(path, "quantized_dobnet")
    cfg = payload["config"]
    check_config_fields(path, "config.net", cfg["net"], DOBNetConfig)  # a wrong value named before anything is built
    quantizer = lambda c: None if c is None else Quantizer.from_config(c)  # noqa: E731
    for role in ("observation", "action", "hidden"):  # each section's own error names it
        probe_module(path, lambda: quantizer(cfg.get(role)), f"config.{role}")

    def build():
        return QuantizedDOBNet(DOBNet(DOBNetConfig(**cfg["net"])), quantizer(cfg.get("observation")),
                               quantizer(cfg.get("action")), quantizer(cfg.get("hidden")))
    qnet = build_module(path, build, payload["state_dict"], "config.net",
                        {"oq.": "config.observation", "aq.": "config.action", "hq.": "config.hidden"})
    return qnet.to(device), payload
