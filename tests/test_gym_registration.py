"""The gymnasium twin: registered by ``import torchrl_a2`` alone (no torch loaded by it), made by
``module:EnvId`` from a fresh process, a 200-step time limit, and ``check_env`` without a warning."""
import subprocess
import sys
import textwrap

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from torchrl_a2.envs import EPISODE_STEPS, GYM_ID, DisturbedPlatformGymEnv, PlatformConfig


def _fresh(code: str) -> subprocess.CompletedProcess:
    """Runs ``code`` in a new interpreter with every warning an error."""
    return subprocess.run([sys.executable, "-W", "error", "-c", textwrap.dedent(code)], capture_output=True,
                          text=True, timeout=120, env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})


def test_import_registers_without_loading_torch():
    proc = _fresh("""
        import sys
        import torchrl_a2
        import gymnasium as gym
        spec = gym.spec("torchrl_a2/DisturbedPlatform-v0")
        assert spec.max_episode_steps == 200, spec
        assert "torch" not in sys.modules, "registering imported torch"
        print("ok")
    """)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-2000:]


@pytest.mark.slow  # a fresh Python that imports torch and torchrl: 5 s of the quick subset
def test_module_env_id_syntax_from_a_fresh_process_and_check_env_silent():
    proc = _fresh("""
        import sys
        import gymnasium as gym
        from gymnasium.utils.env_checker import check_env
        assert "torchrl_a2" not in sys.modules
        env = gym.make("torchrl_a2:torchrl_a2/DisturbedPlatform-v0")
        assert env.spec.max_episode_steps == 200
        check_env(env.unwrapped)  # -W error: any warning of the checker fails here
        obs, info = env.reset(seed=0)
        steps = 0
        while True:
            obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
            steps += 1
            if terminated or truncated:
                break
        assert steps == 200 and truncated and not terminated
        print("ok")
    """)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-2000:]


def test_time_limit_is_the_config_episode_length():
    assert gym.spec(GYM_ID).max_episode_steps == EPISODE_STEPS == PlatformConfig().max_steps


@pytest.mark.parametrize("kwargs", [{}, {"config": PlatformConfig(mass=2.0, gravity=(0.0, 0.0, 1.0))}])
def test_check_env_passes_with_warnings_as_errors(kwargs):
    env = gym.make(GYM_ID, **kwargs)
    check_env(env.unwrapped)  # pytest's filterwarnings=error: a warning fails the test


def test_observation_bound_holds_under_extreme_actions():
    env = DisturbedPlatformGymEnv()
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        sign = np.ones(3, dtype=np.float32) * (1 if seed % 2 else -1)
        for _ in range(EPISODE_STEPS):
            obs, *_ = env.step(sign)  # full push one way: the fastest drift there is
            assert obs in env.observation_space


def test_bad_config_named():
    with pytest.raises(ValueError, match="config must be a PlatformConfig"):
        DisturbedPlatformGymEnv(config={"dt": 0.1})
