"""How much regulation needs a fine memory: the bounds behind the code-budget trade-off.

A machine with few states cannot hold a fine memory, and a fine memory is what regulating this
platform rests on. Five measurements, on 200 validation episodes (seed 1) unless noted:

* ``grid``: the disturbance observer + PD with lead (kp 0.25, kd 1, lead 4: the best of a small
  grid) reading its observation rounded to a grid of step ``s``, with the distinct grid cells it
  visits in 20,000 steps (100 episodes), jointly and per axis. The observer differences
  velocities, so a rounding error ``s`` becomes ``s / dt = 20 s`` in its estimate.
* ``memoryless``: the best policy without memory, an MLP of the observation and the previous
  action (``9 -> 128 -> 128 -> 3``, tanh), trained by backpropagation through the dynamics (the
  loss of :mod:`torchrl_a2.training.backprop`, 64 episodes an iteration, Adam 1e-3 cosine to 5e-5).
  A Moore machine whose only memory is its action is such a policy.
* ``states``: a machine with ``k`` ternary state units learned the same way, from scratch:
  ``s_t = round(tanh(f(o_t, a_{t-1}, s_{t-1})))`` (straight-through), ``a_t = 2 tanh(g(s_t))``,
  with the distinct states it visits in 20,000 steps.
* ``coded``: the same machine reading an ``m``-unit ternary code of the observation instead of the
  observation (``--observation-units``; a Moore machine over observation codes, as A² extracts), with
  the distinct observation codes it sees in 20,000 steps.
* ``annealed``: the ``states`` machine with its code blended in from the continuous signal over
  the first half, as ``train_coarse_codes`` blends its quantizers.

    python benchmarks/memory_bounds.py --json benchmarks/results/memory_bounds.json   # ~40 min, one thread
    python benchmarks/memory_bounds.py --parts grid --json /tmp/grid.json             # 30 s
    python benchmarks/memory_bounds.py --parts states --state-units 16 32 --json benchmarks/results/memory_bounds.json
    python benchmarks/memory_bounds.py --parts coded --state-units 16 --observation-units 12 24 \
        --json benchmarks/results/memory_bounds.json                                  # ~9 min a width, one thread
    python benchmarks/memory_bounds.py --parts annealed --state-units 16 --json benchmarks/results/memory_bounds.json
    python benchmarks/memory_bounds.py --parts states --state-units 16 --lr 3e-4 --tag _lr3e-4 --json ...
    python benchmarks/memory_bounds.py --parts states --state-units 16 --episodes 128 --tag _ep128 --json ...
"""
import argparse
import json
import math
import time
from pathlib import Path

import torch

from torchrl_a2.core.artifacts import atomic_write_json, read_json
from torchrl_a2.envs import DisturbedPlatformEnv, PlatformConfig
from torchrl_a2.evaluation import evaluation_episodes
from torchrl_a2.modules.quantization import ternary_round
from torchrl_a2.training.backprop import closed_loop_norms, regulation_loss

torch.set_num_threads(1)
parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--parts", nargs="*", default=["grid", "memoryless", "states"])
parser.add_argument("--grid-steps", type=float, nargs="*", default=[0.0, 0.01, 0.02, 0.05, 0.1])
parser.add_argument("--memoryless-iterations", type=int, default=2000)
parser.add_argument("--state-units", type=int, nargs="*", default=[4, 8])
parser.add_argument("--observation-units", type=int, nargs="*", default=[12])
parser.add_argument("--state-iterations", type=int, default=1500)
parser.add_argument("--lr", type=float, default=1e-3, help="Adam's learning rate (cosine to 5%% of it)")
parser.add_argument("--episodes", type=int, default=64, help="episodes an iteration")
parser.add_argument("--tag", default="", help="suffix of the entries' keys (a run with other --lr / --episodes)")
parser.add_argument("--json", required=True)
args = parser.parse_args()

platform = PlatformConfig()
validation = evaluation_episodes(200, seed=1, config=platform)
start = validation.reset()


def validation_R(step) -> float:
    with torch.no_grad():
        norms = closed_loop_norms(step, start["observation"], validation.disturbance_params, platform)
    return norms[:, 150:201].max(1).values.mean().item()


def distinct(rows: torch.Tensor) -> int:
    return len(torch.unique(rows, dim=0))


def grid_dob_pd(step_size: float, kp: float = 0.25, kd: float = 1.0, lead: float = 4.0) -> dict:
    def rounded(x):
        return x if step_size == 0 else torch.round(x / step_size) * step_size

    seen = []

    def step(observation, prev_action, state):
        q, v = rounded(observation[:, :3]), rounded(observation[:, 3:])
        seen.append(torch.cat([q, v], 1))
        prev_v, prev_d = (v.clone(), torch.zeros_like(v)) if state is None else state
        d_hat = (v - prev_v) / platform.dt - prev_action
        action = (-(kp * q + kd * v) - d_hat - lead * (d_hat - prev_d)).clamp(-2, 2)
        return action, (v.clone(), d_hat)

    R = validation_R(step)
    cells = torch.stack(seen, 1)[:100]  # [100 episodes, 200 steps, 6]
    return {"step": step_size, "R": R, "joint_cells": distinct(cells.reshape(-1, 6)),
            "per_axis_cells": distinct(cells[..., [0, 3]].reshape(-1, 2))}


def train(step, params, iterations: int, log_every: int = 100, codes=None, observation_codes=None,
          blend=None) -> list:
    """``blend``: the machine's ``{"alpha": ...}``, ramped 0 to 1 over the first half (1 at every
    validation point); None keeps the codes alone throughout."""
    recorded = [seen for seen in (codes, observation_codes) if seen is not None]
    optimizer = torch.optim.Adam(params, lr=args.lr)
    schedule = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda i: 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(i, iterations) / iterations)))
    curve, t0 = [], time.perf_counter()
    for it in range(iterations + 1):
        if it % log_every == 0 or it == iterations:
            for seen in recorded:
                seen.clear()
            if blend is not None:
                blend["alpha"] = 1.0  # validation reads the codes alone
            point = {"iteration": it, "R": validation_R(step), "wall_s": time.perf_counter() - t0}
            if codes is not None:
                point["distinct_states"] = distinct(torch.stack(codes, 1)[:100].reshape(-1, codes[0].shape[-1]))
            if observation_codes is not None:
                point["distinct_observation_codes"] = distinct(
                    torch.stack(observation_codes, 1)[:100].reshape(-1, observation_codes[0].shape[-1]))
            curve.append(point)
            print(json.dumps(point), flush=True)
        if it == iterations:
            break
        for seen in recorded:  # training steps record too; only the validation's codes are counted
            seen.clear()
        if blend is not None:
            blend["alpha"] = min(1.0, 2 * it / iterations)
        env = DisturbedPlatformEnv(args.episodes, platform, seed=1000 + it)
        td = env.reset()
        loss = regulation_loss(closed_loop_norms(step, td["observation"], env.disturbance_params, platform),
                               (150, 200), 0.05)
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        optimizer.step()
        schedule.step()
    return curve


def memoryless(iterations: int) -> list:
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(9, 128), torch.nn.Tanh(), torch.nn.Linear(128, 128), torch.nn.Tanh(),
                              torch.nn.Linear(128, 3))

    def step(observation, prev_action, state):
        return 2 * torch.tanh(net(torch.cat([observation, prev_action / 2], -1))), state
    return train(step, list(net.parameters()), iterations)


def ternary(x: torch.Tensor, alpha: float = 1.0) -> torch.Tensor:
    c = torch.tanh(x)
    return c + alpha * (ternary_round(c) - c)  # straight-through; alpha < 1 blends toward the code


def state_machine(units: int, iterations: int, observation_units: int = 0, anneal: bool = False) -> list:
    """``observation_units`` > 0: the machine reads a ternary code of the observation, not the observation.

    ``anneal``: the codes are blended from the continuous signal over the first half (``alpha`` 0 to 1),
    as ``train_coarse_codes`` does; the second half and every validation point use the codes alone.
    """
    torch.manual_seed(0)
    width = observation_units or 9
    encoder = torch.nn.Sequential(torch.nn.Linear(6, 64), torch.nn.Tanh(), torch.nn.Linear(64, observation_units)) \
        if observation_units else None
    f = torch.nn.Sequential(torch.nn.Linear(width + units, 128), torch.nn.Tanh(), torch.nn.Linear(128, 128), torch.nn.Tanh(),
                            torch.nn.Linear(128, units))
    g = torch.nn.Sequential(torch.nn.Linear(units, 64), torch.nn.Tanh(), torch.nn.Linear(64, 3))
    codes, observation_codes = [], []
    blend = {"alpha": 1.0}

    def step(observation, prev_action, state):
        state = observation.new_zeros(observation.shape[0], units) if state is None else state
        if encoder is None:
            inputs = torch.cat([observation, prev_action / 2], -1)
        else:  # a Moore machine over observation codes: the previous action is a function of the state
            inputs = ternary(encoder(observation), blend["alpha"])
            observation_codes.append(inputs.detach())
        state = ternary(f(torch.cat([inputs, state], -1)), blend["alpha"])
        codes.append(state.detach())
        return 2 * torch.tanh(g(state)), state
    params = list(f.parameters()) + list(g.parameters()) + (list(encoder.parameters()) if encoder else [])
    return train(step, params, iterations, codes=codes, observation_codes=observation_codes if encoder else None,
                 blend=blend if anneal else None)


out = read_json(args.json, "memory-bounds results") if Path(args.json).exists() else {}  # merged into, never lost


def save() -> None:  # after every measurement, atomically: an interrupted run keeps what it measured
    atomic_write_json(args.json, out)


if "grid" in args.parts:
    out["grid"] = [grid_dob_pd(s) for s in args.grid_steps]
    for row in out["grid"]:
        print(json.dumps(row))
    save()
if "memoryless" in args.parts:
    out["memoryless"] = memoryless(args.memoryless_iterations)
    save()
if "states" in args.parts:
    states = out.setdefault("states", {})  # one entry per width: a run for other widths keeps these
    for k in args.state_units:
        states[f"{k}{args.tag}"] = state_machine(k, args.state_iterations)
        save()
if "coded" in args.parts:
    coded = out.setdefault("coded", {})
    for k in args.state_units:
        for m in args.observation_units:
            coded[f"{m}/{k}{args.tag}"] = state_machine(k, args.state_iterations, observation_units=m)
            save()
if "annealed" in args.parts:  # the states machine, its code blended in over the first half
    annealed = out.setdefault("annealed", {})
    for k in args.state_units:
        annealed[f"{k}{args.tag}"] = state_machine(k, args.state_iterations, anneal=True)
        save()
