"""The disturbed free-floating platform as a batched TorchRL env and a gymnasium env.

The names load on first use, so importing :mod:`torchrl_a2.envs.registration` (which
``import torchrl_a2`` does, to register the gymnasium twin) pulls in no torch.
"""
from __future__ import annotations

from torchrl_a2._lazy import lazy_exports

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


__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
