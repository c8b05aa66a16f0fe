"""Ternary codes: validation, compact keys, exact and nearest look-up.

Codes are rows of values in ``{-1, 0, 1}``. They are kept as ``int8`` numpy arrays and
packed four trits to a byte, so that rows can be sorted, uniqued and looked up as opaque
fixed-width keys without Python loops.
"""
from __future__ import annotations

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
    if arr.dtype == np.int8:
        bad = (arr < -1) | (arr > 1)
    else:
        bad = ~np.isin(arr, (-1, 0, 1))
    if bad.any():
        example = arr[bad].reshape(-1)[0]
        raise ValueError(
            f"`{name}` must hold ternary codes in {{-1, 0, 1}}, found {example!r} "
            f"({int(bad.sum())} bad entries)"
        )
    return arr.astype(np.int8, copy=False)


def pack_codes(codes: np.ndarray) -> np.ndarray:
    """Packs ``[N, D]`` ternary rows into ``[N, C]`` uint64 keys (2 bits a trit, 32 trits a word)."""
    codes = np.ascontiguousarray(codes, dtype=np.int8)
    n, d = codes.shape
    width = max(1, -(-d // 32)) * 8  # bytes, a whole number of uint64 words
    trits = np.zeros((n, width * 4), dtype=np.uint8)
    trits[:, :d] = (codes + 1).astype(np.uint8)
    trits = trits.reshape(n, width, 4)
    packed = trits[..., 0] | (trits[..., 1] << 2) | (trits[..., 2] << 4) | (trits[..., 3] << 6)
    return np.ascontiguousarray(packed).view(np.uint64).reshape(n, width // 8)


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
    if len(codes) == 0:
        return codes[:0], np.zeros(0, dtype=np.int64)
    first, inverse = unique_inverse(pack_codes(codes))
    if order == "first":
        rank = np.empty(len(first), dtype=np.int64)
        by_first = np.argsort(first, kind="stable")
        rank[by_first] = np.arange(len(first))
        return codes[first[by_first]], rank[inverse]
    return codes[first], inverse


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


def format_code(code: np.ndarray) -> str:
    """``[1, 0, -1]`` -> ``"[1, 0, -1]"`` for tables and labels."""
    return "[" + ", ".join(str(int(v)) for v in np.asarray(code).reshape(-1)) + "]"
