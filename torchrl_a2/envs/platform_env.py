"""Batched TorchRL environment of the disturbed free-floating platform."""
from __future__ import annotations

import secrets
from typing import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded, Categorical
from torchrl.envs import EnvBase

from torchrl_a2.envs.platform import PlatformConfig, platform_step, state_norm

__all__ = ["DisturbedPlatformEnv"]


class DisturbedPlatformEnv(EnvBase):
    """N free-floating platforms held at the origin against per-episode sinusoidal disturbances.

    Each row draws its initial state and its disturbance pattern at reset; every episode ends by
    truncation after ``config.max_steps`` steps. The action is saturated at ``config.action_bound``.

    Keys written: ``observation`` [N, 6] (position, velocity), ``prev_action`` [N, 3] (the saturated
    control applied at the previous step), ``disturbance`` [N, 3] (the true force at this step: for
    analysis and privileged critics, never a policy input), ``step_count`` [N, 1], ``reward``
    (``-||x||`` after the step), ``done``/``terminated``/``truncated``.
    The current episodes' disturbance parameters are ``env.disturbance_params`` (TensorDict [N]).

    Args:
        batch_size: number of platforms N: an int, or a one-dimensional size (``[N]``,
            ``torch.Size([N])``) as TorchRL envs take it.
        config: a :class:`PlatformConfig`.
        device: torch device.
        seed: optional seed for the env's generator.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = DisturbedPlatformEnv(batch_size=4, seed=0)
        >>> check_env_specs(env)
        >>> td = env.rollout(200, break_when_any_done=False)
        >>> td.shape, bool(td["next", "truncated"][:, -1].all())
        (torch.Size([4, 200]), True)
    """

    def __init__(self, batch_size: int | Sequence[int] | torch.Size = 1, config: PlatformConfig | None = None, device=None, seed: int | None = None):
        batch_size = _batch_size(batch_size)
        self.config = config if config is not None else PlatformConfig()
        if not isinstance(self.config, PlatformConfig):
            raise ValueError(f"config must be a PlatformConfig, got {type(self.config).__name__}")
        super().__init__(device=device, batch_size=torch.Size([batch_size]))
        self._bound = self.config.bound_tensor(self.device)
        self._inverse_mass = self.config.inverse_mass(self.device)
        self._gravity = torch.as_tensor(self.config.gravity, dtype=torch.float32, device=self.device)
        self._make_specs()
        n = batch_size
        self._position = torch.zeros(n, 3, device=self.device)
        self._velocity = torch.zeros(n, 3, device=self.device)
        self._prev_action = torch.zeros(n, 3, device=self.device)
        self._steps = torch.zeros(n, 1, dtype=torch.int64, device=self.device)
        self.disturbance_params = self.config.disturbance.sample(n, torch.Generator().manual_seed(0), self.device)
        self._generator = torch.Generator()
        # Unseeded: a seed of its own from the OS, leaving torch's global generator untouched.
        self._set_seed(seed if seed is not None else secrets.randbits(62))

    def _make_specs(self) -> None:
        n = self.batch_size
        bound = self._bound.expand(*n, 3)
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*n, 6), device=self.device),
            prev_action=Bounded(low=-bound, high=bound, shape=(*n, 3), device=self.device),
            disturbance=Unbounded(shape=(*n, 3), device=self.device),
            step_count=Bounded(low=0, high=self.config.max_steps, shape=(*n, 1), dtype=torch.int64,
                               device=self.device),
            shape=n,
        )
        self.action_spec = Bounded(low=-bound, high=bound, shape=(*n, 3), device=self.device)
        self.reward_spec = Unbounded(shape=(*n, 1), device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*n, 1), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, shape=(*n, 1), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, shape=(*n, 1), dtype=torch.bool, device=self.device),
            shape=n,
        )

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(int(seed) % (2**63))

    def _observation(self, done: torch.Tensor) -> TensorDict:
        t = self._steps.squeeze(-1).float() * self.config.dt
        return TensorDict(
            observation=torch.cat([self._position, self._velocity], -1),
            prev_action=self._prev_action.clone(),
            disturbance=self.config.disturbance.value(self.disturbance_params, t),
            step_count=self._steps.clone(),
            done=done.clone(),
            terminated=torch.zeros_like(done),
            truncated=done.clone(),
            batch_size=self.batch_size,
            device=self.device,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        n = self.batch_size[0]
        mask = None if tensordict is None else tensordict.get("_reset", None)
        rows = torch.arange(n, device=self.device) if mask is None else mask.reshape(n).nonzero().squeeze(-1)
        k = rows.numel()
        cfg = self.config
        # Draw on the CPU generator so a seed means the same episodes on every device.
        u = torch.rand(2, k, 3, generator=self._generator)
        (p_lo, p_hi), (v_lo, v_hi) = cfg.initial_position, cfg.initial_velocity
        self._position[rows] = (p_lo + (p_hi - p_lo) * u[0]).to(self.device)
        self._velocity[rows] = (v_lo + (v_hi - v_lo) * u[1]).to(self.device)
        self._prev_action[rows] = 0.0
        self._steps[rows] = 0
        self.disturbance_params[rows] = cfg.disturbance.sample(k, self._generator, self.device)
        done = self._steps >= cfg.max_steps
        return self._observation(done)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        expected = (*self.batch_size, 3)
        if tuple(action.shape) != expected:
            raise ValueError(f"action must have shape {expected} (batch, 3 axes), got {tuple(action.shape)}")
        if not bool(torch.isfinite(action).all()):
            raise ValueError("action contains NaN or inf values; refusing to propagate them into the dynamics")
        u = torch.maximum(torch.minimum(action.to(self._position.dtype), self._bound), -self._bound)
        t = self._steps.squeeze(-1).float() * self.config.dt
        force = u + self.config.disturbance.value(self.disturbance_params, t)
        self._position, self._velocity = platform_step(
            self._position, self._velocity, force, self.config.dt, self._inverse_mass, self._gravity
        )
        self._prev_action = u
        self._steps = self._steps + 1
        done = self._steps >= self.config.max_steps
        out = self._observation(done)
        out.set("reward", -state_norm(out["observation"]).unsqueeze(-1))
        return out


def _batch_size(batch_size) -> int:
    """N from an int, ``[N]`` or ``torch.Size([N])``; anything else refused by name."""
    value = batch_size
    if isinstance(value, (list, tuple, torch.Size)):
        if len(value) != 1:
            raise ValueError(f"batch_size must be one-dimensional ([N]): the env simulates N platforms, got {batch_size!r}")
        value = value[0]
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"batch_size must be a positive int or [N] with N >= 1, got {batch_size!r}")
    return int(value)
