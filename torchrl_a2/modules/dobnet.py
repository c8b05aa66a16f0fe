"""The DOB-net: a GRU disturbance observer, a bounded controller head and a privileged critic.

The actor reads only ``observation`` and ``prev_action``; the critic may also read the true
``disturbance`` and ``step_count`` (an asymmetric actor-critic: privileged data in training only).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.modules import GRUModule, IndependentNormal, MLP, ProbabilisticActor, ValueOperator

__all__ = ["DOBNetConfig", "DOBNet", "BoundedHead", "ActionScale"]


@dataclass(frozen=True)
class DOBNetConfig:
    """Sizes of the DOB-net.

    Args:
        hidden_size: GRU width H (the hidden state later quantized by HQ).
        head_cells: hidden widths of the controller MLP.
        critic_cells: hidden widths of the critic MLP.
        action_bound: the controller's output bound (the env's saturation).
        observation_scale: divides the observation before the GRU.
        aux_horizons: steps ahead at which the auxiliary head predicts the disturbance (training aid).
        init_log_std: initial log standard deviation of the exploration noise.
    """

    hidden_size: int = 128
    head_cells: tuple[int, ...] = (128,)
    critic_cells: tuple[int, ...] = (256, 256)
    action_bound: float = 2.0
    observation_scale: float = 1.0
    aux_horizons: tuple[int, ...] = (0, 5, 10, 20, 40)
    init_log_std: float = -1.6

    def __post_init__(self):
        if self.hidden_size < 1:
            raise ValueError(f"hidden_size must be >= 1, got {self.hidden_size}")
        if self.action_bound <= 0:
            raise ValueError(f"action_bound must be > 0, got {self.action_bound}")
        object.__setattr__(self, "head_cells", tuple(int(c) for c in self.head_cells))
        object.__setattr__(self, "critic_cells", tuple(int(c) for c in self.critic_cells))
        object.__setattr__(self, "aux_horizons", tuple(int(c) for c in self.aux_horizons))

    def to_dict(self) -> dict:
        return asdict(self)


class BoundedHead(nn.Module):
    """MLP followed by ``bound * tanh``: the deterministic control in ``[-bound, bound]``."""

    def __init__(self, in_features: int, cells: tuple[int, ...], out_features: int = 3, bound: float = 2.0):
        super().__init__()
        self.mlp = MLP(in_features=in_features, out_features=out_features, num_cells=list(cells),
                       activation_class=nn.Tanh)
        self.bound, self.out_features = bound, out_features

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.bound * torch.tanh(self.mlp(features))


class ActionScale(nn.Module):
    """State-independent exploration scale, broadcast to the action's shape."""

    def __init__(self, init_log_std: float, dims: int = 3):
        super().__init__()
        self.log_std = nn.Parameter(torch.full((dims,), float(init_log_std)))

    def forward(self, action_mean: torch.Tensor) -> torch.Tensor:
        return self.log_std.clamp(-5.0, 1.0).exp().expand_as(action_mean)


class _ObserverInput(nn.Module):
    in_widths = (6, 3)  # observation, prev_action: lets insert_quantizers check an OQ's width up front

    def __init__(self, observation_scale: float, action_bound: float):
        super().__init__()
        self.observation_scale, self.action_bound = observation_scale, action_bound

    def forward(self, observation: torch.Tensor, prev_action: torch.Tensor) -> torch.Tensor:
        return torch.cat([observation / self.observation_scale, prev_action / self.action_bound], -1)


class DOBNet(nn.Module):
    """Builds the DOB-net's TensorDict modules over one set of parameters.

    ``policy`` (deterministic mean action, for evaluation and analysis) and ``actor`` (a
    ``ProbabilisticActor`` with a Normal around it, for A2C/PPO) share the observer and head;
    ``critic`` is separate (sharing the GRU with the critic made A2C diverge in our trials).
    Keys: ``observation``, ``prev_action`` -> ``observer_input`` -> GRU (``recurrent_state`` [*B, 1, H],
    ``is_init``) -> ``features`` -> ``action_mean`` [-bound, bound] -> ``action``.

    Examples:
        >>> from torchrl_a2.envs import DisturbedPlatformEnv
        >>> from torchrl_a2.evaluation import make_policy_env
        >>> net = DOBNet(DOBNetConfig(hidden_size=16, head_cells=(16,)))
        >>> env = make_policy_env(DisturbedPlatformEnv(2, seed=0), net.policy)
        >>> td = env.rollout(5, net.policy)
        >>> td["next", "recurrent_state"].shape
        torch.Size([2, 5, 1, 16])
    """

    observation_keys = ("observation", "prev_action")
    critic_keys = ("observation", "prev_action", "disturbance", "step_count")

    def __init__(self, config: DOBNetConfig | None = None, max_steps: int = 200):
        super().__init__()
        self.config = config = config if config is not None else DOBNetConfig()
        self.max_steps = max_steps
        self.input_module = TensorDictModule(
            _ObserverInput(config.observation_scale, config.action_bound),
            in_keys=list(self.observation_keys), out_keys=["observer_input"])
        self.observer = GRUModule(
            input_size=9, hidden_size=config.hidden_size,
            in_keys=["observer_input", "recurrent_state", "is_init"],
            out_keys=["features", ("next", "recurrent_state")])
        self.head = TensorDictModule(
            BoundedHead(config.hidden_size, config.head_cells, 3, config.action_bound),
            in_keys=["features"], out_keys=["action_mean"])
        self.scale = TensorDictModule(ActionScale(config.init_log_std), in_keys=["action_mean"],
                                      out_keys=["action_scale"])
        self.aux_head = nn.Linear(config.hidden_size, 3 * len(config.aux_horizons)) if config.aux_horizons else None
        self.critic_net = MLP(in_features=6 + 3 + 3 + 1, out_features=1, num_cells=list(config.critic_cells),
                              activation_class=nn.Tanh)
        self._critic_input = _CriticInput(max_steps)

    # --- TensorDict views -------------------------------------------------------------------
    @property
    def policy(self) -> TensorDictSequential:
        """Deterministic controller: writes ``action`` = ``action_mean``."""
        copy = TensorDictModule(lambda a: a, in_keys=["action_mean"], out_keys=["action"])
        return TensorDictSequential(self.input_module, self.observer, self.head, copy)

    @property
    def actor(self) -> ProbabilisticActor:
        """Stochastic actor for A2C/PPO (``loc`` = ``action_mean``, state-independent scale)."""
        body = TensorDictSequential(self.input_module, self.observer, self.head, self.scale)
        return ProbabilisticActor(
            TensorDictSequential(
                body,
                TensorDictModule(lambda m, s: (m, s), in_keys=["action_mean", "action_scale"],
                                 out_keys=["loc", "scale"])),
            in_keys=["loc", "scale"], out_keys=["action"], distribution_class=IndependentNormal,
            return_log_prob=True)

    @property
    def critic(self) -> ValueOperator:
        """Privileged value network over ``critic_keys``."""
        return ValueOperator(_CriticModule(self._critic_input, self.critic_net), in_keys=list(self.critic_keys))

    # --- tensor API (one set of parameters, used by distillation and backprop training) -------
    def observe_sequence(self, observation: torch.Tensor, prev_action: torch.Tensor,
                         hidden: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Runs the GRU over [B, T] inputs from ``hidden`` [B, 1, H] (zeros if None): (features, last hidden)."""
        x = self.input_module.module(observation, prev_action)
        h0 = None if hidden is None else hidden.transpose(0, 1).contiguous()
        out, hn = self.observer.gru(x, h0)
        return out, hn.transpose(0, 1)

    def act(self, features: torch.Tensor) -> torch.Tensor:
        """Deterministic action from GRU features."""
        return self.head.module(features)

    def predict_disturbance(self, features: torch.Tensor) -> torch.Tensor:
        """Auxiliary prediction [..., len(aux_horizons), 3] of the disturbance ahead."""
        if self.aux_head is None:
            raise RuntimeError("this DOB-net was built without aux_horizons")
        return self.aux_head(features).unflatten(-1, (len(self.config.aux_horizons), 3))


class _CriticInput(nn.Module):
    def __init__(self, max_steps: int):
        super().__init__()
        self.max_steps = max_steps

    def forward(self, observation, prev_action, disturbance, step_count):
        return torch.cat([observation, prev_action / 2.0, disturbance / 3.0,
                          step_count.to(observation.dtype) / self.max_steps], -1)


class _CriticModule(nn.Module):
    def __init__(self, critic_input: nn.Module, net: nn.Module):
        super().__init__()
        self.critic_input, self.net = critic_input, net

    def forward(self, *inputs):
        return self.net(self.critic_input(*inputs))


def save_dobnet(path, net: DOBNet, platform: dict | None = None, **extra) -> None:
    """Saves ``net`` with its config (atomically); ``extra`` (recipe, metrics) is stored alongside."""
    from torchrl_a2.core.checkpoint import save_checkpoint

    save_checkpoint(path, "dobnet", {"net": net.config.to_dict(), "max_steps": net.max_steps},
                    {"state_dict": net.state_dict(), "platform": platform or {}}, **extra)


def load_dobnet(path, expect_config: DOBNetConfig | None = None, device=None) -> tuple[DOBNet, dict]:
    """Loads a DOB-net checkpoint: ``(net, payload)`` with the net on ``device`` (``cpu``, ``auto``,
    ``cuda[:N]``; any checkpoint loads on any device); refuses other kinds and other configs by name."""
    from torchrl_a2.core.checkpoint import CheckpointError, build_module, check_config_fields, load_checkpoint
    from torchrl_a2.core.devices import resolve_device

    device = resolve_device(device)

    expect = None if expect_config is None else {"net": expect_config.to_dict()}
    payload = load_checkpoint(path, "dobnet", expect)
    cfg = dict(payload["config"]["net"])
    check_config_fields(path, "config.net", cfg, DOBNetConfig)  # a wrong value named before anything is built
    max_steps = payload["config"].get("max_steps", 200)
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
        raise CheckpointError(f"{path}: field 'config.max_steps' must be a positive int, got {max_steps!r}")
    net = build_module(path, lambda: DOBNet(DOBNetConfig(**cfg), max_steps=max_steps), payload["state_dict"],
                       "config.net")
    return net.to(device), payload
