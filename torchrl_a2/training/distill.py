"""Teacher-student distillation (DAgger) of the DOB-net from the privileged receding-horizon teacher.

Each round rolls out fresh episodes in the TorchRL env with the student, executing the teacher's
action with probability ``beta_decay ** round``; every visited state gets the teacher's label. The
student (the DOB-net, which sees only ``observation`` and ``prev_action``) is then fitted to the
labels on full 200-step sequences drawn from a TorchRL replay buffer of recent rounds, with an
auxiliary head predicting the disturbance ahead (privileged data used in training only).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers import RandomSampler

from torchrl_a2.core.devices import resolve_device
from torchrl_a2.envs import DisturbedPlatformEnv, PlatformConfig
from torchrl_a2.evaluation import make_policy_env
from torchrl_a2.modules import DOBNet
from torchrl_a2.training.common import ResumableState, evaluation_metrics, isolated_rng, make_logger, require_positive
from torchrl_a2.training.loop import CosineSchedule, LoopSettings, Recipe, train
from torchrl_a2.controllers.teacher import RecedingHorizonTeacher

__all__ = ["DistillConfig", "DAggerPolicy", "distill"]


@dataclass(frozen=True)
class DistillConfig:
    """DAgger recipe (its measured settings: docs/reproduction.md)."""

    rounds: int = 150
    episodes_per_round: int = 512
    updates_per_round: int = 100
    batch_size: int = 128
    lr: float = 1e-3
    lr_min: float = 5e-5
    buffer_episodes: int = 2048
    teacher_horizon: int = 100
    teacher_iterations: int = 5
    beta_decay: float = 0.5
    aux_weight: float = 0.5
    grad_clip: float = 1.0
    eval_every: int = 10
    eval_episodes: int = 200
    eval_seed: int = 10_000
    checkpoint_every: int = 5
    seed: int = 0

    def __post_init__(self):
        require_positive(self, "rounds", "episodes_per_round", "updates_per_round", "batch_size", "buffer_episodes",
                         "eval_every", "checkpoint_every")
        if not 0.0 <= self.beta_decay <= 1.0:
            raise ValueError(f"beta_decay must be in [0, 1], got {self.beta_decay}")


class DAggerPolicy(TensorDictModuleBase):
    """Runs the student and labels each state with the teacher; executes the teacher with prob ``beta``."""

    def __init__(self, student, teacher: RecedingHorizonTeacher, env: DisturbedPlatformEnv, beta: float,
                 generator: torch.Generator):
        super().__init__()
        self.student, self.teacher, self.env, self.beta, self.generator = student, teacher, env, beta, generator
        self.in_keys = list(student.in_keys) + ["step_count"]
        self.out_keys = list(student.out_keys) + ["teacher_action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.student(tensordict)
        label = self.teacher(tensordict["observation"], tensordict["step_count"], self.env.disturbance_params)
        # Drawn on the CPU generator (the same mix on every device), then moved to the labels.
        use_teacher = (torch.rand(label.shape[0], 1, generator=self.generator) < self.beta).to(label.device)
        tensordict.set("teacher_action", label)
        tensordict.set("action", torch.where(use_teacher, label, tensordict["action"]))
        return tensordict


def _aux_targets(env: DisturbedPlatformEnv, horizons, steps: int) -> torch.Tensor:
    """Disturbance at ``t + h`` for every step t and horizon h: [E, T, len(h), 3] (on the env's device)."""
    params = env.disturbance_params
    device = params["period"].device
    t = torch.arange(steps, device=device).view(-1, 1) + torch.tensor(horizons, device=device).view(1, -1)  # [T, nh]
    E = params.shape[0]
    times = (t.flatten().float() * env.config.dt).view(1, -1).expand(E, -1)  # [E, T*nh]
    return env.config.disturbance.value(params, times).view(E, steps, len(horizons), 3)


class _DistillRecipe(Recipe):
    """DAgger's data (the student's rollouts, labelled by the teacher) and loss (action error plus the
    disturbance head's)."""

    name = "distill"

    def __init__(self, net: DOBNet, config: DistillConfig, platform: PlatformConfig, device: torch.device):
        self.net, self.config, self.platform, self.frames = net, config, platform, 0
        self.mix_generator = torch.Generator().manual_seed(config.seed + 1)
        self.base_env = DisturbedPlatformEnv(config.episodes_per_round, platform, device=device, seed=config.seed)
        self.env = make_policy_env(self.base_env, net.policy)
        self.buffer = ReplayBuffer(storage=LazyTensorStorage(config.buffer_episodes, device=device),
                                   sampler=RandomSampler(), batch_size=config.batch_size)
        self.teacher = RecedingHorizonTeacher(platform, config.teacher_horizon, config.teacher_iterations)
        self.device = device

    def collect(self, iteration: int) -> None:
        cfg, steps, horizons = self.config, self.platform.max_steps, self.net.config.aux_horizons
        policy = DAggerPolicy(self.net.policy, self.teacher, self.base_env, cfg.beta_decay ** iteration,
                              self.mix_generator)
        with torch.no_grad():
            td = self.env.rollout(steps, policy, break_when_any_done=False)
        self.frames += td.numel()
        self.buffer.extend(TensorDict(
            observation=td["observation"], prev_action=td["prev_action"], teacher_action=td["teacher_action"],
            aux_target=(_aux_targets(self.base_env, horizons, steps) if horizons
                        else torch.zeros(*td.shape, 0, 3, device=td["observation"].device)),
            batch_size=td.shape[:1]))

    def loss(self, data, iteration: int, update: int) -> torch.Tensor:
        batch, net = self.buffer.sample(), self.net
        features, _ = net.observe_sequence(batch["observation"], batch["prev_action"])
        loss = torch.nn.functional.mse_loss(net.act(features), batch["teacher_action"])
        if net.config.aux_horizons and self.config.aux_weight > 0:
            aux = torch.nn.functional.mse_loss(net.predict_disturbance(features) / 3.0, batch["aux_target"] / 3.0)
            loss = loss + self.config.aux_weight * aux
        return loss

    def evaluate(self) -> dict:
        return evaluation_metrics(self.net.policy, self.platform, self.config.eval_episodes, self.config.eval_seed,
                                  self.device)

    def state_dict(self) -> dict:
        return {"frames": self.frames, "mix_rng": self.mix_generator.get_state(),
                "env_rng": self.base_env._generator.get_state(), "buffer": self.buffer[:].clone()}

    def load_state_dict(self, payload: dict) -> None:
        self.frames = payload["frames"]
        self.mix_generator.set_state(payload["mix_rng"])
        self.base_env._generator.set_state(payload["env_rng"])
        self.buffer.extend(payload["buffer"].to(self.device))  # saved on the CPU


@isolated_rng
def distill(net: DOBNet, run_dir, config: DistillConfig | None = None, platform: PlatformConfig | None = None,
            logger: str | None = "csv", progress: bool = True, resume: bool = True, device=None) -> dict:
    """Trains ``net`` in place by DAgger; returns the last evaluation summary.

    Writes ``run_dir/distill_state.pt`` (resumable state, atomically every ``checkpoint_every``
    rounds) and logs to ``run_dir/logs`` through a TorchRL logger.

    Args:
        device: where the env, the net and the replay storage live (``cpu``, ``auto``, ``cuda[:N]``);
            CPU results are unchanged. ``net`` is moved there in place.

    Examples:
        >>> import tempfile
        >>> from torchrl_a2.modules import DOBNetConfig
        >>> net = DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,)))
        >>> cfg = DistillConfig(rounds=1, episodes_per_round=4, updates_per_round=1, batch_size=2,
        ...                     eval_episodes=2, teacher_horizon=10)
        >>> out = distill(net, tempfile.mkdtemp(), cfg, logger=None, progress=False)
        >>> sorted(out)[:2]
        ['episodes', 'eval_R']
    """
    device = resolve_device(device)
    config = config if config is not None else DistillConfig()
    platform = platform if platform is not None else PlatformConfig()
    net.to(device)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    state = ResumableState(run_dir / "distill_state.pt", "distill_state",
                           {"distill": asdict(config), "net": net.config.to_dict(), "platform": platform.to_dict()},
                           device)
    optimizer = torch.optim.Adam(net.parameters(), lr=config.lr)
    torch.manual_seed(config.seed)
    recipe = _DistillRecipe(net, config, platform, device)
    settings = LoopSettings(config.rounds, config.updates_per_round, config.grad_clip, config.eval_every,
                            config.checkpoint_every, counter="round", unit="round")
    total_updates = config.rounds * config.updates_per_round
    return train(recipe, net, optimizer, settings, schedule=CosineSchedule(config.lr, config.lr_min, total_updates),
                 state=state, resume=resume, logger=make_logger(logger, run_dir / "logs", "distill"),
                 progress=progress).summary
