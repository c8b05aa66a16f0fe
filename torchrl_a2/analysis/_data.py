"""Reading recorded rollouts: key and shape checks, episode structure, flat valid steps."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_a2.errors import RecordsError
from torchrl_a2.keys import (ACTION_CODE, CODE_KEYS, HIDDEN_CODE, INITIAL_ACTION_CODE, INITIAL_CODE_KEYS,
                             INITIAL_HIDDEN_CODE, MASK)

from ._codes import as_code_array, unique_inverse

# A private module: the package imports its names explicitly; users call the analysis subpackage.

EXTRA_KEYS = ("action", "disturbance", "observation")
_EPISODE_KEYS = (("collector", "traj_ids"), "episode")


@dataclass
class Rollouts:
    """The valid steps of ``E`` episodes, flattened episode after episode.

    Step ``k`` of episode ``e`` is row ``offsets[e] + k`` of the per-step arrays.
    """

    observation_code: np.ndarray  # [N, Do] int8
    hidden_code: np.ndarray  # [N, Dh] int8
    action_code: np.ndarray  # [N, Da] int8
    offsets: np.ndarray  # [E + 1]
    initial_hidden_code: np.ndarray | None = None  # [E, Dh] int8
    initial_action_code: np.ndarray | None = None  # [E, Da] int8
    extras: dict = field(default_factory=dict)  # key -> [N, ...] float64

    @property
    def n_episodes(self) -> int:
        return len(self.offsets) - 1

    @property
    def n_steps(self) -> int:
        return int(self.offsets[-1])

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(self.offsets)

    def is_first_step(self) -> np.ndarray:
        first = np.zeros(self.n_steps, dtype=bool)
        first[self.offsets[:-1]] = True
        return first


def _to_numpy(value) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    return np.asarray(value)


def _episodes_from_flat(data: TensorDictBase) -> TensorDictBase:
    """Reshapes a flat ``[N]`` TensorDict into ``[E, T]`` with a ``mask``, by episode id."""
    ids = None
    for key in _EPISODE_KEYS:
        ids = data.get(key, None)
        if ids is not None:
            break
    if ids is None:
        raise RecordsError(
            "a flat TensorDict of shape [N] needs an episode id key, ('collector', 'traj_ids') "
            "or 'episode'; otherwise pass a TensorDict of shape [episodes, steps]"
        )
    ids = _to_numpy(ids).reshape(len(data))
    if len(ids) == 0:
        raise RecordsError("empty data: the TensorDict has no steps")
    first, inverse = unique_inverse(ids)
    unique = ids[first]
    rank = np.empty(len(unique), dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(unique))
    episode = rank[inverse.reshape(-1)]
    order = np.argsort(episode, kind="stable")
    counts = np.bincount(episode, minlength=len(unique))
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    step = np.arange(len(ids)) - starts[episode[order]]
    n_ep, n_t = len(unique), int(counts.max())
    flat_index = torch.as_tensor(order)
    out = {}
    for key in CODE_KEYS + EXTRA_KEYS + INITIAL_CODE_KEYS:
        value = data.get(key, None)
        if value is None:
            continue
        value = value[flat_index]
        padded = torch.zeros((n_ep, n_t) + tuple(value.shape[1:]), dtype=value.dtype)
        padded[torch.as_tensor(episode[order]), torch.as_tensor(step)] = value
        out[key] = padded
    mask = torch.zeros(n_ep, n_t, dtype=torch.bool)
    mask[torch.as_tensor(episode[order]), torch.as_tensor(step)] = True
    out[MASK] = mask
    from tensordict import TensorDict

    return TensorDict(out, batch_size=[n_ep, n_t])


def _width(arr: np.ndarray, key: str, shape_prefix: tuple) -> int:
    if arr.ndim != len(shape_prefix) + 1 or tuple(arr.shape[:-1]) != shape_prefix:
        raise RecordsError(
            f"`{key}` must have shape {list(shape_prefix) + ['D']}, got {list(arr.shape)}"
        )
    if arr.shape[-1] == 0:
        raise RecordsError(f"`{key}` has code width 0")
    return arr.shape[-1]


def _codes_of(value, key: str) -> np.ndarray:
    """:func:`as_code_array` of a recorded key; codes that are not ternary are refused as a
    :class:`~torchrl_a2.errors.RecordsError` (a ``ValueError``) naming the key."""
    try:
        return as_code_array(value, key)
    except ValueError as err:
        raise RecordsError(f"recorded rollouts: {err}") from err


def read_rollouts(data: TensorDictBase, require_actions: bool = True) -> Rollouts:
    """Validates recorded rollouts and returns their valid steps, flattened.

    Args:
        data: TensorDict of batch shape ``[E, T]`` with ``observation_code``, ``hidden_code``
            and ``action_code`` (``[E, T, D]``), optional ``mask`` ``[E, T]``,
            ``initial_hidden_code`` / ``initial_action_code`` ``[E, D]`` and extra keys
            ``action``, ``disturbance``, ``observation``; or a flat ``[N]`` TensorDict with
            ``("collector", "traj_ids")`` or ``episode``.
        require_actions: whether ``action_code`` must be present.
    """
    data, n_ep, n_t = _episode_layout(data)
    needed = CODE_KEYS if require_actions else CODE_KEYS[:2]
    missing = [k for k in needed if k not in data.keys()]
    if missing:
        raise RecordsError(
            f"rollout data is missing key(s) {missing}; it holds {sorted(map(str, data.keys()))}"
        )
    mask, lengths = _valid_mask(data, n_ep, n_t)
    flat = mask.reshape(-1)
    codes = _step_codes(data, flat, n_ep, n_t)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    out = Rollouts(offsets=offsets, **codes)
    for key, width_of in ((INITIAL_HIDDEN_CODE, HIDDEN_CODE), (INITIAL_ACTION_CODE, ACTION_CODE)):
        arr = _initial_codes(data, key, width_of, codes, n_ep, n_t)
        if arr is not None:
            setattr(out, key, arr)
    out.extras.update(_extras(data, flat, n_ep, n_t))
    return out


def _episode_layout(data: TensorDictBase) -> tuple[TensorDictBase, int, int]:
    """The data as episodes x steps (a flat ``[N]`` TensorDict reshaped by episode id), and its sizes."""
    if not isinstance(data, TensorDictBase):
        raise TypeError(f"rollout data must be a TensorDict, got {type(data).__name__}")
    probe = data.get(HIDDEN_CODE, None)
    episode_major = data.batch_dims == 1 and probe is not None and probe.ndim == 3
    if data.batch_dims == 1 and not episode_major:
        data = _episodes_from_flat(data)
    if data.batch_dims != 2 and not episode_major:
        raise RecordsError(
            f"rollout data must have batch shape [episodes, steps], got {list(data.batch_size)}"
        )
    if episode_major:
        n_ep, n_t = probe.shape[:2]
    else:
        n_ep, n_t = data.batch_size
    if n_ep == 0 or n_t == 0:
        raise RecordsError(f"empty data: {n_ep} episodes of {n_t} steps")
    return data, n_ep, n_t


def _valid_mask(data: TensorDictBase, n_ep: int, n_t: int) -> tuple[np.ndarray, np.ndarray]:
    """The valid steps ``[E, T]`` (all when there is no ``mask``) and each episode's length; the
    mask must mark a non-empty prefix of every episode."""
    mask = data.get(MASK, None)
    if mask is None:
        mask = np.ones((n_ep, n_t), dtype=bool)
    else:
        mask = _to_numpy(mask)
        if mask.shape == (n_ep, n_t, 1):
            mask = mask[..., 0]
        if mask.shape != (n_ep, n_t):
            raise RecordsError(f"`mask` must have shape [{n_ep}, {n_t}], got {list(mask.shape)}")
        mask = mask.astype(bool)
    lengths = mask.sum(1)
    if (lengths == 0).any():
        bad = np.flatnonzero(lengths == 0)
        raise RecordsError(
            f"episode(s) {bad[:10].tolist()} have no valid steps (mask all False); drop them"
        )
    prefix = np.arange(n_t)[None, :] < lengths[:, None]
    if not np.array_equal(prefix, mask):
        bad = np.flatnonzero((prefix != mask).any(1))
        raise RecordsError(
            f"`mask` must mark a prefix of each episode (valid steps first, then padding); "
            f"episode(s) {bad[:10].tolist()} have gaps"
        )
    return mask, lengths


def _step_codes(data: TensorDictBase, flat: np.ndarray, n_ep: int, n_t: int) -> dict:
    """The per-step codes of the valid steps, ``[N, D]`` each (an empty ``action_code`` when absent)."""
    codes = {}
    for key in CODE_KEYS:
        if key not in data.keys():
            continue
        arr = _codes_of(data.get(key), key)
        _width(arr, key, (n_ep, n_t))
        arr = arr.reshape(n_ep * n_t, -1)
        # Every step valid (the usual case): keep the view, so a memory-mapped record is not copied.
        codes[key] = arr if flat.all() else arr[flat]
    if ACTION_CODE not in codes:
        codes[ACTION_CODE] = np.zeros((int(flat.sum()), 0), dtype=np.int8)
    return codes


def _initial_codes(data: TensorDictBase, key: str, width_of: str, codes: dict, n_ep: int, n_t: int):
    """The per-episode code ``[E, D]`` recorded under ``key`` (None when absent), as wide as the
    step codes ``codes[width_of]``."""
    value = data.get(key, None)
    if value is None:
        return None
    arr = _codes_of(value, key)
    # A [E, T] TensorDict cannot hold [E, D] entries: accept them expanded over the
    # steps ([E, T, D], step 0 is read) or, in a batch-[E] TensorDict, as [E, D].
    if arr.ndim == 3 and arr.shape[:2] == (n_ep, n_t):
        arr = arr[:, 0]
    width = _width(arr, key, (n_ep,))
    expected = codes[width_of].shape[1]
    if width != expected:
        raise RecordsError(
            f"inconsistent code widths: `{key}` has width {width}, `{width_of}` has {expected}"
        )
    return np.ascontiguousarray(arr)


def _extras(data: TensorDictBase, flat: np.ndarray, n_ep: int, n_t: int) -> dict:
    """The extra per-step values (:data:`EXTRA_KEYS` recorded as ``[E, T, ...]`` tensors) of the valid
    steps, as float64."""
    extras = {}
    for key in EXTRA_KEYS:
        value = data.get(key, None)
        if value is None or not isinstance(value, torch.Tensor):
            continue
        arr = _to_numpy(value)
        if arr.shape[:2] != (n_ep, n_t):
            continue
        extras[key] = arr.reshape((n_ep * n_t,) + arr.shape[2:])[flat].astype(np.float64)
    return extras
