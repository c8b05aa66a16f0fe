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
from torchrl_a2.envs.registration import GYM_ID, register_gymnasium

__all__ = ["DisturbedPlatformGymEnv", "register_gymnasium", "GYM_ID"]


class DisturbedPlatformGymEnv(gym.Env):
    """Single-platform gymnasium env sharing the TorchRL env's step function and samplers.

    Observations are a ``Dict`` with ``observation`` (6,) and ``prev_action`` (3,), the names the
    TorchRL env uses, so ``torchrl.envs.GymWrapper`` yields the same keys. ``info`` carries the true
    ``disturbance`` and ``step_count``; the reset's ``info`` also the episode's ``disturbance_params``.
    ``reset(seed=s)`` draws the same episode as ``DisturbedPlatformEnv(batch_size=1, seed=s)``'s first
    reset, and an unseeded instance follows gymnasium's ``np_random`` (seeded from the OS: two
    instances, or ``make_vec`` copies, differ); ``options`` may fix ``initial_state`` (6,) and
    ``disturbance_params`` (dict of [3, l] arrays), within the config's ranges.

    Actions are normalized by default (gymnasium's convention, so ``check_env`` passes without a
    warning): ``a`` in [-1, 1] per axis applies the force ``action_bound * clip(a, -1, 1)``, and
    ``prev_action`` is the clipped ``a``. ``normalize_action=False`` takes forces in newtons, as the
    TorchRL env does (``prev_action`` then in newtons too; ``check_env`` warns about that space).
    The observation space is finite: the largest position and velocity the config's bounded force,
    disturbance and initial ranges can reach in ``max_steps`` steps.

    ``gym.make`` wraps it in a ``TimeLimit`` of :data:`~torchrl_a2.envs.registration.EPISODE_STEPS`
    steps; with a config of another ``max_steps``, pass ``max_episode_steps=config.max_steps`` too.

    Examples:
        >>> env = gym.make("torchrl_a2/DisturbedPlatform-v0")
        >>> obs, info = env.reset(seed=0)
        >>> obs["observation"].shape, info["disturbance"].shape, env.spec.max_episode_steps
        ((6,), (3,), 200)
        >>> float(env.action_space.high[0])
        1.0
    """

    metadata = {"render_modes": []}

    def __init__(self, config: PlatformConfig | None = None, *, normalize_action: bool = True):
        self.config = config if config is not None else PlatformConfig()
        if not isinstance(self.config, PlatformConfig):
            raise ValueError(f"config must be a PlatformConfig, got {type(self.config).__name__}")
        bound = self.config.bound_tensor().numpy()
        self.normalize_action = bool(normalize_action)
        # The agent's units: fractions of the saturation (normalized) or newtons.
        agent = np.ones(3, dtype=np.float32) if self.normalize_action else bound
        self._scale = bound if self.normalize_action else None
        self.action_space = gym.spaces.Box(-agent, agent, dtype=np.float32)
        limit = _state_limit(self.config)
        self.observation_space = gym.spaces.Dict(
            observation=gym.spaces.Box(-limit, limit, dtype=np.float32),
            prev_action=gym.spaces.Box(-agent, agent, dtype=np.float32),
        )
        self._bound, self._neg_bound = agent, -agent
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
        self._apply_options(options or {})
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

    def _apply_options(self, options: dict) -> None:
        """``options['initial_state']`` / ``options['disturbance_params']`` in place of the drawn ones,
        refused (naming the option) outside the config's ranges the observation space is bounded by."""
        unknown = set(options) - {"initial_state", "disturbance_params"}
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; known: ['disturbance_params', 'initial_state']")
        if "initial_state" in options:
            x0 = np.asarray(options["initial_state"], dtype=np.float32).reshape(6)
            _check_initial_state(self.config, x0)
            x0 = torch.as_tensor(x0).reshape(1, 6)
            self._position, self._velocity = x0[:, :3].clone(), x0[:, 3:].clone()
        if "disturbance_params" in options:
            given = options["disturbance_params"]
            missing = {"amplitude", "period", "phase"} - set(given)
            if missing:
                raise ValueError(f"options['disturbance_params'] lacks keys {sorted(missing)}")
            params = {k: np.asarray(given[k], dtype=np.float32).reshape(3, -1) for k in ("amplitude", "period", "phase")}
            most = _largest_disturbance(self.config)
            if not (np.abs(params["amplitude"]).sum(-1) <= most * (1 + 1e-6)).all():
                raise ValueError(f"options['disturbance_params'] amplitudes sum to more than the config allows "
                                 f"per axis ({most:g} N: the amplitude range's top times the component count)")
            self.disturbance_params = TensorDict(
                {k: torch.as_tensor(v).reshape(1, 3, -1) for k, v in params.items()}, batch_size=[1])

    def step(self, action):
        if self._position is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float32)
        if a.shape != (3,):
            raise ValueError(f"action must have shape (3,), got {a.shape}")
        if not math.isfinite(a.sum()):  # a NaN or an inf anywhere makes the sum non-finite
            raise ValueError("action contains NaN or inf values; refusing to propagate them into the dynamics")
        if self._step_index >= self.config.max_steps:
            raise RuntimeError(f"the episode ended (truncated after max_steps={self.config.max_steps} steps); "
                               "call reset()")
        u = np.maximum(np.minimum(a, self._bound), self._neg_bound)
        applied = u if self._scale is None else u * self._scale  # the saturated force in newtons
        force = applied + self._forces[self._step_index]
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


def _largest_disturbance(config: PlatformConfig) -> float:
    """The largest disturbance force per axis the config's sampler can draw (N)."""
    dist = config.disturbance
    return max(abs(v) for v in dist.amplitude) * dist.max_components


def _check_initial_state(config: PlatformConfig, x0: np.ndarray) -> None:
    """Refuses an initial state outside the config's initial position and velocity ranges."""
    for name, part, (lo, hi) in (("position", x0[:3], config.initial_position),
                                 ("velocity", x0[3:], config.initial_velocity)):
        if not (np.isfinite(part).all() and (part >= lo).all() and (part <= hi).all()):
            raise ValueError(f"options['initial_state'] {name} {part.tolist()} is outside the config's "
                             f"initial_{name} range [{lo}, {hi}] (widen it in the PlatformConfig)")


def _state_limit(config: PlatformConfig) -> np.ndarray:
    """Per-entry bound (6,) on ``[q, q']`` over an episode: the largest acceleration the saturated
    control, the disturbance and gravity can cause, integrated from the widest initial state for
    ``max_steps * dt`` seconds (with a margin for float32 rounding)."""
    bound = config.bound_tensor().double().numpy()
    force = bound + _largest_disturbance(config) + np.abs(np.asarray(config.gravity, dtype=np.float64))
    accel = np.abs(config.inverse_mass().double().numpy()) @ force
    horizon = config.max_steps * config.dt
    v0 = max(abs(v) for v in config.initial_velocity)
    q0 = max(abs(v) for v in config.initial_position)
    velocity = v0 + accel * horizon
    position = q0 + v0 * horizon + 0.5 * accel * horizon ** 2
    return (np.concatenate([position, velocity]) * 1.01 + 1.0).astype(np.float32)
