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

import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import Compose, InitTracker, RewardScaling, TransformedEnv
from torchrl.modules import set_recurrent_mode
from torchrl.modules.utils import get_primers_from_module
from torchrl.objectives import A2CLoss, ClipPPOLoss
from torchrl.objectives.value import GAE

from torchrl_a2.core.devices import resolve_device
from torchrl_a2.envs import DisturbedPlatformEnv, PlatformConfig
from torchrl_a2.training.common import (ResumableState, evaluation_metrics, isolated_rng, make_logger, require_positive,
                                        shutdown_collector)
from torchrl_a2.training.loop import LoopSettings, Recipe, train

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
    return TransformedEnv(DisturbedPlatformEnv(config.envs, platform, device=device, seed=seed),
                          Compose(*transforms))


def _worker_env(config: ActorCriticConfig, platform: PlatformConfig, actor, seed: int, device=None) -> TransformedEnv:
    """A collector process's env; its exploration noise is seeded too (the process's own generator)."""
    torch.set_num_threads(1)
    torch.manual_seed(seed)  # seeds the process's CUDA generators too, where a CUDA policy draws its noise
    return _training_env(config, platform, actor, seed, device)


def _collector(config: ActorCriticConfig, platform: PlatformConfig, actor, seed: int, total_frames: int,
               device=None):
    """The single- or multi-process collector; ``device`` holds its env, its policy and its batches."""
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


class _ActorCriticRecipe(Recipe):
    """A2C/PPO's data (a collector's batch, with GAE's advantages) and loss (TorchRL's ``A2CLoss`` or
    ``ClipPPOLoss``); the record keeps the last epoch's losses."""

    def __init__(self, actor, critic, config: ActorCriticConfig, platform: PlatformConfig, eval_policy, name: str,
                 device: torch.device):
        self.actor, self.critic, self.config, self.platform = actor, critic, config, platform
        self.eval_policy, self.name, self.device = eval_policy, name, device
        self.frames, self.collector, self.batches, self.losses = 0, None, None, None

    def _start(self, iteration: int) -> None:
        """The loss, GAE and the collector, built at the first iteration run: after a resumed state
        is loaded (its RNG), as before, and never when no frames are left."""
        cfg = self.config
        if cfg.algorithm == "a2c":
            self.loss_module = A2CLoss(self.actor, self.critic, entropy_coeff=cfg.entropy_coeff,
                                       critic_coeff=cfg.critic_coeff, loss_critic_type="smooth_l1")
        else:
            self.loss_module = ClipPPOLoss(self.actor, self.critic, clip_epsilon=cfg.ppo_clip,
                                           entropy_coeff=cfg.entropy_coeff, critic_coeff=cfg.critic_coeff,
                                           loss_critic_type="smooth_l1")
        self.advantage = GAE(gamma=cfg.gamma, lmbda=cfg.lmbda, value_network=self.critic, deactivate_vmap=True)
        remaining = cfg.total_frames - self.frames
        # A fresh env seed per resumed segment keeps a resumed run deterministic.
        self.collector = _collector(cfg, self.platform, self.actor, cfg.seed * 7919 + iteration,
                                    -(-remaining // cfg.frames_per_batch) * cfg.frames_per_batch, self.device)
        self.batches = iter(self.collector)

    def collect(self, iteration: int):
        if self.collector is None:
            self._start(iteration)
        batch = next(self.batches)
        with set_recurrent_mode(True), torch.no_grad():
            self.advantage(batch)
        self.frames += batch.numel()
        return batch

    def loss(self, batch, iteration: int, update: int) -> torch.Tensor:
        with set_recurrent_mode(True):
            self.losses = self.loss_module(batch)
        return sum(v for k, v in self.losses.items() if k.startswith("loss_"))

    def after_updates(self, batch, iteration: int) -> None:
        self.collector.update_policy_weights_()

    def record(self, batch, iteration, losses, metrics) -> dict:
        return {"frames": self.frames,
                "train_reward": batch["next", "reward"].mean().item() / self.config.reward_scale,
                **{k: v.item() for k, v in self.losses.items() if k.startswith("loss_")}}

    def evaluate(self) -> dict:
        return evaluation_metrics(self.eval_policy, self.platform, self.config.eval_episodes, self.config.eval_seed,
                                  self.device)

    def postfix(self, record: dict, summary: dict) -> dict:
        return {"R": f"{summary.get('eval_R', float('nan')):.3f}"}

    def state_dict(self) -> dict:
        return {"frames": self.frames}

    def load_state_dict(self, payload: dict) -> None:
        self.frames = payload["frames"]

    def close(self) -> None:
        if self.collector is not None:
            shutdown_collector(self.collector)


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
    recipe = _ActorCriticRecipe(actor, critic, config, platform, eval_policy, name, device)
    # Every batch holds frames_per_batch frames: the run ends at the batch reaching total_frames.
    settings = LoopSettings(-(-config.total_frames // config.frames_per_batch),
                            1 if config.algorithm == "a2c" else config.ppo_epochs, config.grad_clip,
                            config.eval_every, config.checkpoint_every)
    return train(recipe, model, optimizer, settings, clip_groups=[actor_params, critic_params], state=state,
                 resume=resume, logger=make_logger(logger, run_dir / "logs", name), progress=progress).summary
