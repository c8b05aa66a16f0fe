"""A preset's training stages run in order over one run directory (each stage resumable)."""
from __future__ import annotations

from pathlib import Path

import torch

from torchrl_a2.core.devices import resolve_device
from torchrl_a2.envs import PlatformConfig
from torchrl_a2.evaluation import evaluate
from torchrl_a2.modules import DOBNet, DOBNetConfig, save_dobnet
from torchrl_a2.training.a2c import ActorCriticConfig, train_actor_critic
from torchrl_a2.training.backprop import BackpropConfig, backprop_finetune
from torchrl_a2.training.distill import DistillConfig, distill

__all__ = ["build_dobnet", "platform_from_preset", "resolve_training_plan", "train_dobnet", "TRAINING_STAGES"]

TRAINING_STAGES = ("distill", "backprop", "a2c", "ppo")


def platform_from_preset(preset: dict) -> PlatformConfig:
    return PlatformConfig.from_dict(preset.get("platform", {}))


def build_dobnet(preset: dict) -> DOBNet:
    """A fresh DOB-net of the preset's sizes."""
    try:
        config = DOBNetConfig(**preset.get("net", {}))
    except TypeError as err:
        raise ValueError(f"preset 'net' section has an unknown field: {err}") from err
    return DOBNet(config, max_steps=platform_from_preset(preset).max_steps)


def resolve_training_plan(preset: dict) -> list[tuple[str, object]]:
    """``preset["train"]`` as ``(stage, config)`` pairs, every option checked (``ValueError`` naming it)."""
    train = preset.get("train", {})
    stages = train.get("stages", [])
    if not isinstance(stages, list):
        raise ValueError(f"train.stages must be a list of stage names, got {stages!r}")
    unknown = [s for s in stages if s not in TRAINING_STAGES]
    if unknown:
        raise ValueError(f"unknown training stage(s) {unknown}; choose from {list(TRAINING_STAGES)}")
    try:
        DOBNetConfig(**preset.get("net", {}))  # its own checks (sizes, bound) refuse bad values
    except TypeError as err:
        raise ValueError(f"preset 'net' section has an unknown field: {err}") from err
    plan = []
    for stage in stages:
        opts = dict(train.get(stage, {}))
        try:
            if stage == "distill":
                config = DistillConfig(**opts)
            elif stage == "backprop":
                config = BackpropConfig(**{k: tuple(v) if k == "window" else v for k, v in opts.items()})
            else:
                opts.setdefault("algorithm", stage)
                config = ActorCriticConfig(**opts)
        except (TypeError, ValueError) as err:
            raise ValueError(f"train.{stage}: {err}") from err
        plan.append((stage, config))
    return plan


def train_dobnet(preset: dict, run_dir, logger: str | None = "csv", progress: bool = True, resume: bool = True,
                 net: DOBNet | None = None, device=None) -> tuple[DOBNet, dict]:
    """Runs ``preset["train"]["stages"]`` in order and writes ``run_dir/dobnet.pt``.

    Stages: ``distill`` (DAgger from the teacher), ``backprop`` (through the dynamics),
    ``a2c`` / ``ppo`` (TorchRL actor-critic). Each keeps a resumable state file in ``run_dir``.
    A fresh net's initial weights are drawn from ``preset["seed"]`` (default 0), inside a forked
    generator: torch's global generator is left as it was.

    Args:
        device: where the env, the net and the replay storage live (``cpu``, ``auto``, ``cuda[:N]``);
            CPU results are unchanged. A fresh net is initialised on the CPU (the same weights on
            every device), then moved; a given ``net`` is moved in place. ``dobnet.pt`` holds CPU
            tensors (``save_checkpoint`` moves them).
    """
    device = resolve_device(device)
    run_dir = Path(run_dir)
    platform = platform_from_preset(preset)
    plan = resolve_training_plan(preset)
    if net is None:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(preset.get("seed", 0))
            net = build_dobnet(preset)
    net.to(device)
    results = {}
    for stage, config in plan:
        if stage == "distill":
            results[stage] = distill(net, run_dir, config, platform, logger, progress, resume, device=device)
        elif stage == "backprop":
            results[stage] = backprop_finetune(net, run_dir, config, platform, logger=logger,
                                               progress=progress, resume=resume, device=device)
        else:
            results[stage] = train_actor_critic(net.actor, net.critic, run_dir, config, platform,
                                                eval_policy=net.policy, model=net, logger=logger, progress=progress,
                                                resume=resume, name=stage,
                                                state_config={"net": net.config.to_dict()}, device=device)
    train = preset.get("train", {})
    ev = preset.get("evaluate", {})
    final = evaluate(net.policy, platform, episodes=ev.get("episodes", 1000), seed=ev.get("seed", 0),
                     device=device).summary()
    metrics = {"stages": results, "evaluation": final}
    save_dobnet(run_dir / "dobnet.pt", net, platform.to_dict(), recipe=train, metrics=metrics)
    return net, metrics
