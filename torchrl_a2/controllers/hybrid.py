"""A hybrid controller: per-axis modes that switch on guards, and an affine feedback law in each mode.

The discrete part ``xi(t) = sigma(xi(t - 1), y(t))`` and the continuous part ``eta_xi`` that the
paper leaves to future work, in the form read off a DOB-net by :func:`torchrl_a2.explain.fitted_hybrid.fit_hybrid`.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import TensorDictPrimer

from torchrl_a2.controllers.classical import mass_matrix, observer_estimate

__all__ = ["HybridController", "AXIS_MODES", "FEATURES", "axis_modes", "hybrid_features"]

#: The modes of one axis, by index: the control saturated low, linear in between, saturated high.
AXIS_MODES = ("saturated low", "linear", "saturated high")
LOW, LINEAR, HIGH = 0, 1, 2
#: What each mode's law and each guard read, per axis: position, velocity, the disturbance
#: observer's estimate and its change over the last step (the lead a sinusoid calls for).
FEATURES = ("position", "velocity", "disturbance estimate", "estimate change")


def axis_modes(action: torch.Tensor, bound: float = 2.0, level: float = 0.9) -> torch.Tensor:
    """Per-axis mode index of each action: ``HIGH`` at ``a >= level * bound``, ``LOW`` at
    ``a <= -level * bound``, else ``LINEAR`` (the saturation level of :func:`~torchrl_a2.analysis.axis_switchings`).

    Examples:
        >>> axis_modes(torch.tensor([[1.99, 0.3, -1.95]])).tolist()
        [[2, 1, 0]]
    """
    high, low = action >= level * bound, action <= -level * bound
    return torch.where(high, HIGH, torch.where(low, LOW, LINEAR))


def hybrid_features(observation: torch.Tensor, prev_action: torch.Tensor, mass: torch.Tensor | None = None,
                    gravity: torch.Tensor | None = None, dt: float = 0.05) -> torch.Tensor:
    """The per-axis features ``[E, T, 3, 4]`` (:data:`FEATURES`) of whole episodes ``[E, T, ...]``.

    The same numbers :class:`HybridController` computes step by step: the observer's estimate is
    zero at the first step, its change zero at the first two.

    Examples:
        >>> obs, prev = torch.zeros(2, 5, 6), torch.zeros(2, 5, 3)
        >>> hybrid_features(obs, prev).shape
        torch.Size([2, 5, 3, 4])
    """
    mass = torch.eye(3) if mass is None else mass
    gravity = torch.zeros(3) if gravity is None else gravity
    q, v = observation[..., :3], observation[..., 3:6]
    prev_v = torch.cat([v[:, :1], v[:, :-1]], 1)
    estimate = observer_estimate(v, prev_v, prev_action, mass, gravity, dt)
    estimate[:, 0] = 0
    change = estimate - torch.cat([estimate[:, :1], estimate[:, :-1]], 1)
    change[:, :2] = 0
    return torch.stack([q, v, estimate, change], -1)


class HybridController(TensorDictModuleBase):
    """Per-axis hybrid control: three modes per axis (:data:`AXIS_MODES`), linear guards, affine laws.

    Each axis ``i`` is in a mode ``xi_i`` and reads its own features ``z_i`` (:data:`FEATURES`),
    computed from what the DOB-net reads: the observation and the previous action (through the
    disturbance observer). At each step:

    * switching: ``xi_i(t) = argmax_k (guard_weight[i, xi_i(t-1), :, k] . z_i + guard_bias[i, xi_i(t-1), k])``,
      the first step from the linear mode;
    * feedback: ``u_i = -bound`` in the saturated-low mode, ``+bound`` in the saturated-high mode, and
      ``clip(law[i, :4] . z_i + law[i, 4])`` in the linear mode.

    Writes ``action``, ``mode`` (the per-axis mode index, ``[..., 3]``) and ``disturbance_estimate``;
    its state (previous velocity, estimate and mode) is carried under ``("hybrid", ...)`` like a
    recurrent state (declare it with :meth:`make_tensordict_primer`, as
    :func:`~torchrl_a2.evaluation.evaluate` does).

    Args:
        law: [3, 5] affine law of the linear mode per axis (gains on :data:`FEATURES`, then the offset).
        guard_weight: [3, 3, 4, 3] guards: axis, mode switched from, feature, mode switched to.
        guard_bias: [3, 3, 3] their offsets.
        bound, dt, mass, gravity: the platform's saturation, step, mass and constant force.

    Examples:
        >>> from torchrl_a2.envs import DisturbedPlatformEnv
        >>> from torchrl_a2.evaluation import make_policy_env
        >>> law = torch.tensor([[-1.6, -3.0, -1.8, -1.0, 0.0]] * 3)  # linear mode only: a clipped affine law
        >>> weight, bias = torch.zeros(3, 3, 4, 3), torch.tensor([0.0, 1.0, 0.0]).expand(3, 3, 3)
        >>> ctrl = HybridController(law, weight, bias)
        >>> td = make_policy_env(DisturbedPlatformEnv(2, seed=0), ctrl).rollout(5, ctrl)
        >>> td["mode"].shape, td["mode"].unique().tolist()
        (torch.Size([2, 5, 3]), [1])
        >>> ctrl.parameter_count()
        150
    """

    state_keys = (("hybrid", "velocity"), ("hybrid", "estimate"), ("hybrid", "mode"))

    def __init__(self, law: torch.Tensor, guard_weight: torch.Tensor, guard_bias: torch.Tensor, bound: float = 2.0,
                 dt: float = 0.05, mass=1.0, gravity=(0.0, 0.0, 0.0)):
        super().__init__()
        shapes = {"law": (law, (3, 5)), "guard_weight": (guard_weight, (3, 3, 4, 3)),
                  "guard_bias": (guard_bias, (3, 3, 3))}
        for name, (value, shape) in shapes.items():
            if tuple(value.shape) != shape:
                raise ValueError(f"{name} must have shape {list(shape)}, got {list(value.shape)}")
            if not bool(torch.isfinite(value).all()):
                raise ValueError(f"{name} holds NaN or infinite values")
        self.register_buffer("law", law.detach().float().clone())
        self.register_buffer("guard_weight", guard_weight.detach().float().clone())
        self.register_buffer("guard_bias", guard_bias.detach().float().clone())
        self.register_buffer("mass", mass_matrix(mass))
        self.register_buffer("gravity", torch.as_tensor(gravity, dtype=torch.float32))
        self.bound, self.dt = float(bound), float(dt)
        self.in_keys = ["observation", "prev_action", "step_count", *self.state_keys]
        self.out_keys = ["action", "mode", "disturbance_estimate", *(("next", *k) for k in self.state_keys)]

    def parameter_count(self) -> int:
        """Numbers that define the controller: the laws and the guards."""
        return self.law.numel() + self.guard_weight.numel() + self.guard_bias.numel()

    def switch(self, features: torch.Tensor, prev_mode: torch.Tensor) -> torch.Tensor:
        """``sigma``: the per-axis modes ``[..., 3]`` from features ``[..., 3, 4]`` and the previous modes."""
        axes = torch.arange(3, device=features.device)
        weight = self.guard_weight[axes, prev_mode]  # [..., 3, 4, 3]
        logits = (features.unsqueeze(-2) @ weight).squeeze(-2) + self.guard_bias[axes, prev_mode]
        return logits.argmax(-1)

    def feedback(self, features: torch.Tensor, mode: torch.Tensor) -> torch.Tensor:
        """``eta_xi``: the action ``[..., 3]`` of each axis's law in its mode."""
        linear = ((features * self.law[:, :4]).sum(-1) + self.law[:, 4]).clamp(-self.bound, self.bound)
        saturated = torch.full_like(linear, self.bound)
        return torch.where(mode == HIGH, saturated, torch.where(mode == LOW, -saturated, linear))

    def read(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """The features ``[..., 3, 4]`` of this step and the modes of the previous one, from what the
        network reads and the carried state (input checked: width and NaN)."""
        obs, prev_action = tensordict.get("observation"), tensordict.get("prev_action")
        if obs.shape[-1] != 6 or prev_action.shape[-1] != 3:
            raise ValueError(f"HybridController reads 'observation' [..., 6] and 'prev_action' [..., 3], got "
                             f"{list(obs.shape)} and {list(prev_action.shape)}")
        for key, value in (("observation", obs), ("prev_action", prev_action)):
            if bool(torch.isnan(value).any()):
                raise ValueError(f"HybridController: {key!r} of shape {list(value.shape)} holds NaN")
        q, v = obs[..., :3], obs[..., 3:6]
        step = tensordict.get("step_count", None)
        step = torch.zeros_like(v[..., :1], dtype=torch.long) if step is None else step
        prev_v, prev_est, prev_mode = (tensordict.get(k, None) for k in self.state_keys)
        if prev_v is None:  # no carried state: every row starts an episode
            prev_v, prev_est, prev_mode = v, torch.zeros_like(v), torch.full_like(v, LINEAR)
        estimate = torch.where(step == 0, torch.zeros_like(v), observer_estimate(v, prev_v, prev_action, self.mass,
                                                                                  self.gravity, self.dt))
        change = torch.where(step >= 2, estimate - prev_est, torch.zeros_like(v))
        prev_mode = torch.where(step == 0, torch.full_like(prev_mode, LINEAR), prev_mode).long()
        return torch.stack([q, v, estimate, change], -1), prev_mode

    def write(self, tensordict: TensorDictBase, features: torch.Tensor, mode: torch.Tensor,
              action: torch.Tensor) -> TensorDictBase:
        """Writes the step's action, mode, estimate and the state carried to the next step."""
        v = features[..., 1]
        tensordict.set("action", action)
        tensordict.set("mode", mode)
        tensordict.set("disturbance_estimate", features[..., 2])
        for key, value in zip(self.state_keys, (v, features[..., 2], mode.to(v.dtype))):
            tensordict.set(("next", *key), value.clone())
        return tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        features, prev_mode = self.read(tensordict)
        mode = self.switch(features, prev_mode)
        return self.write(tensordict, features, mode, self.feedback(features, mode))

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Primer declaring the controller's state, for collectors and :func:`~torchrl_a2.evaluation.evaluate`."""
        return TensorDictPrimer(Composite({k: Unbounded(shape=(3,)) for k in self.state_keys}), reset_key="_reset",
                                expand_specs=True)

    def to_dict(self) -> dict:
        """Its tensors and constants, for :func:`torchrl_a2.explain.fitted_hybrid.save_hybrid`."""
        return {"law": self.law, "guard_weight": self.guard_weight, "guard_bias": self.guard_bias,
                "bound": self.bound, "dt": self.dt, "mass": self.mass, "gravity": self.gravity}

    @classmethod
    def from_dict(cls, state: dict) -> "HybridController":
        return cls(state["law"], state["guard_weight"], state["guard_bias"], bound=state["bound"], dt=state["dt"],
                   mass=state["mass"], gravity=state["gravity"])
