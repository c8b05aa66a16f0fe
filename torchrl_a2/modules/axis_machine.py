"""A Moore machine network per axis: a recurrent policy whose observation, state and action are codes.

The platform's axes are decoupled (a diagonal mass, a disturbance drawn per axis), so one machine,
shared by the three axes, regulates each. Per axis and step, with ``o`` the axis's position and
velocity and ``a`` its previous action:

* observation code ``c_t = OQ(o_t)`` (a fitted :class:`~torchrl_a2.modules.BalancedTernaryQuantizer`
  or any :class:`~torchrl_a2.modules.Quantizer` of width 2);
* state ``s_t = round(tanh(f(OQ.decode(c_t), a_{t-1}, s_{t-1})))``, ``state_units`` ternary units
  from the all-zero state; the previous action is ``s_{t-1}``'s (the zero action before the first
  step, which the initial state emits), so on a platform of the net's saturation ``s_t`` is a
  function of ``(s_{t-1}, c_t)``;
* action ``a_t`` = ``bound * tanh(g(s_t))`` snapped to one of ``3 ** action_digits`` evenly spaced
  levels in ``[-bound, bound]``, its code the level's index in balanced ternary.

Every code is the net's own, with no autoencoder between the net and its machine: the Moore
machine recorded from it is the net wherever its (state, code) pairs were recorded. Rounding passes
gradients straight through, so the net trains by backpropagation
(:func:`~torchrl_a2.training.imitate_axis_machine`).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.envs import TensorDictPrimer

from torchrl_a2.keys import ACTION_CODE, HIDDEN_CODE, OBSERVATION_CODE
from torchrl_a2.modules.quantization import Quantizer, _mlp, ternary_round

__all__ = ["AxisMooreNetConfig", "AxisMooreNet", "AxisMooreNetPolicy", "save_axis_machine", "load_axis_machine"]


def _positive_int(name: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")


@dataclass(frozen=True)
class AxisMooreNetConfig:
    """Shape of an :class:`AxisMooreNet`.

    Args:
        state_units: ternary units of the per-axis state (``3 ** state_units`` states at most).
        action_digits: balanced-ternary digits of the action code (``3 ** action_digits`` levels).
        cells: hidden widths of the transition ``f``.
        action_cells: hidden widths of the action head ``g``.
        bound: the saturation; the levels span ``[-bound, bound]``.
    """

    state_units: int = 8
    action_digits: int = 2
    cells: tuple[int, ...] = (128, 128)
    action_cells: tuple[int, ...] = (64,)
    bound: float = 2.0

    def __post_init__(self):
        _positive_int("state_units", self.state_units)
        _positive_int("action_digits", self.action_digits)
        if self.action_digits > 4:
            raise ValueError(f"action_digits must be at most 4 (81 levels), got {self.action_digits}")
        for name in ("cells", "action_cells"):
            cells = tuple(getattr(self, name))
            for c in cells:
                _positive_int(f"{name} entries", c)
            object.__setattr__(self, name, cells)
        if isinstance(self.bound, bool) or not isinstance(self.bound, (int, float)) or not self.bound > 0:
            raise ValueError(f"bound must be a number > 0, got {self.bound!r}")

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


class AxisMooreNet(nn.Module):
    """A Moore machine network shared by the three axes (see the module's docstring).

    Args:
        observation_quantizer: OQ of one axis's ``[position, velocity]`` (``in_features`` 2).
        config: its shape.

    Examples:
        >>> from torchrl_a2.modules import BalancedTernaryQuantizer
        >>> oq = BalancedTernaryQuantizer.fit(torch.randn(500, 2), code_width=8, role="observation")
        >>> torch.manual_seed(0) and None
        >>> net = AxisMooreNet(oq, AxisMooreNetConfig(state_units=4, cells=(16,), action_cells=(8,)))
        >>> action, state, codes = net.step(torch.zeros(5, 6), torch.zeros(5, 3), None)
        >>> action.shape, state.shape, codes["observation_code"].shape, codes["action_code"].shape
        (torch.Size([5, 3]), torch.Size([5, 3, 4]), torch.Size([5, 3, 8]), torch.Size([5, 3, 2]))
        >>> net.action_levels.tolist()
        [-2.0, -1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5, 2.0]
    """

    def __init__(self, observation_quantizer: Quantizer, config: AxisMooreNetConfig | None = None):
        super().__init__()
        if not isinstance(observation_quantizer, Quantizer) or observation_quantizer.in_features != 2:
            raise ValueError("observation_quantizer must be a Quantizer of one axis's [position, velocity] "
                             f"(in_features 2), got {observation_quantizer!r}")
        self.config = config if config is not None else AxisMooreNetConfig()
        k = self.config.state_units
        self.oq = observation_quantizer
        self.transition = nn.Sequential(*_mlp([2 + 1 + k, *self.config.cells, k]))
        self.head = nn.Sequential(*_mlp([k, *self.config.action_cells, 1]))
        n = 3 ** self.config.action_digits
        self.register_buffer("action_levels", torch.linspace(-self.config.bound, self.config.bound, n))
        place = 3.0 ** torch.arange(self.config.action_digits - 1, -1, -1)
        self.register_buffer("_place", place, persistent=False)

    @property
    def state_units(self) -> int:
        return self.config.state_units

    @property
    def observation_code_width(self) -> int:
        return self.oq.code_width

    @property
    def action_code_width(self) -> int:
        return self.config.action_digits

    def initial_state(self, batch: int, device=None) -> torch.Tensor:
        """The all-zero state ``[batch, 3, state_units]`` every episode starts from."""
        return torch.zeros(batch, 3, self.state_units, device=device)

    def action_code(self, index: torch.Tensor) -> torch.Tensor:
        """Balanced-ternary code ``[..., action_digits]`` of level indices ``[...]``."""
        index = index.unsqueeze(-1)
        return torch.floor(index / self._place) - 3 * torch.floor(index / (3 * self._place)) - 1

    def decode_action(self, code: torch.Tensor) -> torch.Tensor:
        """The level ``[..., 1]`` of action codes ``[..., action_digits]``."""
        index = ((code.to(self._place.dtype) + 1) * self._place).sum(-1).round().long()
        return self.action_levels[index.clamp(0, len(self.action_levels) - 1)].unsqueeze(-1)

    def _check(self, observation: torch.Tensor, prev_action: torch.Tensor, state: torch.Tensor | None) -> None:
        b = observation.shape[0] if observation.dim() else 0
        if observation.dim() != 2 or observation.shape[-1] != 6 or tuple(prev_action.shape) != (b, 3):
            raise ValueError(f"AxisMooreNet.step reads 'observation' [B, 6] and 'prev_action' [B, 3], got "
                             f"{list(observation.shape)} and {list(prev_action.shape)}")
        if state is not None and tuple(state.shape) != (b, 3, self.state_units):
            raise ValueError(f"AxisMooreNet.step: the state must be [B, 3, {self.state_units}] = "
                             f"{[b, 3, self.state_units]}, got {list(state.shape)}")
        for key, value in (("observation", observation), ("prev_action", prev_action)):
            if bool(torch.isnan(value).any()):
                raise ValueError(f"AxisMooreNet: {key!r} of shape {list(value.shape)} holds NaN")

    def step(self, observation: torch.Tensor, prev_action: torch.Tensor, state: torch.Tensor | None):
        """One step for a batch: ``observation [B, 6]``, ``prev_action [B, 3]``, ``state [B, 3, k]``
        (None: the initial state). Returns ``(action [B, 3], state [B, 3, k], codes)``, ``codes``
        holding ``observation_code``, ``hidden_code`` (the new state) and ``action_code``, per axis."""
        self._check(observation, prev_action, state)
        b = observation.shape[0]
        state = self.initial_state(b, observation.device) if state is None else state
        axis_obs = torch.stack([observation[:, :3], observation[:, 3:]], -1).reshape(b * 3, 2)
        decoded, obs_code = self.oq(axis_obs)
        inputs = torch.cat([decoded, prev_action.reshape(b * 3, 1) / self.config.bound,
                            state.reshape(b * 3, -1)], -1)
        c = torch.tanh(self.transition(inputs))
        new_state = c + (ternary_round(c) - c).detach()  # straight through the rounding
        continuous = self.config.bound * torch.tanh(self.head(new_state)).squeeze(-1)
        steps = len(self.action_levels) - 1
        index = torch.round((continuous + self.config.bound) / (2 * self.config.bound) * steps)
        snapped = index / steps * 2 * self.config.bound - self.config.bound
        action = continuous + (snapped - continuous).detach()
        codes = {OBSERVATION_CODE: obs_code.reshape(b, 3, -1), HIDDEN_CODE: new_state.detach().reshape(b, 3, -1),
                 ACTION_CODE: self.action_code(index.detach()).reshape(b, 3, -1)}
        return action.reshape(b, 3), new_state.reshape(b, 3, -1), codes

    @property
    def policy(self) -> "AxisMooreNetPolicy":
        """The net as a TorchRL policy (a ``TensorDictModuleBase``)."""
        return AxisMooreNetPolicy(self)


class AxisMooreNetPolicy(TensorDictModuleBase):
    """An :class:`AxisMooreNet` as a TorchRL policy, one step per call.

    Reads ``observation``, ``prev_action``, ``is_init`` and the state ``("axis_machine", "state")``
    ``[*B, 3, k]``; writes ``action``, the per-axis codes ``observation_code``, ``hidden_code`` and
    ``action_code`` (``[*B, 3, width]``) and ``("next", "axis_machine", "state")``. Declare the
    state with :meth:`make_tensordict_primer` (:func:`~torchrl_a2.evaluation.evaluate` does).

    Examples:
        >>> from torchrl_a2.envs import DisturbedPlatformEnv
        >>> from torchrl_a2.evaluation import make_policy_env
        >>> from torchrl_a2.modules import BalancedTernaryQuantizer
        >>> oq = BalancedTernaryQuantizer.fit(torch.randn(500, 2), code_width=8, role="observation")
        >>> policy = AxisMooreNet(oq, AxisMooreNetConfig(state_units=4, cells=(16,), action_cells=(8,))).policy
        >>> td = make_policy_env(DisturbedPlatformEnv(2, seed=0), policy).rollout(5, policy)
        >>> td["hidden_code"].shape, set(td["action_code"].unique().tolist()) <= {-1.0, 0.0, 1.0}
        (torch.Size([2, 5, 3, 4]), True)
    """

    state_key = ("axis_machine", "state")

    def __init__(self, net: AxisMooreNet):
        super().__init__()
        self.net = net
        self.in_keys = ["observation", "prev_action", "is_init", self.state_key]
        self.out_keys = ["action", OBSERVATION_CODE, HIDDEN_CODE, ACTION_CODE, ("next", *self.state_key)]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs, prev = tensordict.get("observation"), tensordict.get("prev_action")
        batch = obs.shape[:-1]
        state = tensordict.get(self.state_key, None)
        flat_obs, flat_prev = obs.reshape(-1, obs.shape[-1]), prev.reshape(-1, prev.shape[-1])
        if state is None:
            flat_state = None
        else:
            flat_state = state.reshape(-1, 3, self.net.state_units)
            is_init = tensordict.get("is_init", None)
            if is_init is not None:  # a new episode starts from the all-zero state
                flat_state = torch.where(is_init.reshape(-1, 1, 1), torch.zeros_like(flat_state), flat_state)
        action, new_state, codes = self.net.step(flat_obs, flat_prev, flat_state)
        tensordict.set("action", action.reshape(*batch, 3))
        for key, value in codes.items():
            tensordict.set(key, value.reshape(*batch, 3, -1))
        tensordict.set(("next", *self.state_key), new_state.reshape(*batch, 3, -1))
        return tensordict

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Primer declaring the per-axis state, for collectors and :func:`~torchrl_a2.evaluation.evaluate`."""
        return TensorDictPrimer(Composite({self.state_key: Unbounded(shape=(3, self.net.state_units))}),
                                reset_key="_reset", expand_specs=True)


def save_axis_machine(path, net: AxisMooreNet, **extra) -> None:
    """Saves ``net`` (weights, its config and its quantizer's) atomically; ``extra`` is stored alongside."""
    from torchrl_a2.core.checkpoint import save_checkpoint

    save_checkpoint(path, "axis_moore_net", {"net": net.config.to_dict(), "observation": net.oq.to_config()},
                    {"state_dict": net.state_dict()}, **extra)


def load_axis_machine(path, device=None) -> tuple[AxisMooreNet, dict]:
    """Loads :func:`save_axis_machine`'s file: ``(net, payload)``, refusing other kinds or shapes by name."""
    from torchrl_a2.core.checkpoint import build_module, check_config_fields, load_checkpoint, probe_module
    from torchrl_a2.core.devices import resolve_device

    device = resolve_device(device)
    payload = load_checkpoint(path, "axis_moore_net")
    cfg = payload["config"]
    check_config_fields(path, "config.net", cfg["net"], AxisMooreNetConfig)  # a wrong value named, nothing built
    probe_module(path, lambda: Quantizer.from_config(cfg["observation"]), "config.observation")
    net = build_module(path, lambda: AxisMooreNet(Quantizer.from_config(cfg["observation"]),
                                                  AxisMooreNetConfig(**cfg["net"])),
                       payload["state_dict"], "config.net", {"oq.": "config.observation"})
    return net.to(device), payload
