"""GPU against CPU, in one run: evaluation of 1000 episodes, one distillation round, the batched env.

Each figure is the median of ``--repeats`` runs after a warm-up, on every device given (default:
``cpu``, plus ``cuda`` when present); the report names the card. On the CPU, one torch thread.

    python benchmarks/bench_devices.py --json benchmarks/results/bench_devices.json
"""
from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import torch

from torchrl_a2.envs import DisturbedPlatformEnv
from torchrl_a2.evaluation import evaluate
from torchrl_a2.core.pretrained import load_pretrained
from torchrl_a2.training.distill import DistillConfig, distill


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, device, repeats: int) -> float:
    fn()  # warm-up: kernels, allocator, lazy imports
    _sync(device)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def env_steps_per_s(n: int, device: torch.device, repeats: int, steps: int = 200) -> float:
    env = DisturbedPlatformEnv(n, device=device, seed=0)
    action = torch.zeros(n, 3, device=device)

    def run():
        td = env.reset()
        for _ in range(steps):
            td["action"] = action
            td = env.step(td)["next"]
    return n * steps / timed(run, device, repeats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--devices", nargs="+", default=["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--env-sizes", type=int, nargs="+", default=[4096, 16384, 65536])
    parser.add_argument("--json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = {}
    for name in args.devices:
        device = torch.device(name)
        card = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU, 1 thread"
        net = load_pretrained("dobnet", device=device)
        qnet = load_pretrained("quantized", device=device)
        row = {"card": card,
               "evaluate_dobnet_1000_s": timed(lambda: evaluate(net.policy, episodes=1000, seed=0, device=device),
                                               device, args.repeats),
               "evaluate_quantized_1000_s": timed(lambda: evaluate(qnet.policy, episodes=1000, seed=0, device=device),
                                                  device, args.repeats)}
        cfg = DistillConfig(rounds=1, eval_every=10**6, checkpoint_every=10**6, eval_episodes=1)

        def one_round():
            student = load_pretrained("dobnet", device=device)
            with tempfile.TemporaryDirectory() as tmp:
                distill(student, tmp, cfg, logger=None, progress=False, resume=False, device=device)
        row["distill_one_round_s"] = timed(one_round, device, args.repeats)
        row["env_steps_per_s"] = {n: env_steps_per_s(n, device, args.repeats) for n in args.env_sizes}
        rows[name] = row
        print(json.dumps({name: row}, indent=1), flush=True)
    if "cpu" in rows and len(rows) > 1:
        for name, row in rows.items():
            if name != "cpu":
                print(f"{name} ({row['card']}) against the CPU: evaluation "
                      f"{rows['cpu']['evaluate_dobnet_1000_s'] / row['evaluate_dobnet_1000_s']:.1f}x, distillation round "
                      f"{rows['cpu']['distill_one_round_s'] / row['distill_one_round_s']:.1f}x, env at N = "
                      + ", ".join(f"{n}: {row['env_steps_per_s'][n] / rows['cpu']['env_steps_per_s'][n]:.1f}x"
                                  for n in args.env_sizes))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
