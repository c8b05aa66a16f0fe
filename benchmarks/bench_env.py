"""Environment throughput: the batched TorchRL env vs the gymnasium env stepped in a Python loop.

Same dynamics (one step function), random actions, measured in one process; medians of repeats.
    python benchmarks/bench_env.py [--repeats 5]
"""
import argparse
import statistics
import time

import gymnasium as gym
import numpy as np
import torch

import torchrl_a2.envs  # noqa: F401  (registers the gymnasium id)
from torchrl_a2.envs import DisturbedPlatformEnv


def batched_steps_per_s(n: int, steps: int = 200) -> float:
    env = DisturbedPlatformEnv(n, seed=0)
    env.rollout(steps, break_when_any_done=False)  # warm-up
    t = time.perf_counter()
    env.rollout(steps, break_when_any_done=False)
    return n * steps / (time.perf_counter() - t)


def batched_raw_steps_per_s(n: int, steps: int = 200) -> float:
    """Stepping with env.step + step_mdp-free reuse (no rollout bookkeeping)."""
    env = DisturbedPlatformEnv(n, seed=0)
    td = env.reset()
    t = time.perf_counter()
    for _ in range(steps):
        td["action"] = torch.rand(n, 3) * 4 - 2
        td = env.step(td)["next"]
    return n * steps / (time.perf_counter() - t)


def gym_steps_per_s(steps: int = 4000, env_id: str = "torchrl_a2/DisturbedPlatform-v0") -> float:
    """gymnasium loop, resets included (episodes of 200 steps); ``Pendulum-v1`` is the yardstick."""
    env = gym.make(env_id)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    low, high = env.action_space.low, env.action_space.high
    actions = rng.uniform(low, high, size=(steps, len(low))).astype(np.float32)
    t = time.perf_counter()
    for k in range(steps):
        _, _, _, trunc, _ = env.step(actions[k])
        if trunc:
            env.reset()
    return steps / (time.perf_counter() - t)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = {}
    for name, fn in [("gymnasium loop (N=1)", gym_steps_per_s),
                     ("gymnasium Pendulum-v1 loop (reference ODE)", lambda: gym_steps_per_s(env_id="Pendulum-v1")),
                     ("TorchRL rollout N=1", lambda: batched_steps_per_s(1)),
                     ("TorchRL rollout N=256", lambda: batched_steps_per_s(256)),
                     ("TorchRL rollout N=4096", lambda: batched_steps_per_s(4096)),
                     ("TorchRL env.step N=4096", lambda: batched_raw_steps_per_s(4096))]:
        rows[name] = statistics.median(fn() for _ in range(args.repeats))  # medians: the machines are shared
    gym_rate = rows["gymnasium loop (N=1)"]
    print("| env | env-steps/s (median) | ratio vs gymnasium |\n| --- | ---: | ---: |")
    for name, rate in rows.items():
        print(f"| {name} | {rate:,.0f} | {rate / gym_rate:.1f}x |")


if __name__ == "__main__":
    main()
