"""Explain policies the package did not train by its own recipes: the numbers of docs/reproduction.md,
"Explaining other policies".

For each shipped TorchRL policy (trained with TorchRL's PPO by benchmarks/train_recurrent_ppo.py):
``explain`` with the ``machine_net`` route (``--route quantize``: the policy itself with OQ and HQ
inserted and finetuned, results under ``<task>/quantize``), the time of each step, the machine's sizes, how much of
it was recorded and how much queried, and the machine run alone on held-out episodes beside the
policy. Results go to a JSON file (merged by task).

``masked_pendulum`` has a continuous torque: the machine acts with ``action_levels`` evenly spaced
torques in [-2, 2]. Beside the machine it reports, on the same held-out episodes, the policy with its
torque rounded to those levels (what the levels alone cost) and uniformly random torques.

    python benchmarks/explain_policies.py --task parity masked_cartpole masked_pendulum --json benchmarks/results/explain_policies.json
    python benchmarks/explain_policies.py --route quantize --json benchmarks/results/explain_policies.json
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

from torchrl_a2.core.artifacts import atomic_write_json
from torchrl_a2.explain import ExplainConfig, ImitationConfig, QuantizeConfig, TaskFinetuneConfig, explain
from torchrl_a2.explain.envs import read_env
from torchrl_a2.explain.fidelity import episode_returns, run_episodes
from torchrl_a2.modules.moore_net import MooreMachineNetConfig
from torchrl_a2.modules.recurrent_policies import load_recurrent_policy
from torchrl_a2.pipeline.cli import override_explain_config

#: Per task: the shipped policy, its env's batch, and the explanation's settings.
TASKS = {
    "parity": ("parity_gru", 16, ExplainConfig(
        seed=2, episodes=64, fidelity_episodes=96, key_episodes=20, max_steps=30, observation_digits=2,
        net=MooreMachineNetConfig(4, (32,), (16,)),
        imitation=ImitationConfig(rounds=6, episodes_per_round=32, updates_per_round=60, batch_episodes=32,
                                  anneal_rounds=3, lr=6e-3))),
    "masked_cartpole": ("masked_cartpole_gru", 16, ExplainConfig(
        episodes=192, fidelity_episodes=96, key_episodes=20, max_steps=500, observation_digits=8,
        net=MooreMachineNetConfig(12, (64, 64), (32,)), restarts=1,
        imitation=ImitationConfig(rounds=16, episodes_per_round=32, updates_per_round=100, batch_episodes=16,
                                  anneal_rounds=4))),
    # 3 torque levels (-2, 0, 2): the policy rounded to them loses nothing (-202.6 against its own -207.9
    # on the held-out episodes), and its machine net imitates them better than 9 levels (agreement 0.78
    # and a machine return of -729 with 9 levels, 16 rounds of 100 updates).
    # Then 150 PPO iterations on the task (lr 1e-5; gamma 0.9 and rewards / 10, as the policy's own
    # PPO): imitation alone left the machine 18.5% below the policy's return at 90.5% agreement.
    "masked_pendulum": ("masked_pendulum_gru", 16, ExplainConfig(
        episodes=192, fidelity_episodes=96, key_episodes=20, max_steps=200, observation_digits=8, action_levels=3,
        net=MooreMachineNetConfig(12, (64, 64), (32,)), restarts=1,
        imitation=ImitationConfig(rounds=24, episodes_per_round=32, updates_per_round=150, batch_episodes=16,
                                  anneal_rounds=4),
        finetune=TaskFinetuneConfig(iterations=150, lr=1e-5, gamma=0.9, reward_scale=0.1))),
}


#: The quantize route per task: 6 observation digits and 8 state digits (12 state digits grew masked
#: CartPole's machine past what can be completed; 8 observation digits too), 12 rounds at lr 1e-3.
QUANTIZE = QuantizeConfig(hidden_digits=8, rounds=12, episodes_per_round=32, updates_per_round=50, lr=1e-3,
                          lr_min=3e-5)
QUANTIZE_TASKS = {
    "parity": ("parity_gru", 16, ExplainConfig(
        route="quantize", seed=2, episodes=64, fidelity_episodes=96, key_episodes=20, max_steps=30, observation_digits=2,
        quantize=QuantizeConfig(hidden_digits=4, rounds=2))),
    # 100 CartPoles side by side: a TorchRL step's overhead is shared by 100 env steps (192 episodes
    # of the quantized policy took 87 s on 16 envs, 23 s on 96, on one busy core)
    "masked_cartpole": ("masked_cartpole_gru", 100, ExplainConfig(
        route="quantize", episodes=200, fidelity_episodes=100, key_episodes=20, max_steps=500, observation_digits=6,
        quantize=QuantizeConfig(hidden_digits=8, rounds=6, episodes_per_round=100, updates_per_round=150, lr=1e-3,
                                lr_min=3e-5))),
    "masked_pendulum": ("masked_pendulum_gru", 16, ExplainConfig(
        route="quantize", episodes=192, fidelity_episodes=96, key_episodes=20, max_steps=200, observation_digits=6,
        action_levels=3, quantize=QUANTIZE)),
}


class _Torque(nn.Module):
    """The policy's torque rounded to the machine's levels, or (``random``) a uniform random torque."""

    def __init__(self, levels, random: bool):
        super().__init__()
        self.levels, self.random = levels, random
        self.generator = torch.Generator().manual_seed(0)  # the same random torques on every run

    def forward(self, action: torch.Tensor) -> torch.Tensor:
        if self.random:
            u = torch.rand(action.shape, generator=self.generator)
            return self.levels.low + (self.levels.high - self.levels.low) * u
        return self.levels.value(self.levels.index_of(action))


def box_references(policy, env, config: ExplainConfig) -> dict:
    """Mean returns on the held-out episodes of the policy on the machine's levels and of random torques."""
    levels = read_env(env, config.observation_key, config.action_levels).actions
    out = {}
    for name, random in (("policy_on_levels_return", False), ("random_return", True)):
        module = TensorDictSequential(policy, TensorDictModule(_Torque(levels, random), ["action"], ["action"]))
        run, _ = run_episodes(module, env, config.fidelity_episodes, config.held_out_seed, config.max_steps)
        out[name] = float(episode_returns(run).double().mean())
    return out


#: The seed of the larger held-out check (``--check-episodes``): far from every seed an explanation
#: fits or selects on (imitation ``seed + r``, recording +10,000, fidelity +20,000, the finetuning's
#: validation +30,000 and collection from +40,000 on, 1,000 apart per validation).
CHECK_SEED = 900_000


def return_gap(fidelity: dict) -> float:
    """How far the machine's return is from the policy's, relative to the policy's own (returns are
    negative on Pendulum, so the ratio alone reads the wrong way)."""
    return abs(fidelity["machine_return"] - fidelity["policy_return"]) / abs(fidelity["policy_return"])


def held_out_check(ex, policy, env, config: ExplainConfig, episodes: int) -> dict:
    """The machine alone beside the policy on ``episodes`` more held-out episodes (seed
    :data:`CHECK_SEED`; rounded up to a multiple of the env's batch)."""
    batch = max(int(env.batch_size.numel()), 1)
    episodes = -(-episodes // batch) * batch
    t = time.perf_counter()
    check = ex.source.fidelity(ex.reduced, policy, env, episodes, CHECK_SEED, config.max_steps)
    check.pop("rollout", None)
    check.update(seed=CHECK_SEED, wall_s=time.perf_counter() - t)
    if check["policy_return"] < 0:  # Pendulum
        check["return_gap"] = return_gap(check)
    return check


def run(task: str, out_dir: Path | None, route: str = "machine_net", overrides=(), check_episodes: int = 0) -> dict:
    name, num_envs, config = (TASKS if route == "machine_net" else QUANTIZE_TASKS)[task]
    config = override_explain_config(config, overrides)
    policy, make_env = load_recurrent_policy(name)
    env = make_env(num_envs=num_envs, seed=0)
    t = time.perf_counter()
    ex = explain(policy, env, config, progress=True)
    wall = time.perf_counter() - t
    if out_dir is not None:
        ex.save(out_dir / (task if route == "machine_net" else f"{task}_{route}"))
    out = {"policy": name, "wall_s": wall, "timing": ex.summary["timing"], "sizes": ex.summary["sizes"],
           "completion": ex.summary["completion"], "fidelity": ex.fidelity,
           "imitation_rounds": sum("round" in h for h in ex.summary["imitation"]), "imitation": ex.summary["imitation"],
           "config": ex.summary["config"]}
    if read_env(env, config.observation_key, config.action_levels).actions.kind == "box":
        out["references"] = box_references(policy, env, config)
        out["references"]["return_gap"] = return_gap(ex.fidelity)
    if check_episodes:
        out["check"] = held_out_check(ex, policy, env, config, check_episodes)
    return out


def check_saved(task: str, directory: Path, episodes: int, results: dict) -> dict:
    """:func:`held_out_check` of the explanation a run saved (``--out``) under ``directory/task``;
    refused unless its held-out fidelity is the benchmark row's (the row's own machine)."""
    from torchrl_a2.explain import Explanation

    name, num_envs, config = TASKS[task]
    ex = Explanation.load(directory / task)
    if results.get(task, {}).get("fidelity") != ex.fidelity:
        raise SystemExit(f"{directory / task}: its held-out fidelity is not the {task!r} row's; rerun the task "
                         f"with --out to save the row's own explanation")
    policy, make_env = load_recurrent_policy(name)
    return held_out_check(ex, policy, make_env(num_envs=num_envs, seed=0), config, episodes)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--route", default="machine_net", choices=["machine_net", "quantize"])
    parser.add_argument("--json", type=Path, default=None, help="merge the results into this JSON file")
    parser.add_argument("--out", type=Path, default=None, help="also save each explanation under OUT/<task>")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="PATH=VALUE",
                        help="change a field of each task's config, as torchrl-a2 explain --set does "
                             "(imitation.keep_rounds=24): a variant to print, so leave out --json")
    parser.add_argument("--check-episodes", type=int, default=0, metavar="N",
                        help=f"also run the machine beside the policy on N more held-out episodes (seed {CHECK_SEED})")
    parser.add_argument("--check-saved", type=Path, default=None, metavar="DIR",
                        help="instead of explaining: the --check-episodes check of the explanations a run saved "
                             "under DIR/<task> with --out (each must be its --json row's)")
    args = parser.parse_args()
    if args.check_saved is not None:
        if args.json is None or not args.json.exists() or not args.check_episodes:
            parser.error("--check-saved needs --check-episodes N and the --json file holding the rows")
        results = json.loads(args.json.read_text())
        for task in args.task:
            c = results[task]["check"] = check_saved(task, args.check_saved, args.check_episodes, results)
            atomic_write_json(args.json, results)
            print(f"{task}: {c}")
        return
    if args.overrides and args.json is not None:
        parser.error("--set makes a variant of the benchmark's configs: print it, leave out --json")
    torch.set_num_threads(1)
    results = json.loads(args.json.read_text()) if args.json is not None and args.json.exists() else {}
    for task in args.task:
        r = run(task, args.out, args.route, args.overrides, args.check_episodes)
        if args.route == "machine_net":
            results[task] = {**r, "quantize": results.get(task, {}).get("quantize")} if results.get(task, {}).get(
                "quantize") else r
        else:
            results.setdefault(task, {})["quantize"] = r
        f = r["fidelity"]
        print(f"{task}: {r['sizes']['reduced_states']} states, agreement {f['agreement']:.4f} "
              f"(95% {f['agreement_ci95'][0]:.4f}-{f['agreement_ci95'][1]:.4f}), fallback {f['fallback']:.4f}, "
              f"return {f['machine_return']:.1f} vs {f['policy_return']:.1f}; {r['wall_s']:.0f} s {r['timing']}"
              f"{' ' + str(r['references']) if 'references' in r else ''}")
        if "check" in r:
            c = r["check"]
            gap = f" (gap {c['return_gap']:.1%})" if "return_gap" in c else ""
            print(f"{task}, {c['episodes']} more held-out episodes (seed {c['seed']}): agreement {c['agreement']:.4f} "
                  f"(95% {c['agreement_ci95'][0]:.4f}-{c['agreement_ci95'][1]:.4f}), fallback {c['fallback']:.4f}, "
                  f"return {c['machine_return']:.1f} vs {c['policy_return']:.1f}{gap}; {c['wall_s']:.0f} s")
        if args.json is not None:
            atomic_write_json(args.json, results)


if __name__ == "__main__":
    main()
