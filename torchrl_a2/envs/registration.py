"""The gymnasium registration of the platform's twin: light, so ``import torchrl_a2`` can run it.

This module imports neither torch nor the env: the entry point is a string, so gymnasium imports
:mod:`torchrl_a2.envs.gym_env` only when the env is made. :data:`EPISODE_STEPS` is the one source
of the platform's episode length (:class:`~torchrl_a2.envs.PlatformConfig` takes its default
``max_steps`` from it), so the registered ``max_episode_steps`` cannot drift from the config.

Examples:
    >>> import gymnasium as gym
    >>> register_gymnasium()
    >>> gym.spec(GYM_ID).max_episode_steps == EPISODE_STEPS == 200
    True
"""
from __future__ import annotations

__all__ = ["GYM_ID", "EPISODE_STEPS", "register_gymnasium"]

GYM_ID = "torchrl_a2/DisturbedPlatform-v0"
#: The platform's episode length in steps (``PlatformConfig().max_steps``).
EPISODE_STEPS = 200
_ENTRY_POINT = "torchrl_a2.envs.gym_env:DisturbedPlatformGymEnv"


def register_gymnasium() -> None:
    """Registers ``torchrl_a2/DisturbedPlatform-v0`` with ``max_episode_steps`` = :data:`EPISODE_STEPS`
    (idempotent; imports gymnasium, not torch)."""
    import gymnasium as gym

    if GYM_ID not in gym.registry:
        gym.register(id=GYM_ID, entry_point=_ENTRY_POINT, max_episode_steps=EPISODE_STEPS)
