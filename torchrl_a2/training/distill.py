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
import time

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers import RandomSampler
from tqdm.auto import tqdm

from torchrl_a2.core.devices import resolve_device
from torchrl_a2.envs import DisturbedPlatformEnv, PlatformConfig
from torchrl_a2.evaluation import make_policy_env
from torchrl_a2.modules import DOBNet
from torchrl_a2.training.common import (ResumableState, cosine_lr, evaluation_metrics, isolated_rng, log_record,
                                        make_logger,
                                        require_positive)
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
    steps = platform.max_steps
    horizons = net.config.aux_horizons
    state = ResumableState(run_dir / "distill_state.pt", "distill_state",
                           {"distill": asdict(config), "net": net.config.to_dict(), "platform": platform.to_dict()},
                           device)
    optimizer = torch.optim.Adam(net.parameters(), lr=config.lr)
    torch.manual_seed(config.seed)
    mix_generator = torch.Generator().manual_seed(config.seed + 1)
    base_env = DisturbedPlatformEnv(config.episodes_per_round, platform, device=device, seed=config.seed)
    env = make_policy_env(base_env, net.policy)
    buffer = ReplayBuffer(storage=LazyTensorStorage(config.buffer_episodes, device=device), sampler=RandomSampler(),
                          batch_size=config.batch_size)
    start, frames, history, elapsed = 0, 0, [], 0.0
    if resume and state.exists():
        payload = state.load(net, optimizer)
        start, frames, history, elapsed = payload["iteration"], payload["frames"], payload["history"], payload["elapsed"]
        mix_generator.set_state(payload["mix_rng"])
        base_env._generator.set_state(payload["env_rng"])
        buffer.extend(payload["buffer"].to(device))  # saved on the CPU
    log = make_logger(logger, run_dir / "logs", "distill")
    teacher = RecedingHorizonTeacher(platform, config.teacher_horizon, config.teacher_iterations)
    summary = history[-1] if history else {}
    total_updates = config.rounds * config.updates_per_round
    bar = tqdm(range(start, config.rounds), desc="distill", disable=not progress, initial=start, total=config.rounds)
    t0 = time.perf_counter() - elapsed
    for rnd in bar:
        policy = DAggerPolicy(net.policy, teacher, base_env, config.beta_decay ** rnd, mix_generator)
        with torch.no_grad():
            td = env.rollout(steps, policy, break_when_any_done=False)
        frames += td.numel()
        buffer.extend(TensorDict(
            observation=td["observation"], prev_action=td["prev_action"], teacher_action=td["teacher_action"],
            aux_target=(_aux_targets(base_env, horizons, steps) if horizons
                        else torch.zeros(*td.shape, 0, 3, device=td["observation"].device)),
            batch_size=td.shape[:1]))
        losses = []
        for k in range(config.updates_per_round):
            for group in optimizer.param_groups:
                group["lr"] = cosine_lr(rnd * config.updates_per_round + k, total_updates, config.lr, config.lr_min)
            batch = buffer.sample()
            features, _ = net.observe_sequence(batch["observation"], batch["prev_action"])
            loss = torch.nn.functional.mse_loss(net.act(features), batch["teacher_action"])
            if horizons and config.aux_weight > 0:
                aux = torch.nn.functional.mse_loss(net.predict_disturbance(features) / 3.0, batch["aux_target"] / 3.0)
                loss = loss + config.aux_weight * aux
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), config.grad_clip)
            optimizer.step()
            losses.append(loss.item())
        wall = time.perf_counter() - t0
        record = {"round": rnd + 1, "frames": frames, "wall_s": wall, "loss": sum(losses) / len(losses)}
        if (rnd + 1) % config.eval_every == 0 or rnd + 1 == config.rounds:
            record.update(evaluation_metrics(net.policy, platform, config.eval_episodes, config.eval_seed, device))
            history.append(record)
            summary = record
        log_record(log, "distill", record, frames)
        bar.set_postfix(loss=f"{record['loss']:.4f}", R=f"{summary.get('eval_R', float('nan')):.3f}")
        if (rnd + 1) % config.checkpoint_every == 0 or rnd + 1 == config.rounds:
            state.save(rnd + 1, net, optimizer, frames=frames, history=history, elapsed=wall,
                       mix_rng=mix_generator.get_state(), env_rng=base_env._generator.get_state(),
                       buffer=buffer[:].clone())
    return summary
