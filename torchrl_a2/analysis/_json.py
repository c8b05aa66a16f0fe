"""JSON of the machines: reading and writing text, and the field checkers every machine's
``from_dict`` shares. Imports no machine, so each machine's module imports it (a leaf of the analysis).

Reading is validated: every field a loader uses is checked (present, of the right type, ints
within int64, indices in range, lengths consistent with the arrays actually given) before anything
is allocated from it. A malformed file raises :class:`~torchrl_a2.errors.MachineFileError`
naming the file, the field and what was expected.

Examples:
    >>> read_int({"n": 3}, "n", 1)
    3
    >>> read_int({"n": -1}, "n", 0)
    Traceback (most recent call last):
    ...
    torchrl_a2.errors.MachineFileError: field 'n': expected an integer in [0, 9223372036854775807], got -1
"""
from __future__ import annotations

import json
import math
import re
import warnings
from pathlib import Path

import numpy as np

from torchrl_a2.core.artifacts import atomic_write_text
from torchrl_a2.errors import MachineFileError, MissingArtifact

__all__ = ["dump_json", "load_json", "check_type", "read_machine", "MachineFileError", "INT64_MAX", "MAX_DENSE_CELLS"]

INT64_MAX = 2 ** 63 - 1
# A reduced machine's transitions are a dense [groups, observation groups] table (two int64 arrays):
# a file asking for more cells than this is refused rather than allocated (2**27 cells: 2 GiB).
MAX_DENSE_CELLS = 2 ** 27


def dump_json(d: dict, path=None) -> str:
    """Compact JSON text of ``d``; also written (atomically) to ``path`` when given.

    ``d`` may hold integer NumPy arrays as values (in it or in its nested dicts): they are written
    as the nested lists their ``tolist()`` gives, character for character, without building those
    lists (a reduced machine's transition table is millions of numbers).

    Examples:
        >>> dump_json({"a": np.array([[1, -2]]), "b": {"c": np.arange(3)}, "d": [0.5, None]})
        '{"a":[[1,-2]],"b":{"c":[0,1,2]},"d":[0.5,null]}'
    """
    text = _encode(d)
    if path is not None:
        atomic_write_text(path, text)
    return text


def _encode(value) -> str:
    """``json.dumps(value, separators=(",", ":"))`` of ``value`` with its integer arrays as lists."""
    if isinstance(value, np.ndarray):
        return _int_array_text(value)
    if isinstance(value, dict) and all(isinstance(k, str) for k in value):
        if not any(isinstance(v, (np.ndarray, dict)) for v in value.values()):
            return json.dumps(value, separators=(",", ":"))
        # json.dumps writes a dict as "{" key ":" value ("," ...) "}", its keys as JSON strings
        return "{" + ",".join(json.dumps(k) + ":" + _encode(v) for k, v in value.items()) + "}"
    return json.dumps(value, separators=(",", ":"))


def _int_array_text(arr: np.ndarray) -> str:
    """The compact JSON of ``arr.tolist()`` for an integer array (orjson, tensordict's dependency,
    writes the same digits and separators from the array itself; plain ``json`` without it)."""
    if arr.dtype.kind not in "iu":
        raise TypeError(f"dump_json writes integer arrays only, got dtype {arr.dtype}")
    try:
        import orjson
    except ImportError:  # pragma: no cover - orjson comes with tensordict
        return json.dumps(arr.tolist(), separators=(",", ":"))
    return orjson.dumps(np.ascontiguousarray(arr), option=orjson.OPT_SERIALIZE_NUMPY).decode()


def _source(text_or_path) -> str:
    """How an error names the machine's source: its path, or ``machine JSON`` for text."""
    return "machine JSON" if _is_text(text_or_path) else f"machine file {text_or_path}"


def _is_text(text_or_path) -> bool:
    return isinstance(text_or_path, str) and text_or_path.lstrip().startswith(("{", "["))


def load_json(text_or_path, tables: tuple[str, ...] = ()) -> dict:
    """A dict from JSON text or from the path of a file holding it (:class:`MachineFileError` when
    the file is not JSON; :class:`~torchrl_a2.errors.MissingArtifact` when it does not exist).

    ``tables``: top-level keys whose values, where they are rows of integers written as
    :func:`dump_json` writes them, are returned as int64 arrays ``[rows, width]`` instead of lists
    (:func:`as_ints` takes either); any other spelling is read as JSON lists, as without it.
    """
    if isinstance(text_or_path, (str, Path)) and not _is_text(text_or_path):
        path = Path(text_or_path)
        if not path.is_file():
            raise MissingArtifact(f"machine file not found: {path}")
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as err:
            raise MachineFileError(f"machine file {path} cannot be read as text: {err}") from err
    elif isinstance(text_or_path, str):
        text = text_or_path
    else:
        raise MachineFileError(f"expected machine JSON text or a path, got {type(text_or_path).__name__}")
    try:
        fast = _loads_with_tables(text, tables) if tables else None
        return fast if fast is not None else json.loads(text)
    except (ValueError, RecursionError) as err:  # JSONDecodeError is a ValueError; deep nesting recurses
        raise MachineFileError(f"{_source(text_or_path)} is not valid JSON: {err}") from err


_WHITESPACE = re.compile(r"[ \t\n\r]*")  # JSON's, as the json module skips it
_DECODER = json.JSONDecoder()


def _loads_with_tables(text: str, tables: tuple[str, ...]) -> dict | None:
    """``json.loads(text)`` of a top-level object, the values of ``tables`` read by
    :func:`_int_rows` where it can; None (read it with ``json.loads``, which also words any error
    as it would) for anything else."""
    try:
        return _scan_object(text, tables)
    except (ValueError, RecursionError):
        return None


def _scan_object(text: str, tables: tuple[str, ...]) -> dict | None:
    """:func:`_loads_with_tables`'s scan of the top-level object, key by key (``json``'s own decoder
    reads every key and every value that is not a table)."""
    skip = lambda i: _WHITESPACE.match(text, i).end()  # noqa: E731
    i, out = skip(0), {}
    if not text.startswith("{", i):
        return None
    i = skip(i + 1)
    if text.startswith("}", i):
        return out if skip(i + 1) == len(text) else None
    while True:
        if not text.startswith('"', i):
            return None
        key, i = _DECODER.raw_decode(text, i)
        i = skip(i)
        if not text.startswith(":", i):
            return None
        i = skip(i + 1)
        table = _int_rows(text, i) if key in tables else None
        out[key], i = table if table is not None else _DECODER.raw_decode(text, i)
        i = skip(i)
        if text.startswith("}", i):  # later keys win, as in json.loads
            return out if skip(i + 1) == len(text) else None
        if not text.startswith(",", i):
            return None
        i = skip(i + 1)


def _int_rows(text: str, start: int) -> tuple[np.ndarray, int] | None:
    """``(rows, end)``: the int64 array of the non-empty list of integer rows at ``text[start:]``
    and where it ends, when it is spelled exactly as :func:`dump_json` writes it (checked by
    writing the parsed array back: the same characters, so ``json.loads`` would read the same
    integers); else None."""
    if not text.startswith("[[", start):
        return None
    end = text.find("]]", start) + 2
    first = text.find("]", start)
    try:
        import orjson

        seg = text[start:end].encode("ascii")
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # NumPy warns (or raises) on text it cannot read to its end
            flat = np.fromstring(seg.translate(_BRACKETS_COMMAS), dtype=np.int64, sep=" ")
        width = text.count(",", start, first) + 1
        if end < 2 or flat.size % width:
            return None
        rows = flat.reshape(-1, width)
        if orjson.dumps(rows, option=orjson.OPT_SERIALIZE_NUMPY) != seg:
            return None
    except (ImportError, ValueError, UnicodeEncodeError, DeprecationWarning):
        return None
    return rows, end


_BRACKETS_COMMAS = bytes.maketrans(b"[],", b"   ")


def check_type(d: dict, name: str) -> None:
    """Refuses JSON of another machine type, naming both, and a ``version`` other than 1."""
    if not isinstance(d, dict) or d.get("type") != name:
        found = d.get("type") if isinstance(d, dict) else type(d).__name__
        raise MachineFileError(f"expected JSON of a {name}, found type {found!r}")
    if d.get("version", 1) != 1:
        raise MachineFileError(f"field 'version': expected 1, got {d['version']!r}")


def read_machine(cls, text_or_path):
    """``cls.from_dict`` of the JSON at ``text_or_path``, its errors prefixed by the file's name
    (the class's ``JSON_TABLES`` read as arrays: :func:`load_json`)."""
    d = load_json(text_or_path, getattr(cls, "JSON_TABLES", ()))
    try:
        return cls.from_dict(d)
    except MachineFileError as err:
        raise MachineFileError(f"{_source(text_or_path)}: {err}") from err


# ---------------------------------------------------------------------- field checkers
def _fail(key: str, expected: str, value=None, *, show: bool = True):
    shown = repr(value) if show else type(value).__name__
    if len(shown) > 80:
        shown = shown[:77] + "..."
    raise MachineFileError(f"field {key!r}: expected {expected}, got {shown}")


def read_field(d: dict, key: str, expected: str):
    """``d[key]``, or a :class:`MachineFileError` naming the missing field and what it should hold."""
    if not isinstance(d, dict):
        raise MachineFileError(f"expected an object holding {key!r}, got {type(d).__name__}")
    if key not in d:
        raise MachineFileError(f"missing field {key!r} (expected {expected})")
    return d[key]


def is_int(value) -> bool:
    """A JSON integer (not a bool) within int64."""
    return isinstance(value, int) and not isinstance(value, bool) and -INT64_MAX - 1 <= value <= INT64_MAX


def read_bool(d: dict, key: str) -> bool:
    value = read_field(d, key, "true or false")
    if not isinstance(value, bool):
        _fail(key, "true or false", value)
    return value


def read_int(d: dict, key: str, lo: int = 0, hi: int = INT64_MAX) -> int:
    """An integer field in ``[lo, hi]``."""
    value = read_field(d, key, f"an integer in [{lo}, {hi}]")
    if not is_int(value) or not lo <= value <= hi:
        _fail(key, f"an integer in [{lo}, {hi}]", value)
    return value


def as_ints(value, key: str, *, ndim: int = 1, width: int | None = None, lo: int | None = None,
            hi: int | None = None) -> np.ndarray:
    """``value`` (nested JSON lists) as an int64 array of ``ndim`` dimensions (rows of ``width``),
    every entry an integer within int64 and in ``[lo, hi)``; refused with the field's name otherwise."""
    what = "a list of integers" if ndim == 1 else f"a list of rows of {width} integers"
    if isinstance(value, np.ndarray) and value.dtype == np.int64:  # load_json's tables: read as int64 already
        arr = value
    elif not isinstance(value, list):
        _fail(key, what, value, show=False)
    elif not value:
        return np.zeros((0,) if ndim == 1 else (0, width), dtype=np.int64)
    else:
        try:
            arr = np.asarray(value)
        except (ValueError, TypeError, OverflowError, RecursionError):
            arr = None
    if arr is None or arr.dtype.kind not in "iu" or arr.ndim != ndim or (width is not None and arr.shape[1] != width):
        bad = next((v for v in value if not is_int(v)), None) if ndim == 1 else None
        raise MachineFileError(f"field {key!r}: expected {what} within int64"
                               + ("" if bad is None else f", found {repr(bad)[:60]}"))
    if arr.dtype.kind == "u" and arr.max() > INT64_MAX:
        raise MachineFileError(f"field {key!r}: expected integers within int64, found {int(arr.max())}")
    arr = arr.astype(np.int64)
    low, high = (None, None) if arr.size == 0 else (int(arr.min()), int(arr.max()))
    if lo is not None and low is not None and low < lo:
        raise MachineFileError(f"field {key!r}: entries must be >= {lo}, found {low}")
    if hi is not None and high is not None and high >= hi:
        raise MachineFileError(f"field {key!r}: entries must be < {hi} (the number of entries they index), "
                               f"found {high}")
    return arr


def read_ints(d: dict, key: str, *, length: int | None = None, lo: int | None = None,
              hi: int | None = None) -> np.ndarray:
    """A 1-D integer list field, of ``length`` entries when given, entries in ``[lo, hi)``.

    The length is checked on the JSON list before it is converted, so a list sized for another
    machine is refused without building it.
    """
    value = read_field(d, key, "a list of integers")
    if isinstance(value, list) and length is not None and len(value) != length:
        raise MachineFileError(f"field {key!r}: expected {length} entries, found {len(value)}")
    return as_ints(value, key, lo=lo, hi=hi)


def read_offsets(d: dict, key: str, total: int) -> np.ndarray:
    """Episode offsets: start at 0, strictly increasing (no empty episode), end at ``total``."""
    offsets = read_ints(d, key, lo=0)
    if len(offsets) == 0 or offsets[0] != 0 or offsets[-1] != total or (np.diff(offsets) <= 0).any():
        raise MachineFileError(f"field {key!r}: expected increasing offsets from 0 to {total} (the length of "
                               f"the episode sequences), got {_short(offsets.tolist())}")
    return offsets


def read_codes(d: dict, key: str) -> np.ndarray:
    """A code table ``{"width": w, "codes": ["-0+", ...]}`` as int8 ``[n, w]``."""
    spec = read_field(d, key, "an object with 'width' and 'codes'")
    if not isinstance(spec, dict):
        _fail(key, "an object with 'width' and 'codes'", spec, show=False)
    width = read_int(spec, "width", 1)
    codes = read_field(spec, "codes", "a list of code strings")
    if not isinstance(codes, list) or not all(isinstance(c, str) and len(c) == width for c in codes):
        raise MachineFileError(f"field {key!r}.codes: expected a list of strings of {width} characters")
    from ._codes import strs_to_codes

    try:
        return strs_to_codes(codes, width)
    except (ValueError, UnicodeEncodeError) as err:
        raise MachineFileError(f"field {key!r}.codes: expected strings of '-', '0' and '+' ({err})") from err


def read_mean_action(d: dict, key: str, n_rows: int) -> np.ndarray | None:
    """Optional per-state mean actions: None, or ``n_rows`` rows of one width of finite numbers or
    null (NaN: never recorded)."""
    value = d.get(key)
    if value is None:
        return None
    if not isinstance(value, list) or len(value) != n_rows or not all(isinstance(r, list) for r in value):
        raise MachineFileError(f"field {key!r}: expected null or {n_rows} rows of numbers")
    width = len(value[0]) if value else 0
    rows = []
    for row in value:
        if len(row) != width or not all(v is None or (isinstance(v, (int, float)) and not isinstance(v, bool)
                                                      and math.isfinite(v)) for v in row):
            raise MachineFileError(f"field {key!r}: expected rows of {width} finite numbers or null")
        rows.append([np.nan if v is None else float(v) for v in row])
    return np.asarray(rows, dtype=np.float64).reshape(n_rows, width)


def _short(items: list, n: int = 6) -> str:
    return str(items) if len(items) <= n else str(items[:n])[:-1] + ", ...]"
