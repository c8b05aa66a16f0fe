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

from torchrl_a2.errors import ArtifactError, MissingArtifact, RunDirectoryError, RunLocked, SchemaError

__all__ = ["ArtifactError", "atomic_write", "atomic_write_bytes", "atomic_write_text", "atomic_write_json",
           "read_json", "save_torch", "load_torch", "file_digest", "SCHEMA_VERSION", "check_schema",
           "DirectoryLock"]

#: The schema of the run directory's JSON records this release writes (``schema_version`` in the
#: stage records ``stages/*.json``, the machine's ``summary.json``, ``evaluation/metrics.json`` and
#: ``hybrid/summary.json``). Schema 1 is that of the
#: releases before the field existed (up to commit 5266490): a file without it is read as schema 1.
#: Schema 2 added ``schema_version``, and the summary's ``warnings``, ``sizes.recorded_steps`` and
#: ``sizes.tree_of_recording``; a reader of schema 2 reads schema 1 files as they are.
SCHEMA_VERSION = 2
LEGACY_SCHEMA = 1

_TENSORDICT, _NDARRAY = "__tensordict__", "__ndarray__"
_umask_lock = threading.Lock()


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


def check_schema(obj: dict, path, what: str) -> int:
    """The ``schema_version`` of the JSON object ``obj`` read from ``path`` (1 where absent).

    A newer schema than :data:`SCHEMA_VERSION` (a newer release's file) or one no release wrote is
    refused with a :class:`~torchrl_a2.errors.SchemaError` naming the file and what to do.

    Examples:
        >>> check_schema({"stage": "extract"}, "stages/extract.json", "stage record")
        1
        >>> try:
        ...     check_schema({"schema_version": 99}, "s.json", "stage record")
        ... except SchemaError as err:
        ...     print(err)
        s.json: a stage record of schema_version 99, newer than the schemas this release of torchrl-a2 reads (1 to 2): it was written by a newer release; upgrade torchrl-a2 to read it, or rerun into another --out
    """
    version = obj.get("schema_version", LEGACY_SCHEMA)
    known = f"the schemas this release of torchrl-a2 reads ({LEGACY_SCHEMA} to {SCHEMA_VERSION})"
    if not isinstance(version, int) or isinstance(version, bool) or version < LEGACY_SCHEMA:
        raise SchemaError(f"{path}: field 'schema_version' must be an int of {LEGACY_SCHEMA} or more, got "
                          f"{version!r}: no release of torchrl-a2 wrote this {what} ({known})")
    if version > SCHEMA_VERSION:
        raise SchemaError(f"{path}: a {what} of schema_version {version}, newer than {known}: it was written by "
                          f"a newer release; upgrade torchrl-a2 to read it, or rerun into another --out")
    return version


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


class DirectoryLock:
    """An exclusive, non-blocking ``fcntl.flock`` on the lock file ``directory/name`` (its folder
    made if missing): one process at a time works in ``directory``.

    :meth:`acquire` refuses at once (:class:`~torchrl_a2.errors.RunLocked`, naming the process that
    holds it, from what that process wrote into the lock file) when another process holds it. The
    kernel drops the lock when its holder ends, however it ends (SIGKILL included), so a killed run
    never leaves a stale lock; the file itself stays (removing it would let two processes lock two
    different files). Within one process the lock is shared: a second ``DirectoryLock`` of the same
    directory counts up and the lock is dropped with its last holder.

    Examples:
        >>> import tempfile
        >>> lock = DirectoryLock(tempfile.mkdtemp()).acquire()
        >>> lock.held
        True
        >>> lock.release().held
        False
    """

    _held: dict = {}  # realpath of a lock file -> [fd, holders]: this process's locks
    _guard = threading.Lock()

    def __init__(self, directory, name: str = ".lock"):
        self.directory, self.path = Path(directory), Path(directory) / name
        self.held = False

    def acquire(self) -> "DirectoryLock":
        """Takes the lock (``directory`` must exist); refuses at once if another process holds it."""
        if self.held:
            return self
        key = os.path.realpath(self.path)
        with self._guard:
            if key in self._held:
                self._held[key][1] += 1
            else:
                self._held[key] = [self._lock(), 1]
        self.held = True
        return self

    def _lock(self) -> int | None:
        """Opens (never through a symlink) and flocks the lock file; its fd, holder info written
        (``None``, no lock, where the platform has no ``fcntl``: Windows)."""
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX
            return None
        import socket
        import sys
        import time

        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o666 & ~_umask())
        except OSError as err:
            raise RunDirectoryError(f"{self.path}: the run directory's lock file cannot be opened "
                                    f"({err.strerror}; a symlink is refused): fix or remove it and rerun") from err
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 4096, 0).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise RunLocked(f"{self.directory} is in use by another run: {holder} holds its lock ({self.path}); "
                            f"two runs cannot write one run directory: wait for that run to end, or choose "
                            f"another --out") from None
        command = " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]) if sys.argv and sys.argv[0] else "python"
        info = (f"process {os.getpid()} on {socket.gethostname()} ({command[:300]}), since "
                f"{time.strftime('%Y-%m-%d %H:%M:%S')}\n").encode()
        os.ftruncate(fd, 0)
        os.pwrite(fd, info, 0)
        return fd

    @classmethod
    def drop_inherited(cls) -> None:
        """In a forked child: closes its copies of the parent's lock files, so that each lock ends
        with the parent alone (a closed copy leaves the parent's ``flock`` in place)."""
        cls._guard = threading.Lock()  # another of the parent's threads may have held it at the fork
        with cls._guard:
            for fd, _ in cls._held.values():
                if fd is not None:
                    os.close(fd)
            cls._held.clear()

    def release(self) -> "DirectoryLock":
        """Drops this holder's share of the lock (the lock itself with the process's last holder)."""
        if not self.held:
            return self
        key = os.path.realpath(self.path)
        with self._guard:
            entry = self._held.get(key)
            if entry is not None:
                entry[1] -= 1
                if entry[1] == 0:
                    del self._held[key]
                    if entry[0] is not None:
                        os.close(entry[0])  # closing the last fd of the lock file drops the flock
        self.held = False
        return self
