"""The free-floating platform: its configuration and the one step function every env shares.

``M q'' + g = u + d`` integrated with an exact zero-order hold of ``u + d`` over each step
(``d`` evaluated at the step start, ``t = k dt``). The step is plain differentiable torch so the
same function serves the batched TorchRL env, the gymnasium env, the privileged teacher and
backpropagation through the dynamics.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, asdict

import torch

from torchrl_a2.envs.disturbances import SinusoidalDisturbance, _check_range
from torchrl_a2.envs.registration import EPISODE_STEPS

__all__ = ["PlatformConfig", "platform_step", "state_norm"]


@dataclass(frozen=True)
class PlatformConfig:
    """Physical and episode parameters of the disturbed platform (the paper's defaults).

    Args:
        dt: step length in s.
        max_steps: episode length; the episode ends by truncation (a time limit).
        action_bound: saturation of the control per axis in N (scalar or one value per axis).
        mass: scalar mass in kg or a 3x3 inertia matrix (row-major nested lists).
        gravity: constant generalized force ``g`` per axis (gravity/buoyancy), default none.
        initial_position: (low, high) of q0 per axis in m.
        initial_velocity: (low, high) of the initial velocity per axis in m/s.
        disturbance: the disturbance sampler.

    Examples:
        >>> cfg = PlatformConfig()
        >>> cfg.dt, cfg.max_steps
        (0.05, 200)
        >>> PlatformConfig(dt=-1.0)
        Traceback (most recent call last):
        ...
        ValueError: dt must be > 0, got -1.0
    """

    dt: float = 0.05
    max_steps: int = EPISODE_STEPS  # the one source of the episode length (the gymnasium twin's time limit)
    action_bound: float | tuple[float, ...] = 2.0
    mass: float | tuple[tuple[float, ...], ...] = 1.0
    gravity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    initial_position: tuple[float, float] = (-1.0, 1.0)
    initial_velocity: tuple[float, float] = (-0.5, 0.5)
    disturbance: SinusoidalDisturbance = field(default_factory=SinusoidalDisturbance)

    def __post_init__(self):
        if not (isinstance(self.dt, (int, float)) and math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be > 0, got {self.dt!r}")
        if not (isinstance(self.max_steps, int) and self.max_steps >= 1):
            raise ValueError(f"max_steps must be a positive int, got {self.max_steps!r}")
        bound = torch.as_tensor(self.action_bound, dtype=torch.float64).flatten()
        if bound.numel() not in (1, 3) or not bool((bound > 0).all()) or not bool(torch.isfinite(bound).all()):
            raise ValueError(f"action_bound (saturation) must be > 0, scalar or 3 values, got {self.action_bound!r}")
        mass = torch.as_tensor(self.mass, dtype=torch.float64)
        if mass.numel() == 1:
            if not float(mass) > 0:
                raise ValueError(f"mass must be > 0, got {self.mass!r}")
        elif mass.shape != (3, 3) or not bool((torch.linalg.eigvalsh((mass + mass.T) / 2) > 0).all()):
            raise ValueError(f"mass must be a positive scalar or a positive-definite 3x3 matrix, got {self.mass!r}")
        if torch.as_tensor(self.gravity).shape != (3,):
            raise ValueError(f"gravity must have 3 entries, got {self.gravity!r}")
        _check_range("initial_position", self.initial_position)
        _check_range("initial_velocity", self.initial_velocity)
        if not isinstance(self.disturbance, SinusoidalDisturbance):
            raise ValueError(f"disturbance must be a SinusoidalDisturbance, got {type(self.disturbance).__name__}")

    def bound_tensor(self, device=None) -> torch.Tensor:
        """Saturation per axis as a [3] tensor."""
        return torch.as_tensor(self.action_bound, dtype=torch.float32, device=device).flatten().expand(3).clone()

    def inverse_mass(self, device=None) -> torch.Tensor:
        """``M^-1`` as a [3, 3] tensor."""
        mass = torch.as_tensor(self.mass, dtype=torch.float64)
        inv = torch.eye(3, dtype=torch.float64) / mass if mass.numel() == 1 else torch.linalg.inv(mass)
        return inv.to(dtype=torch.float32, device=device)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "PlatformConfig":
        d = dict(d)
        dist = d.pop("disturbance", None)
        if isinstance(dist, dict):
            dist = SinusoidalDisturbance(**{k: v for k, v in dist.items()})
        for k in ("gravity", "initial_position", "initial_velocity"):
            if k in d and d[k] is not None:
                d[k] = tuple(d[k])
        if isinstance(d.get("action_bound"), list):
            d["action_bound"] = tuple(d["action_bound"])
        if isinstance(d.get("mass"), list):
            d["mass"] = tuple(tuple(r) for r in d["mass"])
        return cls(**d, **({"disturbance": dist} if dist is not None else {}))


def platform_step(
    position: torch.Tensor,
    velocity: torch.Tensor,
    force: torch.Tensor,
    dt: float,
    inverse_mass: torch.Tensor,
    gravity: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One exact zero-order-hold step of ``M q'' + g = force`` (force = saturated u + d).

    Examples:
        >>> q, v = torch.zeros(2, 3), torch.zeros(2, 3)
        >>> q1, v1 = platform_step(q, v, torch.ones(2, 3), 0.05, torch.eye(3))
        >>> v1[0, 0].item(), round(q1[0, 0].item(), 6)
        (0.05000000074505806, 0.00125)
    """
    net = force if gravity is None else force - gravity
    acc = net @ inverse_mass.T
    new_position = position + dt * velocity + (0.5 * dt * dt) * acc
    new_velocity = velocity + dt * acc
    return new_position, new_velocity


def state_norm(observation: torch.Tensor) -> torch.Tensor:
    """``||x||`` of ``x = [q, q']`` over the last dim (the negative reward)."""
    return observation.norm(dim=-1)
