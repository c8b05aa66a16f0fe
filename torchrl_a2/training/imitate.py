"""Finetuning a quantized DOB-net by imitating the continuous one on its own trajectories (DAgger).

The DOB-net's own recipe (:mod:`~torchrl_a2.training.distill`) applied to step three of A²:
each round rolls out fresh episodes in the TorchRL env with the quantized student; the
continuous net, run on the same observations and applied actions, labels every step with its
action and its GRU state. The student is fitted to both on full 200-step sequences from a TorchRL
replay buffer of recent rounds: the action target asks it to act as the continuous net would,
the state target asks its observer, which now sees only OQ's reconstructions (and, with HQ
inserted, its own quantized state), to keep tracking what the continuous observer tracks.

Quantization errors compound in closed loop, so these labels follow the student's own state
distribution. The gradient through the dynamics (``backprop``) does not replace this: with the
quantizers trained it diverged, and with them fixed it polished an imitated net a little at best
(with the Lloyd-refined AQ it made it worse).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers import RandomSampler

from torchrl_a2.core.devices import on_device, resolve_device
from torchrl_a2.envs import DisturbedPlatformEnv, PlatformConfig
from torchrl_a2.evaluation import make_policy_env
from torchrl_a2.modules import DOBNet
from torchrl_a2.training.common import ResumableState, evaluation_metrics, isolated_rng, make_logger, require_positive
from torchrl_a2.training.loop import CosineSchedule, LoopSettings, Recipe, train

__all__ = ["ImitationConfig", "imitate", "trainable_parameters"]


@dataclass(frozen=True)
class ImitationConfig:
    """Recipe of the imitation finetuning.

    Args:
        rounds: DAgger rounds (rollouts of the student, then updates).
        episodes_per_round: fresh student episodes per round.
        updates_per_round: gradient steps per round, each on ``batch_size`` full sequences.
        lr, lr_min: Adam learning rate, cosine-decayed over all updates.
        buffer_episodes: the replay buffer keeps this many of the latest episodes.
        hidden_weight: weight of the GRU-state target against the action target.
        train_quantizers: also update OQ and HQ (straight-through); by default only the net's
            observer and head move and every quantizer stays the autoencoder it was trained as.
            AQ never moves here: the action target is fitted by the head's output before AQ.
    """

    rounds: int = 20
    episodes_per_round: int = 512
    updates_per_round: int = 100
    batch_size: int = 128
    lr: float = 3e-4
    lr_min: float = 1e-6
    buffer_episodes: int = 2048
    hidden_weight: float = 1.0
    train_quantizers: bool = False
    grad_clip: float = 1.0
    eval_every: int = 5
    eval_episodes: int = 200
    eval_seed: int = 10_000
    checkpoint_every: int = 5
    seed: int = 0

    def __post_init__(self):
        require_positive(self, "rounds", "episodes_per_round", "updates_per_round", "batch_size", "buffer_episodes",
                         "eval_every", "checkpoint_every")
        if self.hidden_weight < 0:
            raise ValueError(f"hidden_weight must be >= 0, got {self.hidden_weight}")


def trainable_parameters(student, train_quantizers: bool) -> list[torch.nn.Parameter]:
    """The quantized net's parameters a finetuning updates: all, or all but its quantizers'."""
    quantizers = [q for q in (student.oq, student.aq, student.hq) if q is not None]
    frozen = set() if train_quantizers else {id(p) for q in quantizers for p in q.parameters()}
    return [p for p in student.parameters() if id(p) not in frozen]


class _ImitationRecipe(Recipe):
    """The quantized student's rollouts, labelled on replayed sequences by the continuous teacher:
    its action error plus, weighted, its GRU state's error."""

    def __init__(self, student, teacher: DOBNet, config: ImitationConfig, platform: PlatformConfig, name: str,
                 device: torch.device):
        self.student, self.teacher, self.config, self.platform = student, teacher, config, platform
        self.name, self.device, self.frames = name, device, 0
        self.base_env = DisturbedPlatformEnv(config.episodes_per_round, platform, device=device, seed=config.seed)
        self.env = make_policy_env(self.base_env, student.policy)
        self.buffer = ReplayBuffer(storage=LazyTensorStorage(config.buffer_episodes, device=device),
                                   sampler=RandomSampler(), batch_size=config.batch_size)

    def collect(self, iteration: int) -> None:
        with torch.no_grad():
            td = self.env.rollout(self.platform.max_steps, self.student.policy, break_when_any_done=False)
        self.frames += td.numel()
        self.buffer.extend(TensorDict(observation=td["observation"], prev_action=td["prev_action"],
                                      batch_size=td.shape[:1]))

    def loss(self, data, iteration: int, update: int) -> torch.Tensor:
        batch, student, teacher = self.buffer.sample(), self.student, self.teacher
        with torch.no_grad():  # the labels: what the continuous net does on these very inputs
            target_features, _ = teacher.observe_sequence(batch["observation"], batch["prev_action"])
            target_action = teacher.act(target_features)
        features = student.observe_sequence(batch["observation"], batch["prev_action"])
        loss = torch.nn.functional.mse_loss(student.act(features, quantize=False), target_action)
        if self.config.hidden_weight > 0:
            loss = loss + self.config.hidden_weight * torch.nn.functional.mse_loss(features, target_features)
        return loss

    def evaluate(self) -> dict:
        return evaluation_metrics(self.student.policy, self.platform, self.config.eval_episodes,
                                  self.config.eval_seed, self.device)

    def state_dict(self) -> dict:
        return {"frames": self.frames, "env_rng": self.base_env._generator.get_state(),
                "buffer": self.buffer[:].clone()}

    def load_state_dict(self, payload: dict) -> None:
        self.frames = payload["frames"]
        self.base_env._generator.set_state(payload["env_rng"])
        self.buffer.extend(payload["buffer"].to(self.device))  # saved on the CPU


@isolated_rng
def imitate(student, teacher: DOBNet, run_dir, config: ImitationConfig | None = None,
            platform: PlatformConfig | None = None, logger: str | None = "csv", progress: bool = True,
            resume: bool = True, name: str = "imitate", device=None) -> dict:
    """Finetunes the quantized ``student`` in place to imitate ``teacher``; returns the last evaluation.

    ``student`` is a :class:`~torchrl_a2.modules.quantized.QuantizedDOBNet` (any of OQ/AQ/HQ inserted)
    and ``teacher`` the continuous :class:`~torchrl_a2.modules.DOBNet` it was made from (left
    unchanged). Writes ``run_dir/<name>_state.pt`` (resumable, atomic) and logs under ``run_dir/logs``.

    Args:
        device: where the env, the net and the replay storage live (``cpu``, ``auto``, ``cuda[:N]``);
            CPU results are unchanged. ``student`` is moved there in place; ``teacher`` labels from a
            copy moved there when it lives elsewhere (the caller's teacher is not moved).

    Examples:
        >>> import copy, tempfile
        >>> from torchrl_a2.modules import DOBNetConfig, action_quantizer, observation_quantizer
        >>> from torchrl_a2.modules.quantized import QuantizedDOBNet
        >>> net = DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,)))
        >>> student = QuantizedDOBNet(copy.deepcopy(net), observation_quantizer(seed=0), action_quantizer(seed=0))
        >>> cfg = ImitationConfig(rounds=1, episodes_per_round=4, updates_per_round=1, batch_size=2, eval_episodes=2)
        >>> out = imitate(student, net, tempfile.mkdtemp(), cfg, logger=None, progress=False)
        >>> sorted(out)[:2]
        ['episodes', 'eval_R']
    """
    device = resolve_device(device)
    config = config if config is not None else ImitationConfig()
    platform = platform if platform is not None else PlatformConfig()
    student.to(device)
    teacher = on_device(teacher, device)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    state = ResumableState(run_dir / f"{name}_state.pt", f"{name}_state",
                           {name: asdict(config), "student": student.config.to_dict(), "platform": platform.to_dict()},
                           device)
    params = trainable_parameters(student, config.train_quantizers)
    optimizer = torch.optim.Adam(params, lr=config.lr)
    torch.manual_seed(config.seed)
    recipe = _ImitationRecipe(student, teacher, config, platform, name, device)
    settings = LoopSettings(config.rounds, config.updates_per_round, config.grad_clip, config.eval_every,
                            config.checkpoint_every, counter="round", unit="round")
    schedule = CosineSchedule(config.lr, config.lr_min, config.rounds * config.updates_per_round)
    return train(recipe, student, optimizer, settings, schedule=schedule, state=state,
                 resume=resume, logger=make_logger(logger, run_dir / "logs", name), progress=progress).summary
