"""Ternary codes: validation, compact keys, exact and nearest look-up.

Codes are rows of values in ``{-1, 0, 1}``. They are kept as ``int8`` numpy arrays and
packed four trits to a byte, so that rows can be sorted, uniqued and looked up as opaque
fixed-width keys without Python loops.
"""
from __future__ import annotations

import errno
import os
from typing import Any

import numpy as np
import torch

# A private module: the package imports its names explicitly; users call the analysis subpackage.


def as_code_array(value: Any, name: str, ndim: int | None = None) -> np.ndarray:
    """Returns ``value`` as an ``int8`` numpy array of ternary codes.

    Raises ValueError naming ``name`` when a value is not in {-1, 0, 1}.
    """
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu()
        if value.is_floating_point():
            value = value.to(torch.float64)
        value = value.numpy()
    arr = np.asarray(value)
    if ndim is not None and arr.ndim != ndim:
        raise ValueError(f"`{name}` must have {ndim} dimensions, got shape {tuple(arr.shape)}")
    flat = arr.reshape(-1)
    # Checked in blocks: a memory-mapped record of millions of steps is never copied whole.
    bad_count, example = 0, None
    for start in range(0, len(flat), _BLOCK):
        block = flat[start:start + _BLOCK]
        bad = ((block < -1) | (block > 1)) if arr.dtype == np.int8 else ~np.isin(block, (-1, 0, 1))
        if bad.any():
            bad_count += int(bad.sum())
            example = block[bad][0].item() if example is None else example  # a plain number in the message
    if bad_count:
        raise ValueError(
            f"`{name}` must hold ternary codes in {{-1, 0, 1}}, found {example!r} "
            f"({bad_count} bad entries)"
        )
    return arr.astype(np.int8, copy=False)


_BLOCK = 1 << 24  # elements (int8: 16 MiB) per block of the blockwise passes over large code arrays


def pack_codes(codes: np.ndarray) -> np.ndarray:
    """Packs ``[N, D]`` ternary rows into ``[N, C]`` uint64 keys (2 bits a trit, 32 trits a word).

    Rows are packed in blocks, so the temporary memory stays a few MiB whatever ``N`` (a
    memory-mapped ``codes`` is read block by block, never copied whole).
    """
    n, d = codes.shape
    words = max(1, -(-d // 32))
    out = np.empty((n, words), dtype=np.uint64)
    rows = max(1, _BLOCK // (words * 32))
    for start in range(0, n, rows):
        block = np.asarray(codes[start:start + rows], dtype=np.int8)
        m = len(block)
        trits = np.zeros((m, words * 32), dtype=np.uint8)
        trits[:, :d] = (block + 1).astype(np.uint8)
        trits = trits.reshape(m, words * 8, 4)
        packed = trits[..., 0] | (trits[..., 1] << 2) | (trits[..., 2] << 4) | (trits[..., 3] << 6)
        out[start:start + m] = np.ascontiguousarray(packed).view(np.uint64).reshape(m, words)
    return out


# numpy 2.4's np.unique on large integer arrays is orders of magnitude slower than a sort
# (measured: 32 s against 0.3 s for 10M int64), so the analysis uses these sort-based helpers.
def unique_int(x: np.ndarray) -> np.ndarray:
    """Sorted unique values of a 1-D array."""
    a = np.sort(np.asarray(x).reshape(-1))
    if len(a) == 0:
        return a
    keep = np.empty(len(a), dtype=bool)
    keep[0] = True
    np.not_equal(a[1:], a[:-1], out=keep[1:])
    return a[keep]


def _sorted_runs(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Stable sort order of ``[N]`` or ``[N, C]`` keys and the run-head mask in that order."""
    if keys.ndim == 1 or keys.shape[1] == 1:
        flat = keys.reshape(-1)
        order = np.argsort(flat, kind="stable")
        s = flat[order]
        head = np.empty(len(s), dtype=bool)
        if len(s):
            head[0] = True
            np.not_equal(s[1:], s[:-1], out=head[1:])
        return order, head
    order = np.lexsort(keys.T[::-1])
    s = keys[order]
    head = np.empty(len(s), dtype=bool)
    if len(s):
        head[0] = True
        np.any(s[1:] != s[:-1], axis=1, out=head[1:])
    return order, head


def hash_keys(keys: np.ndarray) -> np.ndarray:
    """A 64-bit hash of each row of ``[N, C]`` uint64 keys, in blocks. Used to sort and look up wide
    codes as one integer each; every match found through it is checked against the full key, so
    results stay exact."""
    out = np.empty(len(keys), dtype=np.uint64)
    with np.errstate(over="ignore"):
        for start in range(0, len(keys), 1 << 20):
            block = keys[start:start + (1 << 20)]
            h = np.full(len(block), 0x9E3779B97F4A7C15, dtype=np.uint64)
            for c in range(block.shape[1]):
                h = (h ^ block[:, c]) * np.uint64(0xBF58476D1CE4E5B9)
                h ^= h >> np.uint64(31)
            out[start:start + len(block)] = h
    return out


def _same_rows(keys: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether rows ``a`` and ``b`` of ``keys`` are equal, in blocks."""
    out = np.empty(len(a), dtype=bool)
    for start in range(0, len(a), 1 << 20):
        sl = slice(start, start + (1 << 20))
        out[sl] = (keys[a[sl]] == keys[b[sl]]).reshape(len(a[sl]), -1).all(1)
    return out


def unique_key_rows(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(first_index, inverse)`` of ``[N, C]`` keys like :func:`unique_inverse`, uniques in an
    unspecified order. Wide keys sort one 64-bit hash a row instead of every word (a fraction of
    the time and memory with millions of rows); each row is checked against its group's first row,
    and a collision (about 1e-6 for 8M rows) falls back to sorting the full keys: exact either way."""
    if keys.ndim == 1 or keys.shape[1] == 1:
        return unique_inverse(keys)
    first, inverse = unique_inverse(hash_keys(keys))
    if not _same_rows(keys, np.arange(len(keys)), first[inverse]).all():
        first, inverse = unique_inverse(keys)
    return first, inverse


def unique_inverse(keys: np.ndarray, return_counts: bool = False):
    """``(first_index, inverse[, counts])`` of ``[N]`` or ``[N, C]`` keys, uniques in sorted order.

    ``first_index[u]`` is the first row holding unique key ``u``; ``keys[first_index]`` are
    the unique keys.
    """
    order, head = _sorted_runs(keys)
    run = np.cumsum(head) - 1
    inverse = np.empty(len(order), dtype=np.int64)
    inverse[order] = run
    first = order[head]
    if return_counts:
        counts = np.diff(np.append(np.flatnonzero(head), len(order)))
        return first, inverse, counts
    return first, inverse


def unique_rows(codes: np.ndarray, order: str = "first") -> tuple[np.ndarray, np.ndarray]:
    """Unique rows of ``codes`` and the inverse index.

    ``order="first"`` numbers the unique rows by first appearance (so that, for instance,
    the initial hidden state of the first episode is state 0); ``"sorted"`` keeps the order
    of the packed keys.
    """
    return unique_rows_of([codes], order)


def unique_rows_of(parts: list[np.ndarray], order: str = "first") -> tuple[np.ndarray, np.ndarray]:
    """:func:`unique_rows` of the rows of ``parts`` one after another, without concatenating them
    (only their packed keys are): the unique rows (in RAM) and the inverse index over all rows."""
    sizes = [len(p) for p in parts]
    width = parts[0].shape[1]
    if sum(sizes) == 0:
        return np.zeros((0, width), dtype=np.int8), np.zeros(0, dtype=np.int64)
    keys = pack_codes(parts[0]) if len(parts) == 1 else np.concatenate([pack_codes(p) for p in parts if len(p)])
    first, inverse = unique_key_rows(keys) if order == "first" else unique_inverse(keys)
    del keys
    if order == "first":
        rank = np.empty(len(first), dtype=np.int64)
        by_first = np.argsort(first, kind="stable")
        rank[by_first] = np.arange(len(first))
        first, inverse = first[by_first], rank[inverse]
    return _gather_rows(parts, sizes, first), inverse


#: Above this many bytes a table of unique codes lives in a temporary file mapped into memory
#: (millions of raw codes: the kernel pages it out rather than the process holding it).
FILE_BACKED_BYTES = 256 << 20


def _gather_rows(parts: list[np.ndarray], sizes: list[int], rows: np.ndarray) -> np.ndarray:
    """Rows ``rows`` (indices into the parts one after another) as one int8 array; file-backed
    above :data:`FILE_BACKED_BYTES`."""
    shape = (len(rows), parts[0].shape[1])
    if shape[0] * shape[1] > FILE_BACKED_BYTES:
        import tempfile
        with tempfile.TemporaryFile(prefix="torchrl_a2_codes_") as f:  # unlinked: gone with the map
            try:  # the space reserved now: a full disk is an OSError here, not a SIGBUS on first write
                os.posix_fallocate(f.fileno(), 0, shape[0] * shape[1])
            except (AttributeError, OSError) as err:
                if isinstance(err, OSError) and err.errno == errno.ENOSPC:
                    raise
            out = np.memmap(f, dtype=np.int8, mode="w+", shape=shape)
    else:
        out = np.empty(shape, dtype=np.int8)
    bounds = np.cumsum([0] + sizes)
    for part, lo, hi in zip(parts, bounds[:-1], bounds[1:]):
        pick = np.flatnonzero((rows >= lo) & (rows < hi))
        for start in range(0, len(pick), 1 << 20):  # blocks: fancy indexing a memory map pages in what it reads
            sel = pick[start:start + (1 << 20)]
            out[sel] = part[rows[sel] - lo]
    return out


class CodeIndex:
    """Exact and nearest look-up of ternary codes among a fixed set of known rows.

    Examples:
        >>> import numpy as np
        >>> index = CodeIndex(np.array([[0, 1], [1, -1]], dtype=np.int8))
        >>> index.lookup(np.array([[1, -1], [1, 1]])).tolist()
        [1, -1]
        >>> index.nearest(np.array([1, 1]))
        0
    """

    def __init__(self, codes: np.ndarray):
        self.codes = np.ascontiguousarray(codes, dtype=np.int8)
        self._keys = pack_codes(self.codes) if len(self.codes) else None
        self._dict: dict[bytes, int] | None = None
        self._float: torch.Tensor | None = None

    def __len__(self) -> int:
        return len(self.codes)

    @property
    def width(self) -> int:
        return self.codes.shape[1]

    def lookup(self, query: np.ndarray) -> np.ndarray:
        """Index of each query row among the known rows, ``-1`` where it is unknown."""
        query = np.asarray(query, dtype=np.int8)
        if query.ndim != 2 or query.shape[1] != self.width:
            raise ValueError(
                f"codes to look up must have shape [N, {self.width}], got {tuple(query.shape)}"
            )
        if len(query) == 0 or self._keys is None:
            return np.full(len(query), -1, dtype=np.int64)
        qkeys = pack_codes(query)
        if len(query) > 256 and self._keys.shape[1] > 1 and self._hash_index() is not None:
            return self._lookup_hashed(qkeys)
        if len(query) <= 256:
            # Small queries (a policy step) go through a dict: no sort of the known rows.
            if self._dict is None:
                self._dict = {k.tobytes(): i for i, k in enumerate(self._keys)}
            get = self._dict.get
            return np.fromiter((get(k.tobytes(), -1) for k in qkeys), dtype=np.int64, count=len(qkeys))
        first, inverse = unique_inverse(np.concatenate([self._keys, qkeys]))
        position = np.full(len(first), -1, dtype=np.int64)
        position[inverse[: len(self._keys)]] = np.arange(len(self._keys))
        return position[inverse[len(self._keys):]]

    def _hash_index(self):
        """Sorted 64-bit hashes of the known rows and their order; None when two known rows share a
        hash (then look-ups sort the full keys)."""
        if not hasattr(self, "_hashed"):
            h = hash_keys(self._keys)
            order = np.argsort(h, kind="stable")
            h = h[order]
            self._hashed = None if (len(h) > 1 and (h[1:] == h[:-1]).any()) else (h, order)
        return self._hashed

    def _lookup_hashed(self, qkeys: np.ndarray) -> np.ndarray:
        """Exact look-up through the hashes: a query matches the known row with its hash only if
        their full keys are equal."""
        h, order = self._hashed
        qh = hash_keys(qkeys)
        pos = np.minimum(np.searchsorted(h, qh), len(h) - 1)
        out = np.where(h[pos] == qh, order[pos], -1)
        hit = np.flatnonzero(out >= 0)
        for start in range(0, len(hit), 1 << 20):
            rows = hit[start:start + (1 << 20)]
            equal = (self._keys[out[rows]] == qkeys[rows]).all(1)
            out[rows[~equal]] = -1
        return out

    def nearest(self, code: np.ndarray, candidates: np.ndarray | None = None) -> int:
        """Index of the known row nearest to ``code`` in L1 distance (ties: lowest index).

        ``candidates`` restricts the search to a subset of row indices (an empty subset
        returns -1).
        """
        if self._float is None:
            self._float = torch.from_numpy(self.codes.astype(np.float32))
        rows = self._float if candidates is None else self._float[torch.as_tensor(candidates)]
        if rows.shape[0] == 0:
            return -1
        q = torch.as_tensor(np.asarray(code, dtype=np.float32)).reshape(1, -1)
        dist = (rows - q).abs().sum(-1)
        best = int(torch.argmin(dist))
        return best if candidates is None else int(candidates[best])


_TRIT_CHARS = {-1: "-", 0: "0", 1: "+"}
_CHAR_TRITS = {"-": -1, "0": 0, "+": 1}


def code_to_str(code: np.ndarray) -> str:
    """``[-1, 0, 1]`` -> ``"-0+"`` (the compact form used in JSON)."""
    return "".join(_TRIT_CHARS[int(v)] for v in np.asarray(code).reshape(-1))


def codes_to_strs(codes: np.ndarray) -> list[str]:
    """Rows of ternary codes as :func:`code_to_str` strings, in one pass over a byte buffer.

    Examples:
        >>> codes_to_strs(np.array([[-1, 0, 1], [1, 1, 0]]))
        ['-0+', '++0']
    """
    codes = np.asarray(codes)
    if codes.ndim != 2:
        raise ValueError(f"codes must be [rows, width], got shape {list(codes.shape)}")
    rows, width = codes.shape
    index = (codes.astype(np.int8) + 1).astype(np.uint8)
    text = np.frombuffer(b"-0+", dtype=np.uint8).take(index).tobytes().decode("ascii")
    return [text[i * width:(i + 1) * width] for i in range(rows)]


def str_to_code(text: str) -> np.ndarray:
    try:
        return np.array([_CHAR_TRITS[c] for c in text], dtype=np.int8)
    except KeyError as err:
        raise ValueError(f"not a ternary code string: {text!r}") from err


def strs_to_codes(texts: list[str], width: int) -> np.ndarray:
    if not texts:
        return np.zeros((0, width), dtype=np.int8)
    raw = np.frombuffer("".join(texts).encode("ascii"), dtype=np.uint8).reshape(len(texts), -1)
    out = np.zeros(raw.shape, dtype=np.int8)
    out[raw == ord("-")] = -1
    out[raw == ord("+")] = 1
    if not np.isin(raw, (ord("-"), ord("0"), ord("+"))).all():
        raise ValueError("code strings may only contain '-', '0' and '+'")
    return out
