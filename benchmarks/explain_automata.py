"""Explain policies of memory tasks whose minimal automaton is known, as a user would check ``explain``.

Each task is a :class:`~torchrl_a2.envs.memory.MooreTaskEnv`: answer what a Moore machine emits after
each symbol of a random sequence (20 answers an episode). The machines are the running sum mod 3 and
mod 4 and random minimal machines of 3 to 6 states (:func:`~torchrl_a2.envs.memory.random_moore_task`,
fixed seeds), none of them tuned for. Two policies per task:

* ``oracle``: :class:`~torchrl_a2.envs.memory.MooreTaskOracle`, right on every step (a recurrent
  module with a primer);
* ``gru``: the standard TorchRL GRU actor (:func:`~torchrl_a2.modules.recurrent_policies.make_gru_policy`,
  32 units) trained here by cross-entropy on the oracle's answers (a plain supervised loop, no package
  recipe) until it is right on 99% of the steps of fresh episodes.

Each policy is explained by ``explain(policy, env, ExplainConfig(max_steps=40, route=...))``, the
defaults otherwise, and checked as item 6 of the explain issue asks: the minimized machine's states
against :func:`~torchrl_a2.envs.memory.minimal_task_states`, and the machine run alone on episodes
of 40 answers (twice the recorded length, other seeds) for its per-step accuracy.

    python benchmarks/explain_automata.py --json benchmarks/results/explain_automata.json
    python benchmarks/explain_automata.py --route quantize --policy gru --json benchmarks/results/explain_automata.json
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from torchrl.modules import set_recurrent_mode

from torchrl_a2.core.artifacts import atomic_write_json
from torchrl_a2.envs.memory import MooreTaskEnv, MooreTaskOracle, ModularCountEnv, minimal_task_states, random_moore_task
from torchrl_a2.explain import ExplainConfig, explain
from torchrl_a2.explain.envs import policy_env, rollout_episodes
from torchrl_a2.modules.recurrent_policies import episode_returns, make_gru_policy, with_recurrent_transforms


def count_task(n_symbols: int, modulus: int):
    env = ModularCountEnv(1, n_symbols=n_symbols, modulus=modulus)
    return env.transitions.numpy(), env.outputs.numpy()


#: name -> (transitions, outputs): the running sums and random minimal machines (states, symbols, outputs, seed).
TASKS = {
    "mod3": lambda: count_task(2, 3),
    "mod4": lambda: count_task(2, 4),
    "random3x3": lambda: random_moore_task(3, 3, 2, seed=2),
    "random4": lambda: random_moore_task(4, 2, 2, seed=0),
    "random5": lambda: random_moore_task(5, 2, 2, seed=1),
    "random6x3": lambda: random_moore_task(6, 2, 3, seed=3),
}


def train_gru(transitions, outputs, seed: int = 0, hidden: int = 32, target: float = 0.99, max_updates: int = 3000):
    """A TorchRL GRU actor trained on the oracle's answers (64 fresh episodes a step), until it is right
    on ``target`` of the steps of 256 fresh episodes: ``(policy, accuracy, updates)``."""
    oracle = MooreTaskOracle(transitions, outputs)
    n_symbols, n_actions = transitions.shape[1], oracle.n_actions
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        policy = make_gru_policy(n_symbols, n_actions, hidden_size=hidden, embed_size=16)
    env = with_recurrent_transforms(MooreTaskEnv(transitions, outputs, batch_size=64, seed=seed), oracle, policy)
    optimizer = torch.optim.Adam(policy.parameters(), lr=3e-3)
    accuracy, update = 0.0, 0
    for update in range(1, max_updates + 1):
        with torch.no_grad():
            td = env.rollout(20, oracle, break_when_any_done=False)
        with set_recurrent_mode(True):
            logits = policy(td.exclude("action"))["logits"]
        loss = torch.nn.functional.cross_entropy(logits.flatten(0, 1), td["action"].argmax(-1).flatten())
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if update % 100 == 0 or update == max_updates:
            accuracy = policy_accuracy(policy, transitions, outputs, seed=10_000 + update)
            if accuracy >= target:
                break
    return policy, accuracy, update


def policy_accuracy(policy, transitions, outputs, seed: int, steps: int = 20, episodes: int = 256) -> float:
    """Share of right answers of ``policy`` acting alone (deterministic) on fresh episodes."""
    env = with_recurrent_transforms(MooreTaskEnv(transitions, outputs, batch_size=episodes, steps=steps, seed=seed),
                                    policy)
    return float(episode_returns(policy, env, steps).mean()) / steps  # a reward of 1 per right answer


def check(task: str, kind: str, route: str, seed: int) -> dict:
    transitions, outputs = TASKS[task]()
    row = {"task": task, "policy": kind, "route": route, "transitions": transitions.tolist(),
           "outputs": outputs.tolist(), "minimal_states": minimal_task_states(transitions, outputs)}
    t = time.perf_counter()
    if kind == "oracle":
        policy = MooreTaskOracle(transitions, outputs)
    else:
        policy, row["policy_accuracy"], row["policy_updates"] = train_gru(transitions, outputs, seed)
        row["policy_reached_target"] = row["policy_accuracy"] >= 0.99  # else its machine checks a weaker policy
    row["policy_train_s"] = time.perf_counter() - t
    env = MooreTaskEnv(transitions, outputs, batch_size=16, seed=seed)
    t = time.perf_counter()
    ex = explain(policy, env, ExplainConfig(route=route, max_steps=40, seed=seed), progress=False)
    row["explain_s"] = time.perf_counter() - t
    machine = ex.machine_policy()
    long_env = MooreTaskEnv(transitions, outputs, batch_size=16, steps=40, seed=seed + 50_000)
    td = rollout_episodes(policy_env(long_env, machine), machine, 64, seed + 50_000, 50)
    row.update(reduced_states=int(ex.reduced.n_states), proven_minimal=bool(ex.reduced.proven_minimal),
               exact=int(ex.reduced.n_states) == row["minimal_states"],
               long_accuracy=float(td["next", "reward"][td["valid"]].mean()),
               agreement=ex.fidelity["agreement"], fallback=ex.fidelity["fallback"],
               trainings=1 + max((h.get("restart", 0) for h in ex.summary["imitation"]), default=0),
               timing=ex.summary["timing"])
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--policy", nargs="+", default=["oracle", "gru"], choices=["oracle", "gru"])
    parser.add_argument("--route", default="machine_net", choices=["machine_net", "quantize"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None, help="merge the rows into this JSON file")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.route == "quantize" and "oracle" in args.policy:
        parser.error("the quantize route needs a GRU or LSTM policy: --policy gru")
    results = json.loads(args.json.read_text()) if args.json is not None and args.json.exists() else {}
    for task in args.task:
        for kind in args.policy:
            row = check(task, kind, args.route, args.seed)
            results[f"{task}/{kind}/{args.route}/seed{args.seed}"] = row
            print(f"{task} {kind} {args.route}: {row['reduced_states']} states (minimal {row['minimal_states']}), "
                  f"x2 accuracy {row['long_accuracy']:.4f}, agreement {row['agreement']:.4f}, "
                  f"{row['explain_s']:.0f} s", flush=True)
            if args.json is not None:
                atomic_write_json(args.json, results)


if __name__ == "__main__":
    main()
