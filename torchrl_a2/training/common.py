"""Pieces every training recipe shares: loggers, progress, evaluation hooks, resumable state."""
from __future__ import annotations

import functools
import importlib.util
import math
from pathlib import Path

import torch
from torchrl.record.loggers import CSVLogger, Logger

from torchrl_a2.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from torchrl_a2.evaluation import evaluate

__all__ = ["isolated_rng", "make_logger", "check_logger", "log_record", "evaluation_metrics", "cosine_lr", "require_positive", "ResumableState"]


def isolated_rng(recipe):
    """Runs ``recipe`` inside ``torch.random.fork_rng``: the recipe seeds torch's global generator for
    its own reproducibility (module init, dropout, sampling), and the caller's generator is left
    exactly as it was, so a user's ``torch.manual_seed`` still governs their script."""
    @functools.wraps(recipe)
    def wrapper(*args, **kwargs):
        with torch.random.fork_rng(devices=[]):
            return recipe(*args, **kwargs)
    return wrapper


def make_logger(kind: str | None, log_dir, name: str) -> Logger | None:
    """A TorchRL logger under ``log_dir``: ``csv`` (default), ``tensorboard`` or ``none``."""
    if kind in (None, "none", ""):
        return None
    if kind == "csv":
        return CSVLogger(exp_name=name, log_dir=str(log_dir))
    if kind == "tensorboard":
        check_logger(kind)
        from torchrl.record.loggers import TensorboardLogger
        return TensorboardLogger(exp_name=name, log_dir=str(log_dir))
    raise ValueError(f"unknown logger {kind!r}; choose csv, tensorboard or none")


def check_logger(kind: str | None) -> None:
    """Refuses an unknown logger, or one whose optional extra is not installed (naming the extra)."""
    if kind in (None, "none", "", "csv"):
        return
    if kind != "tensorboard":
        raise ValueError(f"unknown logger {kind!r}; choose csv, tensorboard or none")
    if importlib.util.find_spec("tensorboard") is None:
        raise ModuleNotFoundError("the tensorboard logger needs the 'tensorboard' extra: "
                                  "pip install 'torchrl-a2[tensorboard]'")


def log_record(logger: Logger | None, prefix: str, record: dict, step: int) -> None:
    """Logs every scalar of a training record (but its counter) under ``prefix/``."""
    if logger is None:
        return
    for key, value in record.items():
        if key not in ("iteration", "round"):
            logger.log_scalar(f"{prefix}/{key}", value, step=step)


def evaluation_metrics(policy, platform, episodes: int, seed: int) -> dict:
    """The periodic evaluation every recipe records: mean R and reward on fixed-seed episodes."""
    res = evaluate(policy, platform, episodes=episodes, seed=seed).summary()
    return {"eval_R": res["regulation_error"]["mean"], "eval_reward": res["reward"]["mean"], "episodes": res["episodes"]}


def require_positive(config, *names: str) -> None:
    """Raises ``ValueError`` naming the first of ``config``'s fields ``names`` that is below 1."""
    for name in names:
        if getattr(config, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(config, name)}")


def cosine_lr(step: int, total: int, lr: float, lr_min: float) -> float:
    """Cosine decay from ``lr`` to ``lr_min`` over ``total`` steps."""
    frac = min(max(step / max(total, 1), 0.0), 1.0)
    return lr_min + 0.5 * (lr - lr_min) * (1.0 + math.cos(math.pi * frac))


class ResumableState:
    """The training state of one recipe in one file, saved atomically and resumed if it matches.

    ``state.pt`` holds the model, the optimizer, the iteration reached, every RNG state and the
    recipe's config; a file written for another config is refused (never silently reused).
    """

    def __init__(self, path, kind: str, config: dict):
        self.path, self.kind, self.config = Path(path), kind, config

    def exists(self) -> bool:
        return self.path.is_file()

    def save(self, iteration: int, model: torch.nn.Module, optimizer: torch.optim.Optimizer, **extra) -> None:
        save_checkpoint(self.path, self.kind, self.config, {
            "iteration": iteration,
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "torch_rng": torch.get_rng_state(),
            **extra,
        })

    def load(self, model: torch.nn.Module, optimizer: torch.optim.Optimizer) -> dict:
        payload = load_checkpoint(self.path, self.kind, self.config)
        try:
            model.load_state_dict(payload["model"])
        except RuntimeError as err:
            raise CheckpointError(f"{self.path}: model does not match: {err}") from err
        optimizer.load_state_dict(payload["optimizer"])
        torch.set_rng_state(payload["torch_rng"])
        return payload
