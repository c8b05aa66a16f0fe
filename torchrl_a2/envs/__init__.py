"""The disturbed free-floating platform as a batched TorchRL env and a gymnasium env.

The names load on first use, so importing :mod:`torchrl_a2.envs.registration` (which
``import torchrl_a2`` does, to register the gymnasium twin) pulls in no torch.
"""
from __future__ import annotations

import importlib

from torchrl_a2.envs.registration import EPISODE_STEPS, GYM_ID, register_gymnasium

#: Name -> the submodule that defines it.
_EXPORTS = {
    "SinusoidalDisturbance": "torchrl_a2.envs.disturbances",
    "PlatformConfig": "torchrl_a2.envs.platform", "platform_step": "torchrl_a2.envs.platform",
    "state_norm": "torchrl_a2.envs.platform",
    "DisturbedPlatformEnv": "torchrl_a2.envs.platform_env",
    "DisturbedPlatformGymEnv": "torchrl_a2.envs.gym_env",
}

register_gymnasium()

__all__ = [*_EXPORTS, "register_gymnasium", "GYM_ID", "EPISODE_STEPS"]


def __getattr__(name: str):
    """Loads an exported name from its submodule on first use."""
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'torchrl_a2.envs' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
