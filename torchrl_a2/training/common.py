"""Pieces every training recipe shares: loggers, progress, evaluation hooks, resumable state."""
from __future__ import annotations

import functools
import importlib.util
import inspect
import math
from pathlib import Path

import torch
from torchrl.record.loggers import CSVLogger, Logger

from torchrl_a2.core.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from torchrl_a2.core.devices import resolve_device
from torchrl_a2.evaluation import evaluate

__all__ = ["isolated_rng", "make_logger", "check_logger", "log_record", "evaluation_metrics", "cosine_lr",
           "require_positive", "ResumableState", "shutdown_collector"]


def isolated_rng(recipe):
    """Runs ``recipe`` inside ``torch.random.fork_rng``: the recipe seeds torch's global generator for
    its own reproducibility (module init, dropout, sampling), and the caller's generator is left
    exactly as it was, so a user's ``torch.manual_seed`` still governs their script.

    ``torch.manual_seed`` also reseeds CUDA's generators, which a recipe on CUDA draws from
    (exploration noise, replay indices): those are forked too when the recipe's ``device`` is CUDA
    or CUDA is already in use, and left alone (not even initialised) otherwise.
    """
    signature = inspect.signature(recipe)

    @functools.wraps(recipe)
    def wrapper(*args, **kwargs):
        device = signature.bind_partial(*args, **kwargs).arguments.get("device")
        uses_cuda = resolve_device(device).type == "cuda" or torch.cuda.is_initialized()
        with torch.random.fork_rng(devices=list(range(torch.cuda.device_count())) if uses_cuda else []):
            return recipe(*args, **kwargs)
    return wrapper


#: Logger kinds and the package each needs (``None``: nothing beyond torchrl).
LOGGER_EXTRAS = {"csv": None, "tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}


def shutdown_collector(collector) -> None:
    """``collector.shutdown()``, keeping this process's torch thread count (closing a collector, or
    the multi-process env it steps, can reset it)."""
    threads = torch.get_num_threads()
    collector.shutdown()
    torch.set_num_threads(threads)


def make_logger(kind, log_dir, name: str) -> Logger | None:
    """A TorchRL logger: a :class:`~torchrl.record.loggers.Logger` instance is used as given; a kind
    (``csv``, the default, ``tensorboard``, ``wandb``, ``mlflow``) is built by TorchRL's
    :func:`~torchrl.record.loggers.get_logger` under ``log_dir``; ``none`` or None logs nothing.

    Examples:
        >>> import tempfile
        >>> type(make_logger("csv", tempfile.mkdtemp(), "demo")).__name__
        'CSVLogger'
        >>> make_logger("none", ".", "demo") is None
        True
    """
    if isinstance(kind, Logger):
        return kind
    if kind in (None, "none", ""):
        return None
    check_logger(kind)
    if kind == "csv":
        return CSVLogger(exp_name=name, log_dir=str(log_dir))
    from torchrl.record.loggers import get_logger
    return get_logger(kind, logger_name=str(log_dir), experiment_name=name)


def check_logger(kind) -> None:
    """Refuses an unknown logger, or one whose optional package is not installed (naming it)."""
    if kind in (None, "none", "") or isinstance(kind, Logger):
        return
    if kind not in LOGGER_EXTRAS:
        raise ValueError(f"unknown logger {kind!r}; choose one of {', '.join(LOGGER_EXTRAS)}, none, "
                         "or pass a torchrl.record.loggers.Logger")
    package = LOGGER_EXTRAS[kind]
    if package is not None and importlib.util.find_spec(package) is None:
        extra = f"pip install 'torchrl-a2[{kind}]'" if kind == "tensorboard" else f"pip install {package}"
        raise ModuleNotFoundError(f"the {kind} logger needs the {package!r} package: {extra}")


def log_record(logger: Logger | None, prefix: str, record: dict, step: int) -> None:
    """Logs every scalar of a training record (but its counter) under ``prefix/``."""
    if logger is None:
        return
    for key, value in record.items():
        if key not in ("iteration", "round"):
            logger.log_scalar(f"{prefix}/{key}", value, step=step)


def evaluation_metrics(policy, platform, episodes: int, seed: int, device=None) -> dict:
    """The periodic evaluation every recipe records: mean R and reward on fixed-seed episodes (run on ``device``)."""
    res = evaluate(policy, platform, episodes=episodes, seed=seed, device=device).summary()
    return {"eval_R": res["regulation_error"]["mean"], "eval_reward": res["reward"]["mean"], "episodes": res["episodes"]}


def require_lr_range(config, prefix: str = "") -> None:
    """Raises ``ValueError`` naming ``lr`` and ``lr_min`` (after ``prefix``) unless ``0 < lr_min <= lr``,
    the cosine schedule's range."""
    if not 0 < config.lr_min <= config.lr:
        raise ValueError(f"{prefix}lr and {prefix}lr_min must satisfy 0 < lr_min <= lr, got {config.lr} and "
                         f"{config.lr_min}")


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
    Its tensors are saved on the CPU whatever ``device`` the recipe runs on, and load back into a
    model wherever it lives; on CUDA the device's generator state is kept too (``cuda_rng``), as
    the collector's exploration noise and the replay indices are drawn there.
    """

    def __init__(self, path, kind: str, config: dict, device=None):
        self.path, self.kind, self.config = Path(path), kind, config
        self.device = resolve_device(device)

    def exists(self) -> bool:
        return self.path.is_file()

    def save(self, iteration: int, model: torch.nn.Module, optimizer: torch.optim.Optimizer, **extra) -> None:
        cuda = {"cuda_rng": torch.cuda.get_rng_state(self.device)} if self.device.type == "cuda" else {}
        # save_checkpoint writes every tensor (and TensorDict) on the CPU.
        save_checkpoint(self.path, self.kind, self.config, {
            "iteration": iteration,
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "torch_rng": torch.get_rng_state(),
            **cuda,
            **extra,
        })

    def load(self, model: torch.nn.Module, optimizer: torch.optim.Optimizer) -> dict:
        payload = load_checkpoint(self.path, self.kind, self.config)
        try:
            model.load_state_dict(payload["model"])  # copies the CPU tensors onto the model's device
        except RuntimeError as err:
            raise CheckpointError(f"{self.path}: model does not match: {err}") from err
        optimizer.load_state_dict(payload["optimizer"])  # its state follows the parameters' device
        torch.set_rng_state(payload["torch_rng"])
        if self.device.type == "cuda" and "cuda_rng" in payload:  # a state saved on the CPU has none
            torch.cuda.set_rng_state(payload["cuda_rng"], self.device)
        return payload
