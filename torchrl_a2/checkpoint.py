"""Checkpoints: state dicts with their config, written atomically, refused when they do not match."""
from __future__ import annotations

import json
from pathlib import Path

import torch
from tensordict import TensorDictBase

from torchrl_a2.artifacts import ArtifactError, atomic_write_json, atomic_write_text, load_torch, save_torch

__all__ = ["save_checkpoint", "load_checkpoint", "atomic_write_text", "atomic_write_json", "CheckpointError"]

FORMAT = "torchrl_a2"


class CheckpointError(ArtifactError):
    """A checkpoint is missing, corrupt, unsafe to load, or belongs to another kind or config."""


def save_checkpoint(path, kind: str, config: dict, state: dict, **extra) -> None:
    """Writes ``{format, kind, config, **state, **extra}`` to ``path`` atomically.

    Examples:
        >>> import tempfile, os
        >>> p = os.path.join(tempfile.mkdtemp(), "net.pt")
        >>> save_checkpoint(p, "demo", {"width": 2}, {"state_dict": {}})
        >>> load_checkpoint(p, "demo", {"width": 2})["config"]
        {'width': 2}
    """
    payload = {"format": FORMAT, "kind": kind, "config": config, **_on_cpu(state), **_on_cpu(extra)}
    save_torch(path, payload)


def _on_cpu(obj):
    """Tensors moved to the CPU, containers rebuilt only where one held a GPU tensor: a checkpoint
    written on a GPU loads anywhere, and one written on the CPU is saved exactly as before."""
    if isinstance(obj, (torch.Tensor, TensorDictBase)):  # a TensorDict: e.g. a replay buffer's contents
        return obj if obj.device is not None and obj.device.type == "cpu" else obj.cpu()
    if isinstance(obj, dict):
        moved = {k: _on_cpu(v) for k, v in obj.items()}
        if all(moved[k] is v for k, v in obj.items()):
            return obj
        out = type(obj)(moved)
        if hasattr(obj, "_metadata"):  # a state_dict's per-module versions
            out._metadata = obj._metadata
        return out
    if isinstance(obj, (list, tuple)):
        moved = [_on_cpu(v) for v in obj]
        return obj if all(m is v for m, v in zip(moved, obj)) else type(obj)(moved)
    return obj


def _diff(expected: dict, found: dict, prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(expected) | set(found)):
        a, b = expected.get(key, "<missing>"), found.get(key, "<missing>")
        if isinstance(a, dict) and isinstance(b, dict):
            out += _diff(a, b, f"{prefix}{key}.")
        elif _norm(a) != _norm(b):
            out.append(f"{prefix}{key}: expected {a!r}, checkpoint has {b!r}")
    return out


def _norm(v):
    return json.loads(json.dumps(v, default=str))


class MissingCheckpoint(CheckpointError, FileNotFoundError):
    """The checkpoint file does not exist."""


def load_checkpoint(path, kind: str | None = None, expect_config: dict | None = None) -> dict:
    """Loads a checkpoint (tensors and plain containers only); raises :class:`CheckpointError` naming
    the file and the mismatch."""
    path = Path(path)
    try:
        payload = load_torch(path)  # weights_only=True: a crafted pickle is refused, never run
    except FileNotFoundError as err:  # a path that does not exist: the caller's error (CLI exit 2)
        raise MissingCheckpoint(f"checkpoint {err}") from err
    except ArtifactError as err:
        raise CheckpointError(f"checkpoint {err}") from err
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a torchrl_a2 checkpoint")
    if kind is not None and payload.get("kind") != kind:
        raise CheckpointError(f"{path} holds a {payload.get('kind')!r} checkpoint, expected {kind!r}")
    if expect_config is not None:
        mismatch = _diff(expect_config, payload.get("config", {}))
        if mismatch:
            raise CheckpointError(f"{path} was written for another config: " + "; ".join(mismatch))
    return payload
