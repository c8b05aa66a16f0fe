"""A Moore machine network for any env: a recurrent policy whose observation, state and action are codes.

Per step, for an observation vector ``o_t``:

* observation code ``c_t = OQ(o_t)`` (a fitted :class:`~torchrl_a2.modules.BalancedTernaryQuantizer`,
  or any :class:`~torchrl_a2.modules.Quantizer` of the observation's width);
* state ``s_t = round(tanh(f(OQ.decode(c_t), s_{t-1})))``: ``state_units`` ternary units from the
  all-zero state, so ``s_t`` is a function of ``(s_{t-1}, c_t)``;
* action ``a_t``: per action entry, the arg-max of ``g(s_t)`` over that entry's choices
  (:class:`ActionLevels`: the env's discrete actions, or evenly spaced levels of a bounded Box).

Every code is the net's own, so the Moore machine recorded from it *is* the net wherever its (state,
code) pairs were recorded, and, its codes being finite, the net can be asked for any other pair
(:meth:`MooreMachineNet.transition`). Rounding passes gradients straight through, so it trains by
backpropagation (:func:`~torchrl_a2.explain.imitate_policy`). The platform's per-axis net
(:class:`~torchrl_a2.modules.AxisMooreNet`) is the factorized case of the same idea.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.envs import TensorDictPrimer

from torchrl_a2.keys import ACTION_CODE, HIDDEN_CODE, OBSERVATION_CODE
from torchrl_a2.modules.quantization import Quantizer, _mlp, ternary_round

__all__ = ["ActionLevels", "MooreMachineNetConfig", "MooreMachineNet", "MooreMachineNetPolicy", "KIND",
           "save_moore_machine_net", "load_moore_machine_net"]


def _balanced_ternary(index: torch.Tensor, digits: int) -> torch.Tensor:
    """Balanced-ternary digits ``[..., digits]`` of non-negative ints ``[...]`` (offset by ``(3^d-1)/2``)."""
    place = 3.0 ** torch.arange(digits - 1, -1, -1, device=index.device)
    x = index.to(torch.float64).unsqueeze(-1)
    return (torch.floor(x / place) - 3 * torch.floor(x / (3 * place)) - 1).to(torch.float32)


class ActionLevels:
    """The finite actions a machine network chooses among, in the env's own terms.

    ``kind``: ``"one_hot"`` (a one-hot discrete action of ``n`` entries), ``"categorical"`` (an int
    action in ``0..n-1``) or ``"box"`` (a float vector; each entry takes one of ``levels`` evenly
    spaced values in ``[low, high]``). Each entry's choice is coded in balanced ternary
    (:meth:`code`); :meth:`value` is the env action of choices, :meth:`index_of` the nearest choices
    of env actions (a teacher's labels).

    Examples:
        >>> box = ActionLevels.box(low=[-2.0], high=[2.0], levels=5)
        >>> box.value(torch.tensor([[0], [4]])).tolist(), box.index_of(torch.tensor([[0.9]])).tolist()
        ([[-2.0], [2.0]], [[3]])
        >>> ActionLevels("one_hot", n=3).value(torch.tensor([[2]])).tolist()
        [[0.0, 0.0, 1.0]]
    """

    def __init__(self, kind: str, n: int | None = None, low=None, high=None, levels: int | None = None):
        if kind not in ("one_hot", "categorical", "box"):
            raise ValueError(f"ActionLevels kind must be 'one_hot', 'categorical' or 'box', got {kind!r}")
        self.kind = kind
        if kind == "box":
            low, high = torch.as_tensor(low, dtype=torch.float32).reshape(-1), torch.as_tensor(high, dtype=torch.float32).reshape(-1)
            if low.shape != high.shape or not bool(torch.isfinite(low).all() and torch.isfinite(high).all()) \
                    or not bool((high > low).all()):
                raise ValueError(f"a box action needs finite low < high of one shape, got {low.tolist()} and {high.tolist()}")
            if isinstance(levels, bool) or not isinstance(levels, int) or levels < 2:
                raise ValueError(f"levels must be an int >= 2, got {levels!r}")
            self.low, self.high, self.n_choices, self.entries = low, high, levels, len(low)
        else:
            if isinstance(n, bool) or not isinstance(n, int) or n < 2:
                raise ValueError(f"a discrete action needs n >= 2 choices, got {n!r}")
            self.low = self.high = None
            self.n_choices, self.entries = n, 1
        self.digits = max(1, math.ceil(math.log(self.n_choices, 3) - 1e-9))

    @classmethod
    def box(cls, low, high, levels: int = 9) -> "ActionLevels":
        return cls("box", low=low, high=high, levels=levels)

    @property
    def code_width(self) -> int:
        return self.entries * self.digits

    def to_config(self) -> dict:
        if self.kind == "box":
            return {"kind": "box", "low": self.low.tolist(), "high": self.high.tolist(), "levels": self.n_choices}
        return {"kind": self.kind, "n": self.n_choices}

    @classmethod
    def from_config(cls, config: dict) -> "ActionLevels":
        return cls(**config)

    def grid(self) -> torch.Tensor:
        """The box's levels ``[entries, levels]``."""
        t = torch.linspace(0.0, 1.0, self.n_choices)
        return self.low.unsqueeze(-1) + (self.high - self.low).unsqueeze(-1) * t

    def code(self, index: torch.Tensor) -> torch.Tensor:
        """Ternary code ``[..., code_width]`` of choices ``[..., entries]``."""
        return _balanced_ternary(index, self.digits).flatten(-2)

    def index_of_code(self, code: torch.Tensor) -> torch.Tensor:
        """Choices ``[..., entries]`` of codes ``[..., code_width]``."""
        place = 3 ** torch.arange(self.digits - 1, -1, -1, device=code.device)
        digits = code.reshape(*code.shape[:-1], self.entries, self.digits).round().long() + 1
        return (digits * place).sum(-1).clamp(0, self.n_choices - 1)

    def value(self, index: torch.Tensor) -> torch.Tensor:
        """The env action of choices ``[..., entries]``."""
        index = index.long()
        if self.kind == "one_hot":
            return nn.functional.one_hot(index[..., 0], self.n_choices).to(torch.float32)
        if self.kind == "categorical":
            return index[..., 0]
        grid = self.grid().to(index.device)
        return torch.gather(grid.expand(*index.shape[:-1], *grid.shape), -1, index.unsqueeze(-1)).squeeze(-1)

    def index_of(self, action: torch.Tensor) -> torch.Tensor:
        """The choices ``[..., entries]`` nearest to env actions (one-hot: the arg-max)."""
        if self.kind == "one_hot":
            return action.argmax(-1, keepdim=True)
        if self.kind == "categorical":
            return action.long().reshape(*action.shape[:action.dim() - (action.dim() > 0 and action.shape[-1] == 1)], 1)
        grid = self.grid().to(action.device)
        return (action.unsqueeze(-1) - grid).abs().argmin(-1)


@dataclass(frozen=True)
class MooreMachineNetConfig:
    """Shape of a :class:`MooreMachineNet`.

    Args:
        state_units: ternary units of the state (``3 ** state_units`` states at most).
        cells: hidden widths of the transition ``f``.
        action_cells: hidden widths of the action head ``g``.
    """

    state_units: int = 8
    cells: tuple[int, ...] = (64, 64)
    action_cells: tuple[int, ...] = (32,)

    def __post_init__(self):
        if isinstance(self.state_units, bool) or not isinstance(self.state_units, int) or self.state_units < 1:
            raise ValueError(f"state_units must be a positive int, got {self.state_units!r}")
        for name in ("cells", "action_cells"):
            cells = tuple(getattr(self, name))
            if any(isinstance(c, bool) or not isinstance(c, int) or c < 1 for c in cells):
                raise ValueError(f"{name} must be positive ints, got {cells!r}")
            object.__setattr__(self, name, cells)

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


class MooreMachineNet(nn.Module):
    """A Moore machine network over an env's observation vector (see the module's docstring).

    Args:
        observation_quantizer: OQ of the observation vector.
        actions: the choices it acts with.
        config: its shape.

    Examples:
        >>> from torchrl_a2.modules import BalancedTernaryQuantizer
        >>> oq = BalancedTernaryQuantizer.fit(torch.randn(200, 3), code_width=6, role="observation")
        >>> torch.manual_seed(0) and None
        >>> net = MooreMachineNet(oq, ActionLevels("one_hot", n=2), MooreMachineNetConfig(4, (16,), (8,)))
        >>> index, state, code = net.step(torch.zeros(5, 3), None)
        >>> index.shape, state.shape, code.shape
        (torch.Size([5, 1]), torch.Size([5, 4]), torch.Size([5, 6]))
        >>> bool((net.transition(state, code) == state).all())  # the step is a function of (state, code)
        True
    """

    def __init__(self, observation_quantizer: Quantizer, actions: ActionLevels,
                 config: MooreMachineNetConfig | None = None):
        super().__init__()
        if not isinstance(observation_quantizer, Quantizer):
            raise TypeError(f"observation_quantizer must be a Quantizer, got {type(observation_quantizer).__name__}")
        self.config = config if config is not None else MooreMachineNetConfig()
        self.oq, self.actions = observation_quantizer, actions
        k = self.config.state_units
        self.f = nn.Sequential(*_mlp([observation_quantizer.in_features + k, *self.config.cells, k]))
        self.g = nn.Sequential(*_mlp([k, *self.config.action_cells, actions.entries * actions.n_choices]))

    @property
    def state_units(self) -> int:
        return self.config.state_units

    @property
    def observation_size(self) -> int:
        return self.oq.in_features

    def logits(self, state: torch.Tensor) -> torch.Tensor:
        """Scores ``[..., entries, choices]`` of the actions a state emits."""
        return self.g(state).reshape(*state.shape[:-1], self.actions.entries, self.actions.n_choices)

    #: How far the state is rounded: 1 (the default, and always outside training) is the machine;
    #: imitation anneals it from 0 (a plain recurrent net) to 1, which trains far more reliably.
    rounding = 1.0

    def next_state(self, decoded: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        c = torch.tanh(self.f(torch.cat([decoded, state], -1)))
        return c + self.rounding * (ternary_round(c) - c).detach()  # straight through the rounding

    def transition(self, state: torch.Tensor, code: torch.Tensor) -> torch.Tensor:
        """The state after ``state [..., k]`` reads observation code ``code [..., width]``."""
        c = torch.tanh(self.f(torch.cat([self.oq.decode(code.to(torch.float32)), state.to(torch.float32)], -1)))
        return ternary_round(c).detach()

    def action_index(self, state: torch.Tensor) -> torch.Tensor:
        """The choices ``[..., entries]`` a state emits."""
        return self.logits(state).argmax(-1)

    def advance(self, observation: torch.Tensor, state: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(new state [B, k], observation code [B, w])`` after a batch reads ``observation [B, n]``;
        ``state`` None is the all-zero initial state."""
        if observation.dim() != 2 or observation.shape[-1] != self.observation_size:
            raise ValueError(f"MooreMachineNet.step reads observations [B, {self.observation_size}], "
                             f"got {list(observation.shape)}")
        if bool(torch.isnan(observation).any()):
            raise ValueError("MooreMachineNet: the observation holds NaN")
        if state is None:
            state = observation.new_zeros(observation.shape[0], self.state_units)
        decoded, code = self.oq(observation)
        return self.next_state(decoded, state), code

    def step(self, observation: torch.Tensor, state: torch.Tensor | None):
        """One step of a batch: ``(action choices [B, entries], new state [B, k], observation code [B, w])``;
        ``state`` None is the all-zero initial state."""
        new_state, code = self.advance(observation, state)
        return self.action_index(new_state), new_state, code

    def policy(self, observation_key="observation", action_key="action") -> "MooreMachineNetPolicy":
        """The net as a TorchRL policy."""
        return MooreMachineNetPolicy(self, observation_key, action_key)


class MooreMachineNetPolicy(TensorDictModuleBase):
    """A :class:`MooreMachineNet` as a TorchRL policy, one step per call.

    Reads the observation, ``is_init`` and the state ``("moore_net", "state")`` ``[*B, k]``; writes
    the env action, ``observation_code``, ``hidden_code``, ``action_code``, ``action_choice`` and
    ``("next", "moore_net", "state")``. Declare the state with :meth:`make_tensordict_primer`.
    """

    state_key = ("moore_net", "state")

    def __init__(self, net: MooreMachineNet, observation_key="observation", action_key="action"):
        super().__init__()
        self.net, self.observation_key, self.action_key = net, observation_key, action_key
        self.in_keys = [observation_key, "is_init", self.state_key]
        self.out_keys = [action_key, OBSERVATION_CODE, HIDDEN_CODE, ACTION_CODE, "action_choice",
                         ("next", *self.state_key)]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.observation_key)
        batch = obs.shape[:-1]
        flat = obs.reshape(-1, obs.shape[-1]).to(torch.float32)
        state = tensordict.get(self.state_key, None)
        if state is not None:
            state = state.reshape(-1, self.net.state_units)
            is_init = tensordict.get("is_init", None)
            if is_init is not None:  # a new episode starts from the all-zero state
                state = torch.where(is_init.reshape(-1, 1), torch.zeros_like(state), state)
        index, new_state, code = self.net.step(flat, state)
        action = self.net.actions.value(index)
        tensordict.set(self.action_key, action.reshape(batch + action.shape[1:]))
        tensordict.set(OBSERVATION_CODE, code.reshape(*batch, -1))
        tensordict.set(HIDDEN_CODE, new_state.detach().reshape(*batch, -1))
        tensordict.set(ACTION_CODE, self.net.actions.code(index).reshape(*batch, -1))
        tensordict.set("action_choice", index.reshape(*batch, -1))
        tensordict.set(("next", *self.state_key), new_state.reshape(*batch, -1))
        return tensordict

    def make_tensordict_primer(self) -> TensorDictPrimer:
        return TensorDictPrimer(Composite({self.state_key: Unbounded(shape=(self.net.state_units,))}),
                                reset_key="_reset", expand_specs=True)


#: The checkpoint kind of a :class:`MooreMachineNet` (an explanation's ``source.pt``).
KIND = "moore_machine_net"


def save_moore_machine_net(path, net: MooreMachineNet, **extra) -> None:
    """Writes ``net`` (its config, its quantizer's and action levels', its weights) atomically."""
    from torchrl_a2.core.checkpoint import save_checkpoint

    save_checkpoint(path, KIND, {"net": net.config.to_dict(), "observation": net.oq.to_config(),
                                 "actions": net.actions.to_config()}, {"state_dict": net.state_dict()}, **extra)


def load_moore_machine_net(path, device=None) -> tuple[MooreMachineNet, dict]:
    """``(net, payload)`` of :func:`save_moore_machine_net`'s file (weights only: no code runs)."""
    from torchrl_a2.core.checkpoint import load_checkpoint
    from torchrl_a2.errors import ArtifactError

    payload = load_checkpoint(path, KIND)
    cfg = payload["config"]
    try:
        net = MooreMachineNet(Quantizer.from_config(cfg["observation"]), ActionLevels.from_config(cfg["actions"]),
                              MooreMachineNetConfig(**cfg["net"]))
        net.load_state_dict(payload["state_dict"])
    except (TypeError, KeyError, RuntimeError, ValueError) as err:
        raise ArtifactError(f"{path}: the weights do not match their config: {err}") from err
    if device is not None:
        from torchrl_a2.core.devices import resolve_device
        net = net.to(resolve_device(device))
    return net, payload
