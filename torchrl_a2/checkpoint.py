"""Checkpoints: state dicts with their config, written atomically, refused when they do not match."""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch

__all__ = ["save_checkpoint", "load_checkpoint", "atomic_write_text", "atomic_write_json", "CheckpointError"]

FORMAT = "torchrl_a2"


class CheckpointError(ValueError):
    """A checkpoint is missing, corrupt, or belongs to another kind or config."""


def _atomic(path: Path, write) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)  # atomic on POSIX: readers see the old or the new file, never half
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def atomic_write_text(path, text: str) -> None:
    def write(tmp):
        with open(tmp, "w") as f:
            f.write(text)
    _atomic(Path(path), write)


def atomic_write_json(path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")


def save_checkpoint(path, kind: str, config: dict, state: dict, **extra) -> None:
    """Writes ``{format, kind, config, **state, **extra}`` to ``path`` atomically.

    Examples:
        >>> import tempfile, os
        >>> p = os.path.join(tempfile.mkdtemp(), "net.pt")
        >>> save_checkpoint(p, "demo", {"width": 2}, {"state_dict": {}})
        >>> load_checkpoint(p, "demo", {"width": 2})["config"]
        {'width': 2}
    """
    payload = {"format": FORMAT, "kind": kind, "config": config, **state, **extra}
    _atomic(Path(path), lambda tmp: torch.save(payload, tmp))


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


def load_checkpoint(path, kind: str | None = None, expect_config: dict | None = None) -> dict:
    """Loads a checkpoint; raises :class:`CheckpointError` naming the file and the mismatch."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint file not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # noqa: BLE001 - any unpickling failure means a corrupt file
        raise CheckpointError(f"checkpoint {path} is corrupt or not a torch file: {err}") from err
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a torchrl_a2 checkpoint")
    if kind is not None and payload.get("kind") != kind:
        raise CheckpointError(f"{path} holds a {payload.get('kind')!r} checkpoint, expected {kind!r}")
    if expect_config is not None:
        mismatch = _diff(expect_config, payload.get("config", {}))
        if mismatch:
            raise CheckpointError(f"{path} was written for another config: " + "; ".join(mismatch))
    return payload
