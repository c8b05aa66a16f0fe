"""Files on disk: atomic writes that follow the umask, checksums, and torch files that cannot run code.

Every file the package writes (checkpoints, JSON, DOT/SVG, reports, recorded codes) goes through
:func:`atomic_write`: the bytes go to a temporary file in the same folder, are flushed to disk, and
the file is renamed over its destination, so a reader (or a rerun after a crash or a full disk)
sees the old file or the new one, never half of either. The new file gets the mode an ordinary
``open(path, "w")`` would give (``0o666`` less the umask), not ``mkstemp``'s ``0o600``.

Torch files are read with ``torch.load(weights_only=True)``: tensors and plain containers only, so
loading a crafted file never executes code from it. TensorDicts and numpy arrays, which that loader
refuses, are stored as tagged plain dicts of tensors and rebuilt on load.

This module imports nothing else of the package, so every layer (analysis included) may use it.

Examples:
    >>> import os, tempfile
    >>> path = os.path.join(tempfile.mkdtemp(), "demo.pt")
    >>> from tensordict import TensorDict
    >>> _ = save_torch(path, {"td": TensorDict(x=torch.zeros(2, 3), batch_size=[2])})
    >>> load_torch(path)["td"]["x"].shape
    torch.Size([2, 3])
"""
from __future__ import annotations

import hashlib
import json
import os
import pickle
import re
import tempfile
import threading
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

__all__ = ["ArtifactError", "atomic_write", "atomic_write_bytes", "atomic_write_text", "atomic_write_json",
           "read_json", "save_torch", "load_torch", "file_digest"]

_TENSORDICT, _NDARRAY = "__tensordict__", "__ndarray__"
_umask_lock = threading.Lock()


class ArtifactError(ValueError):
    """A file is missing, truncated, corrupt, or holds something that is not a plain torch artifact."""


class MissingArtifact(ArtifactError, FileNotFoundError):
    """A file that should be there is not (an ``ArtifactError`` and a ``FileNotFoundError``)."""


def _umask() -> int:
    with _umask_lock:  # os.umask can only be read by setting it
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def atomic_write(path, write: Callable[[Any], None]) -> Path:
    """Calls ``write(f)`` on a binary temporary file beside ``path``, then renames it over ``path``.

    If ``write`` (or the disk) fails midway, ``path`` keeps its previous content and the temporary
    file is removed. Returns ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)  # atomic on POSIX: readers see the old or the new file, never half
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def atomic_write_bytes(path, data: bytes) -> Path:
    return atomic_write(path, lambda f: f.write(data))


def atomic_write_text(path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode())


def atomic_write_json(path, obj: Any) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")


def read_json(path, what: str = "file"):
    """The JSON value in ``path``; ``FileNotFoundError`` / ``ValueError`` name ``what`` and the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{what} {path} is not valid JSON: {err}") from err


def file_digest(path) -> str:
    """SHA-256 of a file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _to_plain(obj):
    if isinstance(obj, TensorDictBase):
        return {_TENSORDICT: {"batch_size": list(obj.batch_size), "data": _to_plain(obj.to_dict())}}
    if isinstance(obj, np.ndarray):
        return {_NDARRAY: torch.from_numpy(np.ascontiguousarray(obj))}
    if isinstance(obj, dict):
        return {k: _to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_plain(v) for v in obj)
    return obj


def _from_plain(obj):
    if isinstance(obj, dict):
        if set(obj) == {_TENSORDICT}:
            spec = obj[_TENSORDICT]
            return TensorDict(_from_plain(spec["data"]), batch_size=spec["batch_size"])
        if set(obj) == {_NDARRAY}:
            return obj[_NDARRAY].numpy()
        return {k: _from_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_from_plain(v) for v in obj)
    return obj


def save_torch(path, obj: Any) -> Path:
    """Writes ``obj`` (tensors, TensorDicts, numpy arrays, plain containers) atomically with ``torch.save``."""
    plain = _to_plain(obj)
    return atomic_write(path, lambda f: torch.save(plain, f))


def load_torch(path, map_location="cpu") -> Any:
    """Reads a file written by :func:`save_torch` with ``weights_only=True``; never runs code from it.

    Raises :class:`ArtifactError` naming the file when it is missing, truncated or corrupt, or when
    it holds objects other than tensors and plain containers (e.g. a crafted pickle).
    """
    path = Path(path)
    if not path.is_file():
        raise MissingArtifact(f"file not found: {path}")
    try:
        obj = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        found = re.search(r"(?:unsupported|Unsupported global:) GLOBAL ([\w.]+)", str(err))
        what = f" (it would call {found.group(1)})" if found else ""
        raise ArtifactError(f"{path} holds objects other than tensors and plain containers{what}; refused "
                            f"without running them (torch.load weights_only=True)") from err
    except Exception as err:  # noqa: BLE001 - any other failure means a truncated or corrupt file
        raise ArtifactError(f"{path} is truncated, corrupt or not a torch file: {err}") from err
    return _from_plain(obj)
