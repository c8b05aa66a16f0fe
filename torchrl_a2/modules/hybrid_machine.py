"""A hybrid Moore machine network per axis: a machine that chooses the mode, a law that acts in it.

The discrete part of a hybrid controller (``xi(t) = sigma(xi(t - 1), y(t))``) as a Moore machine
network whose codes are its own, and an affine law in the linear mode. Per axis and step, with
``z_t = [q, v, d_hat, delta d_hat]`` the axis's position, velocity, the disturbance observer's
estimate (:func:`~torchrl_a2.controllers.classical.observer_estimate`, from the velocity change and
the previous applied action) and its change over the last step:

* observation code ``c_t = OQ(q, v, d_hat)`` (a fitted
  :class:`~torchrl_a2.modules.BalancedTernaryQuantizer` of the scaled features);
* state ``s_t = round(tanh(f(OQ.decode(c_t), s_{t-1})))``: ``state_units`` ternary units from the
  all-zero state, so ``s_t`` is a function of ``(s_{t-1}, c_t)`` alone;
* mode ``m_t = argmax g(s_t)`` in (saturated low, linear, saturated high)
  (:data:`~torchrl_a2.controllers.hybrid.AXIS_MODES`), its action code ``m_t - 1``;
* action ``-bound``, ``clip(law . z_t + offset)`` or ``+bound`` by mode.

The machine extracted from it (its states and observation codes) is the controller's switching;
the law, 5 numbers shared by the axes, is its continuous part. The mode passes gradients straight
through its softmax, so the net trains by backpropagation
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

__all__ = ["HybridMooreNetConfig", "HybridMooreNet", "HybridMooreNetPolicy", "save_hybrid_machine",
           "load_hybrid_machine", "MODE_LEVELS"]

#: The modes' index order: saturated low, linear, saturated high (``AXIS_MODES``).
MODE_LEVELS = 3


@dataclass(frozen=True)
class HybridMooreNetConfig:
    """Shape of a :class:`HybridMooreNet`.

    Args:
        state_units: ternary units of the per-axis state (``3 ** state_units`` states at most).
        cells: hidden widths of the transition ``f``.
        mode_cells: hidden widths of the mode head ``g``.
        bound: the saturation in N.
        dt: the platform's step in s (the observer differentiates the velocity over it).
        mass: the axis's mass in kg (the observer's gain).
    """

    state_units: int = 8
    cells: tuple[int, ...] = (128, 128)
    mode_cells: tuple[int, ...] = (64,)
    bound: float = 2.0
    dt: float = 0.05
    mass: float = 1.0

    def __post_init__(self):
        for name in ("state_units",):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        for name in ("cells", "mode_cells"):
            cells = tuple(getattr(self, name))
            if any(isinstance(c, bool) or not isinstance(c, int) or c < 1 for c in cells):
                raise ValueError(f"{name} must hold positive ints, got {cells!r}")
            object.__setattr__(self, name, cells)
        for name in ("bound", "dt", "mass"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise ValueError(f"{name} must be a number > 0, got {value!r}")

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


class HybridMooreNet(nn.Module):
    """A hybrid Moore machine network shared by the three axes (see the module's docstring).

    Args:
        observation_quantizer: OQ of one axis's scaled ``[q, v, d_hat]`` (``in_features`` 3).
        scale: [3] the scale each of ``q, v, d_hat`` is divided by before the OQ.
        law: [5] the linear mode's gains on ``[q, v, d_hat, delta d_hat]`` and its offset.
        config: its shape.

    The carried state is ``(s [B, 3, k], previous velocity [B, 3], previous estimate [B, 3],
    steps taken [B])``; ``None`` starts every row's episode.

    Examples:
        >>> from torchrl_a2.modules import BalancedTernaryQuantizer
        >>> oq = BalancedTernaryQuantizer.fit(torch.randn(500, 3), code_width=6, role="observation")
        >>> torch.manual_seed(0) and None
        >>> net = HybridMooreNet(oq, torch.ones(3), torch.tensor([-1.0, -2.0, -1.0, 0.0, 0.0]),
        ...                      HybridMooreNetConfig(state_units=4, cells=(16,), mode_cells=(8,)))
        >>> action, state, codes = net.step(torch.zeros(5, 6), torch.zeros(5, 3), None)
        >>> action.shape, state[0].shape, codes["observation_code"].shape, codes["action_code"].shape
        (torch.Size([5, 3]), torch.Size([5, 3, 4]), torch.Size([5, 3, 6]), torch.Size([5, 3, 1]))
    """

    def __init__(self, observation_quantizer: Quantizer, scale: torch.Tensor, law: torch.Tensor,
                 config: HybridMooreNetConfig | None = None):
        super().__init__()
        if not isinstance(observation_quantizer, Quantizer) or observation_quantizer.in_features != 3:
            raise ValueError("observation_quantizer must be a Quantizer of one axis's scaled [q, v, d_hat] "
                             f"(in_features 3), got {observation_quantizer!r}")
        scale, law = torch.as_tensor(scale, dtype=torch.float32), torch.as_tensor(law, dtype=torch.float32)
        if scale.shape != (3,) or (not scale.is_meta and not bool((scale > 0).all())):
            raise ValueError(f"scale must be 3 positive numbers, got {scale.tolist()}")
        if law.shape != (5,) or (not law.is_meta and not bool(torch.isfinite(law).all())):
            raise ValueError(f"law must be 5 finite numbers (4 gains and an offset), got {list(law.shape)}")
        self.config = config if config is not None else HybridMooreNetConfig()
        k = self.config.state_units
        self.oq = observation_quantizer
        self.register_buffer("scale", scale.clone())
        self.law = nn.Parameter(law.clone())
        self.transition = nn.Sequential(*_mlp([3 + k, *self.config.cells, k]))
        self.head = nn.Sequential(*_mlp([k, *self.config.mode_cells, MODE_LEVELS]))
        self.register_buffer("action_levels", torch.tensor([-self.config.bound, 0.0, self.config.bound]))

    @property
    def state_units(self) -> int:
        return self.config.state_units

    @property
    def observation_code_width(self) -> int:
        return self.oq.code_width

    action_code_width = 1

    def action_code(self, index: torch.Tensor) -> torch.Tensor:
        """The action code ``[..., 1]`` of mode indices ``[...]``: the mode - 1 (-1 low, 0 linear, 1 high)."""
        return (index - 1).unsqueeze(-1)

    def features(self, observation: torch.Tensor, prev_action: torch.Tensor, carried) -> tuple[torch.Tensor, tuple]:
        """``z [B, 3, 4]`` of this step and the observer's carried ``(velocity, estimate, steps)``."""
        v = observation[:, 3:]
        if carried is None:
            prev_v, prev_est, steps = v, torch.zeros_like(v), torch.zeros(v.shape[0], dtype=torch.long,
                                                                         device=v.device)
        else:
            prev_v, prev_est, steps = carried
        est = (v - prev_v) * self.config.mass / self.config.dt - prev_action
        est = torch.where((steps == 0).unsqueeze(-1), torch.zeros_like(est), est)
        change = torch.where((steps >= 2).unsqueeze(-1), est - prev_est, torch.zeros_like(est))
        z = torch.stack([observation[:, :3], v, est, change], -1)
        return z, (v, est, steps + 1)

    def next_state(self, decoded: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """``s_t`` from decoded codes ``[..., 3]`` (scaled units) and ``s_{t-1}`` ``[..., k]``, rounded straight through."""
        c = torch.tanh(self.transition(torch.cat([decoded, state], -1)))
        return c + (ternary_round(c) - c).detach()

    def mode_index(self, state: torch.Tensor) -> torch.Tensor:
        """The mode ``[...]`` a state emits (0 low, 1 linear, 2 high)."""
        return self.head(state).argmax(-1)

    def linear_action(self, z: torch.Tensor) -> torch.Tensor:
        """The linear mode's clipped affine law of features ``[..., 4]``."""
        b = self.config.bound
        return ((z * self.law[:4]).sum(-1) + self.law[4]).clamp(-b, b)

    def step(self, observation: torch.Tensor, prev_action: torch.Tensor, state):
        """One step for a batch: ``observation [B, 6]``, ``prev_action [B, 3]`` (the applied one), the
        carried ``state`` (None: every row starts). Returns ``(action [B, 3], state, codes)``, ``codes``
        holding ``observation_code``, ``hidden_code``, ``action_code`` (the mode - 1) and the mode's
        ``mode_logits``, per axis."""
        if observation.dim() != 2 or observation.shape[-1] != 6 or tuple(prev_action.shape) != (len(observation), 3):
            raise ValueError(f"HybridMooreNet.step reads 'observation' [B, 6] and 'prev_action' [B, 3], got "
                             f"{list(observation.shape)} and {list(prev_action.shape)}")
        b, k = observation.shape[0], self.state_units
        s = torch.zeros(b, 3, k, device=observation.device) if state is None else state[0]
        z, observer = self.features(observation, prev_action, None if state is None else state[1:])
        decoded, obs_code = self.oq(z[..., :3].reshape(b * 3, 3) / self.scale)
        new_s = self.next_state(decoded, s.reshape(b * 3, k))
        logits = self.head(new_s)
        soft = torch.softmax(logits, -1)
        hard = nn.functional.one_hot(logits.argmax(-1), MODE_LEVELS).to(soft.dtype)
        weight = hard + soft - soft.detach()  # straight through the mode's choice
        lin = self.linear_action(z.reshape(b * 3, 4))
        action = weight[:, 0] * -self.config.bound + weight[:, 1] * lin + weight[:, 2] * self.config.bound
        codes = {OBSERVATION_CODE: obs_code.reshape(b, 3, -1), HIDDEN_CODE: new_s.detach().reshape(b, 3, k),
                 ACTION_CODE: (logits.argmax(-1) - 1).to(soft.dtype).reshape(b, 3, 1),
                 "mode_logits": logits.reshape(b, 3, MODE_LEVELS)}  # for the imitation's mode loss
        return action.reshape(b, 3), (new_s.reshape(b, 3, k), *observer), codes

    @property
    def policy(self) -> "HybridMooreNetPolicy":
        """The net as a TorchRL policy (a ``TensorDictModuleBase``)."""
        return HybridMooreNetPolicy(self)


class HybridMooreNetPolicy(TensorDictModuleBase):
    """A :class:`HybridMooreNet` as a TorchRL policy, one step per call.

    Reads ``observation``, ``prev_action``, ``step_count`` and its carried state under
    ``("hybrid_machine", ...)``; writes ``action``, ``mode`` (``[*B, 3]``), the per-axis codes and
    the next carried state. Declare the state with :meth:`make_tensordict_primer`
    (:func:`~torchrl_a2.evaluation.evaluate` does).

    Examples:
        >>> from torchrl_a2.envs import DisturbedPlatformEnv
        >>> from torchrl_a2.evaluation import make_policy_env
        >>> from torchrl_a2.modules import BalancedTernaryQuantizer
        >>> oq = BalancedTernaryQuantizer.fit(torch.randn(500, 3), code_width=6, role="observation")
        >>> net = HybridMooreNet(oq, torch.ones(3), torch.zeros(5), HybridMooreNetConfig(state_units=4, cells=(16,)))
        >>> td = make_policy_env(DisturbedPlatformEnv(2, seed=0), net.policy).rollout(5, net.policy)
        >>> td["mode"].shape, td["hidden_code"].shape
        (torch.Size([2, 5, 3]), torch.Size([2, 5, 3, 4]))
    """

    state_keys = (("hybrid_machine", "state"), ("hybrid_machine", "velocity"), ("hybrid_machine", "estimate"))

    def __init__(self, net: HybridMooreNet):
        super().__init__()
        self.net = net
        self.in_keys = ["observation", "prev_action", "step_count", *self.state_keys]
        self.out_keys = ["action", "mode", OBSERVATION_CODE, HIDDEN_CODE, ACTION_CODE,
                         *(("next", *k) for k in self.state_keys)]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs, prev = tensordict.get("observation"), tensordict.get("prev_action")
        batch, k = obs.shape[:-1], self.net.state_units
        flat_obs, flat_prev = obs.reshape(-1, 6), prev.reshape(-1, 3)
        carried = [tensordict.get(key, None) for key in self.state_keys]
        step = tensordict.get("step_count", None)
        if carried[0] is None or step is None:
            state = None
        else:  # a row at step 0 starts its episode: the zero state, no observer history
            steps = step.reshape(-1).long().clamp(max=2)
            fresh = (steps == 0).reshape(-1, 1)
            s = torch.where(fresh.unsqueeze(-1), 0.0, carried[0].reshape(-1, 3, k))
            state = (s, carried[1].reshape(-1, 3), carried[2].reshape(-1, 3), steps)
        action, new_state, codes = self.net.step(flat_obs, flat_prev, state)
        tensordict.set("action", action.reshape(*batch, 3))
        tensordict.set("mode", (codes[ACTION_CODE][..., 0] + 1).long().reshape(*batch, 3))
        for key, value in codes.items():
            tensordict.set(key, value.reshape(*batch, 3, -1))
        for key, value in zip(self.state_keys, new_state[:3]):
            tensordict.set(("next", *key), value.reshape(*batch, *value.shape[1:]))
        return tensordict

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Primer declaring the per-axis state and the observer's memory."""
        k = self.net.state_units
        shapes = {self.state_keys[0]: (3, k), self.state_keys[1]: (3,), self.state_keys[2]: (3,)}
        return TensorDictPrimer(Composite({key: Unbounded(shape=s) for key, s in shapes.items()}),
                                reset_key="_reset", expand_specs=True)


def save_hybrid_machine(path, net: HybridMooreNet, **extra) -> None:
    """Saves ``net`` (weights, config, quantizer and scale) atomically; ``extra`` is stored alongside."""
    from torchrl_a2.core.checkpoint import save_checkpoint

    save_checkpoint(path, "hybrid_moore_net", {"net": net.config.to_dict(), "observation": net.oq.to_config()},
                    {"state_dict": net.state_dict()}, **extra)


def load_hybrid_machine(path, device=None) -> tuple[HybridMooreNet, dict]:
    """Loads :func:`save_hybrid_machine`'s file: ``(net, payload)``, refusing other kinds or shapes by name."""
    from torchrl_a2.core.checkpoint import build_module, check_config_fields, load_checkpoint, probe_module
    from torchrl_a2.core.devices import resolve_device

    payload = load_checkpoint(path, "hybrid_moore_net")
    cfg = payload["config"]
    check_config_fields(path, "config.net", cfg["net"], HybridMooreNetConfig)
    probe_module(path, lambda: Quantizer.from_config(cfg["observation"]), "config.observation")
    net = build_module(path, lambda: HybridMooreNet(Quantizer.from_config(cfg["observation"]), torch.ones(3),
                                                    torch.zeros(5), HybridMooreNetConfig(**cfg["net"])),
                       payload["state_dict"], "config.net", {"oq.": "config.observation"})
    return net.to(resolve_device(device)), payload
