"""On-policy actor-critic training of the DOB-net with TorchRL (the paper's step one; PPO optional).

TorchRL's ``Collector`` gathers ``[envs, rollout_steps]`` batches from the batched env (with
``num_workers > 1``, ``MultiSyncCollector`` gathers them from that many processes, each stepping
``envs / num_workers`` platforms, and concatenates them along the batch), ``GAE``
computes advantages (the episode end is a truncation, so it bootstraps) and ``A2CLoss`` or
``ClipPPOLoss`` gives the gradients. The actor's GRU runs in recurrent mode over each batch.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from functools import partial
from pathlib import Path
import time

import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import Compose, InitTracker, RewardScaling, TransformedEnv
from torchrl.modules import set_recurrent_mode
from torchrl.modules.utils import get_primers_from_module
from torchrl.objectives import A2CLoss, ClipPPOLoss
from torchrl.objectives.value import GAE
from tqdm.auto import tqdm

from torchrl_a2.core.devices import resolve_device
from torchrl_a2.envs import DisturbedPlatformEnv, PlatformConfig
from torchrl_a2.training.common import (ResumableState, evaluation_metrics, isolated_rng, log_record, make_logger,
                                       require_positive)

__all__ = ["ActorCriticConfig", "train_actor_critic"]


@dataclass(frozen=True)
class ActorCriticConfig:
    """A2C/PPO recipe. ``rollout_steps`` must divide the episode length (fast GRU padding).

    ``num_workers`` > 1 collects in that many processes (``envs`` must be a multiple of it). The
    same seed and the same ``num_workers`` reproduce a run; another ``num_workers`` splits the
    platforms, their seeds and the exploration noise differently, so it gives another (equally
    valid) run, and ``num_workers = 1`` is the single-process recipe unchanged.
    """

    algorithm: str = "a2c"
    total_frames: int = 20_000_000
    envs: int = 256
    rollout_steps: int = 50
    gamma: float = 0.99
    lmbda: float = 0.95
    lr: float = 3e-4
    critic_lr: float = 1e-3
    entropy_coeff: float = 0.0
    critic_coeff: float = 1.0
    reward_scale: float = 0.05
    grad_clip: float = 0.5
    ppo_epochs: int = 4
    ppo_clip: float = 0.2
    eval_every: int = 50
    eval_episodes: int = 200
    eval_seed: int = 10_000
    checkpoint_every: int = 20
    seed: int = 2
    num_workers: int = 1

    def __post_init__(self):
        if self.algorithm not in ("a2c", "ppo"):
            raise ValueError(f"algorithm must be 'a2c' or 'ppo', got {self.algorithm!r}")
        require_positive(self, "total_frames", "envs", "rollout_steps", "eval_every", "checkpoint_every", "num_workers")
        if self.envs % self.num_workers:
            raise ValueError(f"envs ({self.envs}) must be a multiple of num_workers ({self.num_workers})")

    @property
    def frames_per_batch(self) -> int:
        return self.envs * self.rollout_steps


def _training_env(config: ActorCriticConfig, platform: PlatformConfig, actor, seed: int,
                  device=None) -> TransformedEnv:
    primers = get_primers_from_module(actor, warn=False)
    transforms = [InitTracker()] + ([primers] if primers is not None else [])
    # Raw rewards are about -17 a step early on: scale them or the critic loss explodes.
    transforms.append(RewardScaling(loc=0.0, scale=config.reward_scale))
    # TransformedEnv moves the transforms (primers, scaling) to the env's device.
    return TransformedEnv(DisturbedPlatformEnv(config.envs, platform, device=resolve_device(device), seed=seed),
                          Compose(*transforms))


def _worker_env(config: ActorCriticConfig, platform: PlatformConfig, actor, seed: int, device=None) -> TransformedEnv:
    """A collector process's env; its exploration noise is seeded too (the process's own generator)."""
    torch.set_num_threads(1)
    torch.manual_seed(seed)  # seeds the process's CUDA generators too, where a CUDA policy draws its noise
    return _training_env(config, platform, actor, seed, device)


def _collector(config: ActorCriticConfig, platform: PlatformConfig, actor, seed: int, total_frames: int,
               device=None):
    """The single- or multi-process collector; ``device`` holds its env, its policy and its batches."""
    device = resolve_device(device)
    if config.num_workers == 1:
        return Collector(_training_env(config, platform, actor, seed, device), actor,
                         frames_per_batch=config.frames_per_batch, total_frames=total_frames,
                         policy_device=device, env_device=device, storing_device=device)
    per_worker = replace(config, envs=config.envs // config.num_workers, num_workers=1)
    makers = [partial(_worker_env, per_worker, platform, actor, seed + 104_729 * (w + 1), device)
              for w in range(config.num_workers)]
    # cat_results=0: each worker's [envs / num_workers, T] batch joins along the batch, not time.
    return MultiSyncCollector(makers, actor, frames_per_batch=config.frames_per_batch, total_frames=total_frames,
                              cat_results=0, policy_device=device, env_device=device, storing_device=device)


@isolated_rng
def train_actor_critic(actor, critic, run_dir, config: ActorCriticConfig | None = None,
                       platform: PlatformConfig | None = None, eval_policy=None, model: torch.nn.Module | None = None,
                       logger: str | None = "csv", progress: bool = True, resume: bool = True,
                       name: str = "a2c", state_config: dict | None = None, device=None) -> dict:
    """Trains ``actor`` and ``critic`` in place; returns the last evaluation summary.

    Args:
        actor: a TorchRL ``ProbabilisticActor`` (recurrent modules allowed).
        critic: a ``ValueOperator`` writing ``state_value``.
        eval_policy: deterministic policy evaluated every ``eval_every`` batches (default ``actor``).
        model: the module whose state is checkpointed (default: actor and critic together).
        state_config: extra config recorded in (and checked against) the resumable state.
        device: where the env, the net and the replay storage live (``cpu``, ``auto``, ``cuda[:N]``);
            CPU results are unchanged. ``actor``, ``critic`` and ``model`` are moved there in place.

    Examples:
        >>> import tempfile
        >>> from torchrl_a2.modules import DOBNet, DOBNetConfig
        >>> net = DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,), critic_cells=(8,)))
        >>> cfg = ActorCriticConfig(total_frames=40, envs=2, rollout_steps=20, eval_episodes=2)
        >>> out = train_actor_critic(net.actor, net.critic, tempfile.mkdtemp(), cfg, eval_policy=net.policy,
        ...                          model=net, logger=None, progress=False)
        >>> out["frames"]
        40
    """
    device = resolve_device(device)
    config = config if config is not None else ActorCriticConfig()
    platform = platform if platform is not None else PlatformConfig()
    if platform.max_steps % config.rollout_steps:
        raise ValueError(f"rollout_steps ({config.rollout_steps}) must divide the episode length ({platform.max_steps})")
    eval_policy = eval_policy if eval_policy is not None else actor
    model = model if model is not None else torch.nn.ModuleList([actor, critic])
    for module in (model, actor, critic):  # in place, before the optimizer and the collector see them
        module.to(device)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    state = ResumableState(run_dir / f"{name}_state.pt", f"{name}_state",
                           {name: asdict(config), "platform": platform.to_dict(), **(state_config or {})}, device)
    actor_params = [p for p in actor.parameters() if p.requires_grad]
    actor_ids = {id(p) for p in actor_params}
    critic_params = [p for p in critic.parameters() if p.requires_grad and id(p) not in actor_ids]
    optimizer = torch.optim.Adam([{"params": actor_params, "lr": config.lr},
                                  {"params": critic_params, "lr": config.critic_lr}])
    torch.manual_seed(config.seed)
    start, frames, history, elapsed = 0, 0, [], 0.0
    if resume and state.exists():
        payload = state.load(model, optimizer)
        start, frames, history, elapsed = payload["iteration"], payload["frames"], payload["history"], payload["elapsed"]
    if config.algorithm == "a2c":
        loss_module = A2CLoss(actor, critic, entropy_coeff=config.entropy_coeff, critic_coeff=config.critic_coeff,
                              loss_critic_type="smooth_l1")
    else:
        loss_module = ClipPPOLoss(actor, critic, clip_epsilon=config.ppo_clip, entropy_coeff=config.entropy_coeff,
                                  critic_coeff=config.critic_coeff, loss_critic_type="smooth_l1")
    advantage = GAE(gamma=config.gamma, lmbda=config.lmbda, value_network=critic, deactivate_vmap=True)
    remaining = config.total_frames - frames
    if remaining <= 0:
        return history[-1] if history else {}
    # A fresh env seed per resumed segment keeps a resumed run deterministic.
    collector = _collector(config, platform, actor, config.seed * 7919 + start,
                           -(-remaining // config.frames_per_batch) * config.frames_per_batch, device)
    log = make_logger(logger, run_dir / "logs", name)
    summary = history[-1] if history else {}
    t0 = time.perf_counter() - elapsed
    total_batches = -(-config.total_frames // config.frames_per_batch)
    bar = tqdm(total=total_batches, initial=start, desc=name, disable=not progress)
    it = start
    try:
        for batch in collector:
            with set_recurrent_mode(True):
                with torch.no_grad():
                    advantage(batch)
                epochs = 1 if config.algorithm == "a2c" else config.ppo_epochs
                for _ in range(epochs):
                    losses = loss_module(batch)
                    total = sum(v for k, v in losses.items() if k.startswith("loss_"))
                    optimizer.zero_grad()
                    total.backward()
                    torch.nn.utils.clip_grad_norm_(actor_params, config.grad_clip)
                    torch.nn.utils.clip_grad_norm_(critic_params, config.grad_clip)
                    optimizer.step()
            collector.update_policy_weights_()
            it += 1
            frames += batch.numel()
            record = {"iteration": it, "frames": frames, "wall_s": time.perf_counter() - t0,
                      "train_reward": batch["next", "reward"].mean().item() / config.reward_scale,
                      **{k: v.item() for k, v in losses.items() if k.startswith("loss_")}}
            if it % config.eval_every == 0 or frames >= config.total_frames:
                record.update(evaluation_metrics(eval_policy, platform, config.eval_episodes, config.eval_seed,
                                                 device))
                history.append(record)
                summary = record
            log_record(log, name, record, frames)
            bar.update(1)
            bar.set_postfix(R=f"{summary.get('eval_R', float('nan')):.3f}")
            if it % config.checkpoint_every == 0 or frames >= config.total_frames:
                state.save(it, model, optimizer, frames=frames, history=history, elapsed=record["wall_s"])
            if frames >= config.total_frames:
                break
    finally:
        threads = torch.get_num_threads()
        collector.shutdown()
        torch.set_num_threads(threads)  # closing a multi-process env can reset the thread count
        bar.close()
    return summary
