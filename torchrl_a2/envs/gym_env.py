"""The same platform as a gymnasium env (numpy observations), stepping with :func:`platform_step`.

The state lives in float32 numpy arrays and each step calls the shared (array-agnostic)
:func:`platform_step` on them: no torch op on tiny tensors per step, which made the env about 20
times slower. A reset draws with a torch generator, in the TorchRL env's order, and evaluates the
episode's disturbance at every step with the TorchRL env's own call, so seeded episodes are the
TorchRL env's.
"""
from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict

from torchrl_a2.envs.platform import PlatformConfig, platform_step

__all__ = ["DisturbedPlatformGymEnv", "register_gymnasium", "GYM_ID"]

GYM_ID = "torchrl_a2/DisturbedPlatform-v0"


class DisturbedPlatformGymEnv(gym.Env):
    """Single-platform gymnasium env sharing the TorchRL env's step function and samplers.

    Observations are a ``Dict`` with ``observation`` (6,) and ``prev_action`` (3,), the names the
    TorchRL env uses, so ``torchrl.envs.GymWrapper`` yields the same keys. ``info`` carries the true
    ``disturbance`` and ``step_count``; the reset's ``info`` also the episode's ``disturbance_params``. ``reset(seed=s)`` draws the same episode
    as ``DisturbedPlatformEnv(batch_size=1, seed=s)``'s first reset, and an unseeded instance follows
    gymnasium's ``np_random`` (seeded from the OS: two instances, or ``make_vec`` copies, differ); ``options`` may fix
    ``initial_state`` (6,) and ``disturbance_params`` (dict of [3, l] arrays).

    Examples:
        >>> env = gym.make("torchrl_a2/DisturbedPlatform-v0")
        >>> obs, info = env.reset(seed=0)
        >>> obs["observation"].shape, info["disturbance"].shape
        ((6,), (3,))
    """

    metadata = {"render_modes": []}

    def __init__(self, config: PlatformConfig | None = None):
        self.config = config if config is not None else PlatformConfig()
        bound = self.config.bound_tensor().numpy()
        self.action_space = gym.spaces.Box(-bound, bound, dtype=np.float32)
        self.observation_space = gym.spaces.Dict(
            observation=gym.spaces.Box(-np.inf, np.inf, (6,), np.float32),
            prev_action=gym.spaces.Box(-bound, bound, dtype=np.float32),
        )
        self._bound, self._neg_bound = bound, -bound
        self._inverse_mass = self.config.inverse_mass().numpy()
        gravity = np.asarray(self.config.gravity, dtype=np.float32)
        self._gravity = gravity if gravity.any() else None  # x - 0 is x: skip the op
        self._generator: torch.Generator | None = None  # seeded at the first reset
        self._step_index = 0
        self._position = self._velocity = self._prev_action = None
        self.disturbance_params = None

    def _disturbance(self) -> np.ndarray:
        return self._forces[min(self._step_index, len(self._forces) - 1)]

    def _obs(self) -> dict:
        return {"observation": np.concatenate((self._position, self._velocity)), "prev_action": self._prev_action.copy()}

    def _info(self, disturbance: np.ndarray) -> dict:
        # Fresh arrays each call: gymnasium's convention (users keep infos).
        return {"disturbance": disturbance.copy(), "step_count": self._step_index}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        # gymnasium's convention: reset(seed=s) reproduces an episode stream; an instance never seeded
        # draws its stream from self.np_random, which gymnasium seeds from the OS (so instances differ).
        if seed is not None:
            self._generator = torch.Generator().manual_seed(int(seed) % (2**63))
        elif self._generator is None:
            self._generator = torch.Generator().manual_seed(int(self.np_random.integers(0, 2**62)))
        cfg = self.config
        # Same draw order as DisturbedPlatformEnv._reset: initial state, then the pattern.
        u = torch.rand(2, 1, 3, generator=self._generator)
        (p_lo, p_hi), (v_lo, v_hi) = cfg.initial_position, cfg.initial_velocity
        self._position = p_lo + (p_hi - p_lo) * u[0]
        self._velocity = v_lo + (v_hi - v_lo) * u[1]
        self.disturbance_params = cfg.disturbance.sample(1, self._generator)
        options = options or {}
        if "initial_state" in options:
            x0 = torch.as_tensor(np.asarray(options["initial_state"], dtype=np.float32)).reshape(1, 6)
            self._position, self._velocity = x0[:, :3].clone(), x0[:, 3:].clone()
        if "disturbance_params" in options:
            given = options["disturbance_params"]
            missing = {"amplitude", "period", "phase"} - set(given)
            if missing:
                raise ValueError(f"options['disturbance_params'] lacks keys {sorted(missing)}")
            self.disturbance_params = TensorDict(
                {k: torch.as_tensor(np.asarray(given[k], dtype=np.float32)).reshape(1, 3, -1)
                 for k in ("amplitude", "period", "phase")}, batch_size=[1])
        self._position = self._position[0].numpy().copy()
        self._velocity = self._velocity[0].numpy().copy()
        self._params = {k: self.disturbance_params[k][0].numpy().copy() for k in ("amplitude", "period", "phase")}
        # The episode's disturbance at every step, computed once with the TorchRL env's own torch call:
        # the same float32 values (tested bit for bit).
        times = torch.arange(cfg.max_steps + 1, dtype=torch.float32) * cfg.dt
        self._forces = cfg.disturbance.value(self.disturbance_params, times).numpy()
        self._prev_action = np.zeros(3, dtype=np.float32)
        self._step_index = 0
        info = self._info(self._disturbance())
        info["disturbance_params"] = {k: v.copy() for k, v in self._params.items()}  # constant through the episode
        return self._obs(), info

    def step(self, action):
        if self._position is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float32)
        if a.shape != (3,):
            raise ValueError(f"action must have shape (3,), got {a.shape}")
        if not math.isfinite(a.sum()):  # a NaN or an inf anywhere makes the sum non-finite
            raise ValueError("action contains NaN or inf values; refusing to propagate them into the dynamics")
        u = np.maximum(np.minimum(a, self._bound), self._neg_bound)
        force = u + self._forces[self._step_index]
        self._position, self._velocity = platform_step(
            self._position, self._velocity, force, self.config.dt, self._inverse_mass, self._gravity
        )
        self._prev_action = u
        self._step_index += 1
        obs = self._obs()
        x = obs["observation"]
        reward = -math.sqrt(float(x @ x))
        truncated = self._step_index >= self.config.max_steps
        return obs, reward, False, truncated, self._info(self._disturbance())


def register_gymnasium() -> None:
    """Registers ``torchrl_a2/DisturbedPlatform-v0`` (idempotent)."""
    if GYM_ID not in gym.registry:
        gym.register(id=GYM_ID, entry_point="torchrl_a2.envs.gym_env:DisturbedPlatformGymEnv")
