"""The disturbed free-floating platform as a batched TorchRL env and a gymnasium env."""
from torchrl_a2.envs.disturbances import SinusoidalDisturbance
from torchrl_a2.envs.platform import PlatformConfig, platform_step, state_norm
from torchrl_a2.envs.platform_env import DisturbedPlatformEnv
from torchrl_a2.envs.gym_env import DisturbedPlatformGymEnv, register_gymnasium

register_gymnasium()

__all__ = [
    "SinusoidalDisturbance",
    "PlatformConfig",
    "platform_step",
    "state_norm",
    "DisturbedPlatformEnv",
    "DisturbedPlatformGymEnv",
    "register_gymnasium",
]
