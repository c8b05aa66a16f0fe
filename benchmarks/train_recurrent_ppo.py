"""Train a GRU policy by PPO with TorchRL's own pieces: one readable script (CleanRL style).

Tasks: ``parity`` (:class:`~torchrl_a2.envs.memory.ModularCountEnv`, answer the parity of the bits
seen so far), ``masked_cartpole`` (CartPole-v1 with its velocities hidden) and ``masked_pendulum``
(Pendulum-v1 with its angular velocity hidden, a continuous torque in [-2, 2]). The policy is the
standard TorchRL recurrent actor of :func:`~torchrl_a2.modules.recurrent_policies.make_gru_policy`
(one-hot actions; for the Box torque a ``TanhNormal`` with a learned state-independent scale); the
critic a separate GRU. Pieces: ``torchrl.collectors.Collector``, ``torchrl.objectives.ClipPPOLoss``,
``torchrl.objectives.value.GAE`` (with ``deactivate_vmap=True``, inside ``set_recurrent_mode(True)``),
a ``CSVLogger``. PPO only: no supervised warm start.

Model selection uses validation episodes (seed ``--seed + 5000``); the reported numbers come from
held-out test episodes (seed ``--seed + 10000``) under deterministic exploration (the mode), after
training, beside uniformly random actions on the same episodes (a reference). The best checkpoint (weights + config + metrics, loadable with ``weights_only=True``) is
``OUT/policy.pt``; the shipped assets ``torchrl_a2/assets/{parity,masked_cartpole,masked_pendulum}_gru.pt``
are copies. ``--test-only`` scores the checkpoint already in ``OUT`` again (no training).

Training stops early once the validation score reaches ``--target`` (parity: every answer right;
masked CartPole: 500 on every validation episode; masked Pendulum: a mean return of -150 on the
validation episodes), else after ``--frames``.

Usage (the shipped assets, 2-core machine, 1 thread)::

    python benchmarks/train_recurrent_ppo.py --task parity --seed 0 --out runs/parity
    python benchmarks/train_recurrent_ppo.py --task masked_cartpole --seed 0 --out runs/cartpole
    cp runs/parity/policy.pt torchrl_a2/assets/parity_gru.pt
    cp runs/cartpole/policy.pt torchrl_a2/assets/masked_cartpole_gru.pt
    python benchmarks/train_recurrent_ppo.py --task masked_pendulum --seed 0 --out runs/masked_pendulum
    cp runs/masked_pendulum/policy.pt torchrl_a2/assets/masked_pendulum_gru.pt

Measured: parity stopped after 20,480 frames (~14 s wall), test accuracy 1.0 on 1,000 episodes;
masked CartPole after 165,888 frames (~3 min 13 s wall), test return 500.0 (min 500) on 100 episodes;
masked Pendulum ran its 601,600 frames (~20 min wall, the best validation -175.0 at 438,400 frames),
test return -173.8 (min -427.1) on 100 episodes, random torques -1194.5 on the same episodes (a
full-state PPO policy scores about -150 to -200).
A rerun with the same seed gives the same weights (parity checked bit for bit).
One intra-op thread (``--threads 1``, the default) is much faster on small machines.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from torchrl.record.loggers import CSVLogger
from tqdm.auto import tqdm

from torchrl_a2.modules.recurrent_policies import (episode_returns, make_gru_critic, make_gru_policy, make_task_env,
                                                   save_recurrent_policy, with_recurrent_transforms)

# Per-task defaults (a flag given on the command line wins). Parity uses gamma 0: an answer changes
# neither the later symbols nor the later rewards, so future rewards would only add variance.
# Masked CartPole collects 128-step windows (episodes cross them), hence the "scan" GRU backend.
# Masked Pendulum collects whole 200-step episodes (every row starts at a reset: "pad" is enough) and
# uses gamma 0.9 and 10 epochs, the usual PPO settings for Pendulum (a short horizon suffices to swing up).
DEFAULTS = {
    "parity": dict(frames=400_000, num_envs=64, rollout=20, hidden=16, lr=3e-3, gamma=0.0, lmbda=0.95,
                   epochs=4, minibatches=4, entropy=0.01, reward_scale=1.0, backend="pad", max_steps=20,
                   eval_episodes=500, test_episodes=1000, eval_every=5, target=1.0),
    "masked_cartpole": dict(frames=1_500_000, num_envs=16, rollout=128, hidden=32, lr=1e-3, gamma=0.99,
                            lmbda=0.95, epochs=4, minibatches=4, entropy=0.01, reward_scale=0.1, backend="scan",
                            max_steps=500, eval_episodes=32, test_episodes=100, eval_every=10, target=500.0),
    "masked_pendulum": dict(frames=600_000, num_envs=16, rollout=200, hidden=32, lr=1e-3, gamma=0.9,
                            lmbda=0.95, epochs=10, minibatches=4, entropy=0.0, reward_scale=0.1, backend="pad",
                            max_steps=200, eval_episodes=32, test_episodes=100, eval_every=2, target=-150.0),
}


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", choices=sorted(DEFAULTS), default="parity")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="run directory (default runs/recurrent_ppo_<task>)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--embed", type=int, default=32)
    p.add_argument("--clip", type=float, default=0.2)
    p.add_argument("--critic-coeff", type=float, default=0.5)
    p.add_argument("--max-grad-norm", type=float, default=0.5)
    p.add_argument("--test-only", action="store_true", help="score the checkpoint in OUT again, no training")
    for name, value in DEFAULTS["parity"].items():  # task defaults, filled in after parsing
        p.add_argument(f"--{name.replace('_', '-')}", type=type(value), default=None)
    args = p.parse_args(argv)
    for name, value in DEFAULTS[args.task].items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    args.out = args.out or Path("runs") / f"recurrent_ppo_{args.task}"
    return args


def build(args):
    """The actor, the critic, and a factory of envs carrying their transforms."""
    probe = make_task_env(args.task, num_envs=1, seed=0)
    obs_size = probe.observation_spec["observation"].shape[-1]
    n_actions = probe.action_spec.shape[-1]
    box = probe.action_spec if probe.action_spec.dtype.is_floating_point else None  # continuous: a TanhNormal
    actor = make_gru_policy(obs_size, n_actions, args.hidden, embed_size=args.embed, recurrent_backend=args.backend,
                            spec=box)
    critic = make_gru_critic(obs_size, args.hidden, embed_size=args.embed, recurrent_backend=args.backend)

    def env_for(num_envs: int, seed: int):
        return with_recurrent_transforms(make_task_env(args.task, num_envs=num_envs, seed=seed), actor, critic)

    return actor, critic, env_for


def score(actor, env_for, args, episodes: int, seed: int) -> dict:
    """Deterministic first-episode returns on ``episodes`` episodes of seed ``seed``."""
    returns = episode_returns(actor, env_for(episodes, seed), args.max_steps)
    out = {"episodes": episodes, "seed": seed, "return_mean": returns.mean().item(),
           "return_min": returns.min().item()}
    if args.task == "parity":  # the fraction of correct answers per step
        out["accuracy"] = returns.sum().item() / (episodes * args.max_steps)
    return out


def metric(s: dict) -> float:
    return s.get("accuracy", s["return_mean"])


def ppo_update(batch, loss_fn, gae, optim, args) -> dict:
    """GAE once on the batch, then ``epochs`` passes over minibatches of whole rows (sequences)."""
    batch = batch.exclude("state_value")  # recorded while collecting; GAE recomputes it with the next values
    batch["next", "reward"] = batch["next", "reward"] * args.reward_scale
    with torch.no_grad(), set_recurrent_mode(True):
        gae(batch)
    n = batch.shape[0]
    logs = []
    for _ in range(args.epochs):
        for rows in torch.randperm(n).chunk(args.minibatches):
            losses = loss_fn(batch[rows])
            total = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
            optim.zero_grad()
            total.backward()
            torch.nn.utils.clip_grad_norm_(loss_fn.parameters(), args.max_grad_norm)
            optim.step()
            logs.append({k: v.item() for k, v in losses.items() if v.numel() == 1})
    return {k: sum(d[k] for d in logs) / len(logs) for k in logs[0]}


def train(args) -> dict:
    torch.manual_seed(args.seed)
    actor, critic, env_for = build(args)
    collect_policy = TensorDictSequential(actor, critic)  # the critic's hidden state is recorded too
    collector = Collector(env_for(args.num_envs, args.seed), collect_policy,
                          frames_per_batch=args.num_envs * args.rollout, total_frames=args.frames)
    loss_fn = ClipPPOLoss(actor, critic, clip_epsilon=args.clip, entropy_coeff=args.entropy,
                          critic_coeff=args.critic_coeff, loss_critic_type="smooth_l1", normalize_advantage=True)
    gae = GAE(gamma=args.gamma, lmbda=args.lmbda, value_network=critic, deactivate_vmap=True)
    optim = torch.optim.Adam(loss_fn.parameters(), lr=args.lr)
    logger = CSVLogger(exp_name="log", log_dir=str(args.out))
    best, frames, start = -float("inf"), 0, time.time()
    bar = tqdm(total=args.frames, desc=f"ppo {args.task}")
    for i, batch in enumerate(collector):
        frames += batch.numel()
        batch = batch.reshape(args.num_envs, args.rollout) if batch.ndim == 1 else batch
        logs = ppo_update(batch, loss_fn, gae, optim, args)
        if i % args.eval_every == 0:
            val = score(actor, env_for, args, args.eval_episodes, args.seed + 5000)
            logs["val_" + ("accuracy" if "accuracy" in val else "return")] = metric(val)
            if metric(val) >= best:
                best = metric(val)
                save_recurrent_policy(args.out / "policy.pt", actor, args.task, recipe=vars_of(args),
                                      metrics={"validation": val, "frames": frames})
            bar.set_postfix(val=f"{metric(val):.3f}", best=f"{best:.3f}")
        for k, v in logs.items():
            logger.log_scalar(k, v, step=frames)
        bar.update(batch.numel())
        if best >= args.target:
            break
    collector.shutdown()
    torch.set_num_threads(args.threads)  # closing envs may reset the thread count
    bar.close()
    return {"frames": frames, "wall_s": time.time() - start, "best_validation": best}


def vars_of(args) -> dict:
    return {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}


def test(args, run: dict | None) -> dict:
    """Reloads the best checkpoint, scores it on held-out test seeds, stores the metrics in it."""
    from torchrl_a2.core.checkpoint import load_checkpoint
    from torchrl_a2.modules.recurrent_policies import load_recurrent_policy

    actor, make_env = load_recurrent_policy(args.out / "policy.pt")
    env_for = lambda n, seed: with_recurrent_transforms(make_env(num_envs=n, seed=seed), actor)  # noqa: E731
    result = score(actor, env_for, args, args.test_episodes, args.seed + 10_000)
    torch.manual_seed(args.seed + 10_000)  # the random actions' draw
    random = episode_returns(None, make_env(num_envs=args.test_episodes, seed=args.seed + 10_000), args.max_steps)
    result.update(random_return_mean=random.mean().item(), random_return_min=random.min().item())
    payload = load_checkpoint(args.out / "policy.pt")
    metrics = {**payload["metrics"], "test": result, "train": run or payload["metrics"].get("train")}
    save_recurrent_policy(args.out / "policy.pt", actor, args.task, recipe=payload["recipe"], metrics=metrics)
    return metrics


def main(argv=None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    run = None if args.test_only else train(args)
    metrics = test(args, run)
    (args.out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    print(json.dumps(metrics, indent=2))
    return metrics


if __name__ == "__main__":
    main()
