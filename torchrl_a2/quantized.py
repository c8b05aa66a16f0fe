"""The quantized DOB-net: a DOB-net with its observation, action and hidden-state quantizers."""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from torchrl_a2.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from torchrl_a2.graph import insert_quantizers
from torchrl_a2.modules import DOBNet, DOBNetConfig
from torchrl_a2.modules.quantization import QBN

__all__ = ["QuantizedDOBNet", "QuantizedDOBNetConfig", "save_quantized", "load_quantized"]


@dataclass(frozen=True)
class QuantizedDOBNetConfig:
    """The DOB-net config plus each quantizer's config (``None``: not inserted)."""

    net: dict
    observation: dict | None = None
    action: dict | None = None
    hidden: dict | None = None
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"net": self.net, "observation": self.observation, "action": self.action, "hidden": self.hidden}


class QuantizedDOBNet(nn.Module):
    """A DOB-net with OQ (on ``observation``), AQ (on ``action_mean``) and HQ (inside the GRU).

    ``policy``/``actor`` are the DOB-net's with the quantizers inserted by
    :func:`~torchrl_a2.graph.insert_quantizers` (parameters shared); ``step`` is the same computation
    on tensors (straight-through gradients), used to finetune through the dynamics.

    Examples:
        >>> from torchrl_a2.modules import DOBNetConfig, action_quantizer, observation_quantizer
        >>> net = DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,)))
        >>> q = QuantizedDOBNet(net, observation_quantizer(seed=0), action_quantizer(seed=0))
        >>> sorted(k for k in q.policy.out_keys if str(k).endswith("_code"))
        ['action_code', 'observation_code']
    """

    def __init__(self, net: DOBNet, observation: QBN | None = None, action: QBN | None = None,
                 hidden: QBN | None = None):
        super().__init__()
        self.net, self.oq, self.aq, self.hq = net, observation, action, hidden

    @property
    def config(self) -> QuantizedDOBNetConfig:
        cfg = lambda q: None if q is None else q.to_config()  # noqa: E731
        return QuantizedDOBNetConfig(self.net.config.to_dict(), cfg(self.oq), cfg(self.aq), cfg(self.hq))

    def with_hidden(self, hidden: QBN | None) -> "QuantizedDOBNet":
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

    def step(self, observation: torch.Tensor, prev_action: torch.Tensor, state: torch.Tensor | None,
             record: list | None = None):
        """One policy step on tensors: ``(action [B, 3], state [B, 1, H])``; ``state`` None at t = 0.

        ``record``, when given, receives the GRU state before HQ (``[B, L * H]``): the data HQ learns.
        """
        obs = observation if self.oq is None else self.oq(observation)[0]
        x = self.net.input_module.module(obs, prev_action)
        raw, h = self._recur(x.unsqueeze(1), state)
        if record is not None:
            record.append(raw.flatten(-2).detach())
        action = self.net.act(h[:, -1])
        if self.aq is not None:
            action = self.aq(action)[0]
        return action, h

    def _recur(self, x: torch.Tensor, state: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """One GRU step on ``x`` [B, 1, in]: the state before HQ and the one passed on, both [B, L, H]."""
        h0 = None if state is None else state.transpose(0, 1).contiguous()
        _, hn = self.net.observer.gru(x, h0)
        raw = hn.transpose(0, 1)
        if self.hq is None:
            return raw, raw
        return raw, self.hq(raw.flatten(-2))[0].unflatten(-1, raw.shape[-2:])

    def observe_sequence(self, observation: torch.Tensor, prev_action: torch.Tensor) -> torch.Tensor:
        """GRU features ``[B, T, H]`` over ``[B, T]`` inputs from the zero state, OQ and HQ applied.

        With HQ the recurrence is unrolled step by step (the quantized state is what the next step
        receives); without it the GRU runs over the whole sequence at once.
        """
        obs = observation if self.oq is None else self.oq(observation)[0]
        if self.hq is None:
            return self.net.observe_sequence(obs, prev_action)[0]
        x = self.net.input_module.module(obs, prev_action)
        h, out = None, []
        for t in range(x.shape[1]):
            _, h = self._recur(x[:, t:t + 1], h)
            out.append(h[:, -1])
        return torch.stack(out, 1)

    def act(self, features: torch.Tensor, quantize: bool = True) -> torch.Tensor:
        """The head's action on ``features``, through AQ when ``quantize`` (and AQ is inserted)."""
        action = self.net.act(features)
        return action if self.aq is None or not quantize else self.aq(action)[0]

    def initial_hidden_code(self, batch: int = 1) -> torch.Tensor | None:
        """HQ's code of the all-zero state every episode starts from (None without HQ)."""
        if self.hq is None:
            return None
        with torch.no_grad():
            return self.hq.encode(torch.zeros(batch, self.hq.in_features))


def save_quantized(path, qnet: QuantizedDOBNet, **extra) -> None:
    """Saves the quantized DOB-net (weights of the net and every quantizer, with their configs)."""
    save_checkpoint(path, "quantized_dobnet", qnet.config.to_dict(), {"state_dict": qnet.state_dict()}, **extra)


def load_quantized(path) -> tuple[QuantizedDOBNet, dict]:
    """Loads :func:`save_quantized`'s file: ``(qnet, payload)``, refusing other kinds or shapes."""
    payload = load_checkpoint(path, "quantized_dobnet")
    cfg = payload["config"]
    try:
        net = DOBNet(DOBNetConfig(**cfg["net"]))
        build = lambda c: None if c is None else QBN.from_config(c)  # noqa: E731
        qnet = QuantizedDOBNet(net, build(cfg.get("observation")), build(cfg.get("action")), build(cfg.get("hidden")))
        qnet.load_state_dict(payload["state_dict"])
    except (TypeError, KeyError, RuntimeError, ValueError) as err:
        raise CheckpointError(f"{path}: the weights do not match the config stored with them: {err}") from err
    return qnet, payload
