"""Recorded codes on disk: the compact layout (:func:`compact_records`), a memory-mapped folder
written chunk by chunk (:class:`RecordsWriter`) and read back checked (:func:`load_records`).

Recording them runs a policy in an env, so :func:`~torchrl_a2.explain.recording.record_codes` lives
with the explanation machinery (``torchrl_a2.analysis.record_codes`` is a lazy alias of it).
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_a2.keys import CODE_KEYS, HIDDEN_CODE, INITIAL_CODE_KEYS, MASK, OBSERVATION_CODE

from ._data import EXTRA_KEYS

__all__ = ["compact_records", "RecordsWriter", "load_records"]


# --- records on disk: a memory-mapped TensorDict, streamed chunk by chunk ------------------------


def compact_records(data: TensorDictBase) -> TensorDict:
    """:func:`record_codes`' ``[E, T]`` TensorDict in the layout kept on disk: batch ``[E]``, codes as
    ``int8`` ``[E, T, D]``, ``mask`` ``[E, T]``, the per-episode initial codes as ``[E, D]`` (not
    repeated along time) and the extras as ``float32``. :meth:`MooreMachine.from_rollouts` reads both.

    Examples:
        >>> from torchrl_a2.analysis import synthetic_machine_data
        >>> data = synthetic_machine_data(n_states=4, n_actions=3, n_episodes=5, n_steps=7, seed=0).data
        >>> compact = compact_records(data)
        >>> compact.batch_size, compact["hidden_code"].dtype, compact["hidden_code"].shape[:2]
        (torch.Size([5]), torch.int8, torch.Size([5, 7]))
    """
    if data.batch_dims != 2:
        raise ValueError(f"records must have batch shape [episodes, steps], got {list(data.batch_size)}")
    E, T = data.batch_size
    out = TensorDict(batch_size=[E], device=torch.device("cpu"))
    for key in CODE_KEYS:
        if key in data.keys():
            out[key] = _int8_codes(data[key], key)
    out[MASK] = (data[MASK] if MASK in data.keys() else torch.ones(E, T, dtype=torch.bool)).cpu().reshape(E, T)
    for key in INITIAL_CODE_KEYS:
        if key in data.keys():
            out[key] = _int8_codes(data[key][:, 0], key)
    for key in EXTRA_KEYS:
        if key in data.keys():
            out[key] = data[key].detach().cpu().to(torch.float32)
    return out


def _int8_codes(value: torch.Tensor, key: str) -> torch.Tensor:
    value = value.detach().cpu()
    if not bool(((value == value.round()) & (value.abs() <= 1)).all()):
        raise ValueError(f"`{key}` must hold ternary codes in {{-1, 0, 1}} to be recorded")
    return value.to(torch.int8)


class RecordsWriter:
    """Streams chunks of :func:`compact_records` into a memory-mapped TensorDict at ``path``.

    The first chunk fixes the layout and the file sizes (``episodes`` rows); each chunk is written
    at the next rows and leaves memory. The records are written in a hidden sibling folder and
    moved to ``path`` by :meth:`close`, so ``path`` never holds half a record.

    Examples:
        >>> import tempfile, os
        >>> from torchrl_a2.analysis import synthetic_machine_data
        >>> data = compact_records(synthetic_machine_data(n_states=4, n_actions=3, n_episodes=6, n_steps=5, seed=0).data)
        >>> path = os.path.join(tempfile.mkdtemp(), "records")
        >>> writer = RecordsWriter(path, episodes=6)
        >>> writer.write(data[:4]); writer.write(data[4:])
        >>> records = writer.close()
        >>> bool((records["hidden_code"] == data["hidden_code"]).all()), sorted(os.listdir(path))[:2]
        (True, ['action.memmap', 'action_code.memmap'])
    """

    def __init__(self, path, episodes: int):
        from pathlib import Path
        import shutil

        self.path, self.episodes, self.rows, self._td = Path(path), int(episodes), 0, None
        self._tmp = self.path.parent / f".{self.path.name}.partial"
        shutil.rmtree(self._tmp, ignore_errors=True)  # left by a killed run

    def write(self, chunk: TensorDictBase) -> None:
        n = chunk.batch_size[0]
        if self.rows + n > self.episodes:
            raise ValueError(f"{self.rows + n} episodes written, more than the {self.episodes} announced")
        if self._td is None:
            self._tmp.parent.mkdir(parents=True, exist_ok=True)
            self._td = chunk[:1].expand(self.episodes).memmap_like(self._tmp, num_threads=0)
        self._td[self.rows:self.rows + n] = chunk
        self.rows += n

    def close(self) -> TensorDict:
        import os
        import shutil

        if self._td is None or self.rows != self.episodes:
            raise ValueError(f"{self.rows} of {self.episodes} episodes written")
        self._td = None  # the maps are shared with the files: nothing is left to flush
        for file in self._tmp.iterdir():
            # Read-only: the analysis reads views of these maps, and a map of a read-only file is
            # private, so no stray write can change records whose checksums a stage recorded.
            file.chmod(0o444)
        if self.path.exists():
            shutil.rmtree(self.path)
        os.replace(self._tmp, self.path)
        return load_records(self.path)


# What RecordsWriter writes (compact_records' layout): each key's dtype and the dimensions after [E].
_RECORD_DTYPES = {**{k: "torch.int8" for k in CODE_KEYS + INITIAL_CODE_KEYS}, MASK: "torch.bool",
                  **{k: "torch.float32" for k in EXTRA_KEYS}}
_TENSORDICT_TYPE = "<class 'tensordict._td.TensorDict'>"


def load_records(path) -> TensorDict:
    """The records at ``path`` (:class:`RecordsWriter`'s folder), memory-mapped read-only.

    Only ``meta.json`` and raw ``*.memmap`` files are read (no pickle). Before anything is mapped,
    ``meta.json`` is checked against what the writer writes (the keys of :func:`compact_records`,
    each with its dtype, shapes ``[E, T, D]`` / ``[E, T]`` / ``[E, D]`` of one ``E`` and ``T``) and every
    file's size against its shape: a missing, unknown, truncated or oversized file, or a meta.json
    that does not describe the files, is refused by name (:class:`~torchrl_a2.errors.RecordsError`).

    Examples:
        >>> import json, tempfile
        >>> from pathlib import Path
        >>> from torchrl_a2.analysis import synthetic_machine_data
        >>> data = compact_records(synthetic_machine_data(n_states=4, n_actions=3, n_episodes=6, n_steps=5, seed=0).data)
        >>> path = Path(tempfile.mkdtemp()) / "records"
        >>> writer = RecordsWriter(path, episodes=6); writer.write(data); _ = writer.close()
        >>> meta = json.loads((path / "meta.json").read_text())
        >>> meta["action"]["dtype"] = "torch.int32"
        >>> (path / "meta.json").chmod(0o644); _ = (path / "meta.json").write_text(json.dumps(meta))
        >>> load_records(path)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_a2.errors.RecordsError: .../meta.json: entry 'action' has dtype 'torch.int32', the records writer writes torch.float32
    """
    from pathlib import Path

    from torchrl_a2.errors import RecordsError

    path = Path(path)
    meta_path = path / "meta.json"
    entries = _read_records_meta(meta_path)
    names = sorted(p.name for p in path.iterdir())
    for name in names:
        if name != "meta.json" and (not name.endswith(".memmap") or name[:-7] not in entries):
            raise RecordsError(f"{path / name} is not part of the records (refused rather than read)")
    _check_record_shapes(meta_path, entries)
    for key, entry in entries.items():
        _check_record_file(path / f"{key}.memmap", entry)
    try:
        return TensorDict.load_memmap(path)
    except Exception as err:  # noqa: BLE001 - checked above; anything left means a file changed under us
        raise RecordsError(f"{path}: the records cannot be mapped: {err}") from err


def _read_records_meta(meta_path) -> dict:
    """``meta.json``'s tensor entries, each a plain tensor of a key and dtype the writer writes."""
    import json

    from torchrl_a2.errors import MissingArtifact, RecordsError

    if not meta_path.is_file():
        raise MissingArtifact(f"{meta_path.parent} holds no records (no meta.json)")
    try:
        meta = json.loads(meta_path.read_text())
    except (ValueError, RecursionError, OSError) as err:  # not JSON, not text, too deeply nested
        raise RecordsError(f"{meta_path} is not valid JSON: {err}") from err
    if not isinstance(meta, dict) or meta.get("_type") != _TENSORDICT_TYPE:
        raise RecordsError(f"{meta_path} does not describe a TensorDict of records "
                           f"(expected an object with _type {_TENSORDICT_TYPE!r})")
    entries = {k: v for k, v in meta.items() if isinstance(v, dict)}
    for key, entry in entries.items():
        if key not in _RECORD_DTYPES:
            raise RecordsError(f"{meta_path}: entry {key!r} is not a key the records writer writes "
                               f"({sorted(_RECORD_DTYPES)})")
        if (set(entry) - {"device", "shape", "dtype", "is_nested"} or entry.get("is_nested", False)
                or not str(entry.get("dtype", "")).startswith("torch.")
                or not isinstance(entry.get("shape"), list)
                or not all(type(d) is int and 0 <= d < 2 ** 62 for d in entry["shape"])):
            raise RecordsError(f"{meta_path}: entry {key!r} is not a plain tensor")
        if not isinstance(getattr(torch, entry["dtype"][len("torch."):], None), torch.dtype):
            raise RecordsError(f"{meta_path}: entry {key!r} has an unknown dtype {entry['dtype']!r}")
        if entry["dtype"] != _RECORD_DTYPES[key]:
            raise RecordsError(f"{meta_path}: entry {key!r} has dtype {entry['dtype']!r}, the records writer "
                               f"writes {_RECORD_DTYPES[key]}")
    missing = [k for k in (OBSERVATION_CODE, HIDDEN_CODE, MASK) if k not in entries]
    if missing:
        raise RecordsError(f"{meta_path} does not describe records: no entry {missing}")
    batch = meta.get("shape")
    if not isinstance(batch, list) or len(batch) != 1 or batch != entries[MASK]["shape"][:1]:
        raise RecordsError(f"{meta_path}: the batch shape {batch!r} is not [episodes] of the entries")
    return entries


def _check_record_shapes(meta_path, entries: dict) -> None:
    """One ``[E, T]`` for every entry: codes ``[E, T, D>0]``, mask ``[E, T]``, initial codes ``[E, D]``
    of their steps' width, extras ``[E, T, ...]``; at least one episode and one step."""
    from torchrl_a2.errors import RecordsError

    E, T = (entries[MASK]["shape"] + [0, 0])[:2] if len(entries[MASK]["shape"]) == 2 else (-1, -1)
    if E < 1 or T < 1:
        raise RecordsError(f"{meta_path}: entry 'mask' has shape {entries['mask']['shape']}, expected "
                           f"[episodes >= 1, steps >= 1]")
    for key, entry in entries.items():
        shape = entry["shape"]
        if key in CODE_KEYS:
            ok = len(shape) == 3 and shape[:2] == [E, T] and shape[2] > 0
            expected = f"[{E}, {T}, width > 0]"
        elif key in INITIAL_CODE_KEYS:
            steps = entries.get(key[len("initial_"):])
            width = steps["shape"][2] if steps is not None else None
            ok = width is not None and shape == [E, width]
            expected = f"[{E}, {width}] (the width of {key[len('initial_'):]!r})"
        else:
            ok, expected = len(shape) >= 2 and shape[:2] == [E, T], f"[{E}, {T}, ...]"
        if not ok:
            raise RecordsError(f"{meta_path}: entry {key!r} has shape {shape}, expected {expected}")


def _check_record_file(file, entry: dict) -> None:
    """The file of one entry is exactly as large as its shape and dtype say; a mask holds 0 and 1 only."""
    import numpy as np

    from torchrl_a2.errors import RecordsError

    dtype = getattr(torch, entry["dtype"][len("torch."):])
    expected = math.prod(entry["shape"]) * torch.empty((), dtype=dtype).element_size()
    if not file.is_file():
        if expected == 0:  # an empty tensor has no file
            return
        raise RecordsError(f"{file} is missing from the records")
    size = file.stat().st_size
    if size < expected:
        raise RecordsError(f"{file} is truncated: {size} bytes, expected {expected}")
    if size > expected:
        raise RecordsError(f"{file} holds {size} bytes, more than the {expected} of its meta.json shape "
                           f"{entry['shape']} ({entry['dtype']}): meta.json does not describe the file")
    if dtype == torch.bool and expected:
        values = np.fromfile(file, dtype=np.uint8)
        if values.max() > 1:
            raise RecordsError(f"{file}: a mask holds only 0 and 1, found byte {int(values.max())}")
