"""Disturbance patterns: sums of sinusoids per axis, drawn once per episode.

One drawn pattern is one POMDP of the paper: ``d_i(t) = sum_k A_ik sin(pi / T_ik * t + phi_ik)``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict

__all__ = ["SinusoidalDisturbance"]


def _check_range(name: str, value, positive: bool = False) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a (low, high) pair, got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
        raise ValueError(f"{name} must satisfy low <= high (finite), got {value!r}")
    if positive and lo <= 0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return lo, hi


@dataclass(frozen=True)
class SinusoidalDisturbance:
    """Per-axis sum of ``num_sinusoids`` sinusoids, parameters drawn uniformly per episode.

    Args:
        amplitude: (low, high) of each component's amplitude A in N. Default (2.6, 3.0).
        period: (low, high) of T in s; the component is ``A sin(pi / T * t + phi)`` (the paper's form).
        phase: (low, high) of phi in rad.
        num_sinusoids: components per axis: an int (fixed l) or a (low, high) pair of ints, in which
            case each episode and axis draws l uniformly in [low, high] (unused components get A = 0).
        axes: number of axes (3 for the platform).

    Examples:
        >>> sampler = SinusoidalDisturbance()
        >>> params = sampler.sample(4, torch.Generator().manual_seed(0))
        >>> params["amplitude"].shape
        torch.Size([4, 3, 1])
        >>> sampler.value(params, torch.zeros(4)).shape
        torch.Size([4, 3])
    """

    amplitude: tuple[float, float] = (2.6, 3.0)
    period: tuple[float, float] = (2.0, 4.0)
    phase: tuple[float, float] = (-math.pi, math.pi)
    num_sinusoids: int | tuple[int, int] = 1
    axes: int = 3

    def __post_init__(self):
        object.__setattr__(self, "amplitude", _check_range("amplitude", self.amplitude))
        object.__setattr__(self, "period", _check_range("period", self.period, positive=True))
        object.__setattr__(self, "phase", _check_range("phase", self.phase))
        if isinstance(self.num_sinusoids, int):
            lo = hi = self.num_sinusoids
        else:
            lo, hi = (int(v) for v in self.num_sinusoids)
        if lo < 1 or lo > hi:
            raise ValueError(f"num_sinusoids must be >= 1 (or a (low, high) pair with 1 <= low <= high), "
                             f"got {self.num_sinusoids!r}")
        if self.axes < 1:
            raise ValueError(f"axes must be >= 1, got {self.axes}")
        object.__setattr__(self, "_l_range", (lo, hi))

    @property
    def max_components(self) -> int:
        return self._l_range[1]

    def sample(self, n: int, generator: torch.Generator | None = None, device=None) -> TensorDict:
        """Draws ``n`` patterns: a TensorDict [n] of ``amplitude``, ``period``, ``phase`` [n, axes, l]."""
        device = torch.device("cpu") if device is None else torch.device(device)
        shape = (n, self.axes, self.max_components)
        # Draw on the generator's device (CPU) so the same seed gives the same patterns on any device.
        u = torch.rand((3, *shape), generator=generator, dtype=torch.float64)
        amp = self.amplitude[0] + (self.amplitude[1] - self.amplitude[0]) * u[0]
        per = self.period[0] + (self.period[1] - self.period[0]) * u[1]
        pha = self.phase[0] + (self.phase[1] - self.phase[0]) * u[2]
        lo, hi = self._l_range
        if hi > lo:
            count = torch.randint(lo, hi + 1, (n, self.axes, 1), generator=generator)
            amp = amp * (torch.arange(hi).view(1, 1, hi) < count)
        return TensorDict(
            amplitude=amp.float(), period=per.float(), phase=pha.float(), batch_size=[n]
        ).to(device)

    @staticmethod
    def value(params: TensorDict, t: torch.Tensor) -> torch.Tensor:
        """Disturbance force at times ``t`` (seconds): [n, axes] for ``t`` [n], [n, K, axes] for [n, K]."""
        if t.dim() == 1:
            return (params["amplitude"] * torch.sin(math.pi / params["period"] * t.view(-1, 1, 1)
                                                    + params["phase"])).sum(-1)
        arg = math.pi / params["period"].unsqueeze(1) * t[..., None, None] + params["phase"].unsqueeze(1)
        return (params["amplitude"].unsqueeze(1) * torch.sin(arg)).sum(-1)

    @staticmethod
    def rate(params: TensorDict, t: torch.Tensor) -> torch.Tensor:
        """Time derivative of the disturbance [n, axes] at times ``t`` [n]."""
        w = math.pi / params["period"]
        arg = w * t.view(-1, 1, 1) + params["phase"]
        return (params["amplitude"] * w * torch.cos(arg)).sum(-1)
