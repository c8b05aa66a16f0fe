"""Checkpoints: state dicts with their config, written atomically, refused when they do not match.

:func:`load` reads any kind of checkpoint the package writes and returns its module, through one
registry (:data:`LOADERS`, kind -> ``"module:function"``) whose loaders are imported on first use,
so this module imports no other layer of the package.
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import torch
from tensordict import TensorDictBase

from torchrl_a2.core.artifacts import ArtifactError, atomic_write_json, atomic_write_text, load_torch, save_torch

__all__ = ["save_checkpoint", "load_checkpoint", "atomic_write_text", "atomic_write_json", "CheckpointError",
           "MissingCheckpoint", "check_config_fields", "probe_module", "build_module", "load", "load_with_payload",
           "checkpoint_kind", "register_kind", "LOADERS"]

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


# Where each kind of checkpoint keeps what its loader reads: dotted paths into the payload and the
# type each must have (None: any), checked before the loader looks, so it reads them without a
# KeyError or an AttributeError.
_REQUIRED = {
    "dobnet": (("config.net", dict), ("state_dict", dict)),
    "quantized_dobnet": (("config.net", dict), ("state_dict", dict)),
    "axis_moore_net": (("config.net", dict), ("config.observation", dict), ("state_dict", dict)),
    "qbn": (("state_dict", dict),),
    "hybrid_controller": (("config.bound", None), ("config.dt", None), ("state", dict), ("state.law", torch.Tensor),
                          ("state.guard_weight", torch.Tensor), ("state.guard_bias", torch.Tensor),
                          ("state.mass", None), ("state.gravity", None)),
}
# Config sections a kind may leave out, but that are an object (or null) when there.
_OPTIONAL = {"quantized_dobnet": ("observation", "action", "hidden")}
# The payload entries that hold weights (state dicts, a controller's tensors): every floating tensor
# in them must be finite. A resumable training state keeps its model's under "model".
_WEIGHTS = ("state_dict", "model", "state")


def load_checkpoint(path, kind: str | None = None, expect_config: dict | None = None) -> dict:
    """Loads a checkpoint (tensors and plain containers only); raises :class:`CheckpointError` naming
    the file and the mismatch.

    Besides its format, kind and config, the payload's structure is checked (the entries the loader
    of its kind reads are there, state dicts map names to tensors) and every weight must be finite:
    a single ``inf`` or ``NaN`` is refused, naming the parameter.

    Examples:
        >>> import tempfile, os, torch
        >>> p = os.path.join(tempfile.mkdtemp(), "net.pt")
        >>> save_checkpoint(p, "demo", {}, {"state_dict": {"w": torch.tensor([1.0, float("inf")])}})
        >>> load_checkpoint(p)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_a2.core.checkpoint.CheckpointError: .../net.pt: weight 'state_dict.w' holds 1 non-finite value(s) (inf or NaN) of 2; refused
    """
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
    _check_structure(path, payload)
    if expect_config is not None:
        mismatch = _diff(expect_config, payload.get("config", {}))
        if mismatch:
            raise CheckpointError(f"{path} was written for another config: " + "; ".join(mismatch))
    _check_weights(path, payload)
    return payload


def _check_structure(path: Path, payload: dict) -> None:
    """A string ``kind``, an object ``config``, the entries the loader of that kind reads, and
    state dicts (``state_dict``, ``model``) that map parameter names to tensors."""
    found = payload.get("kind")
    if not isinstance(found, str):
        raise CheckpointError(f"{path}: 'kind' must be a string, found {type(found).__name__}")
    if not isinstance(payload.get("config", {}), dict):
        raise CheckpointError(f"{path}: 'config' must be a dict, found {type(payload['config']).__name__}")
    for dotted, kind in _REQUIRED.get(found, ()):
        node = payload
        for i, part in enumerate(dotted.split(".")):
            if not isinstance(node, dict) or part not in node:
                where = ".".join(dotted.split(".")[:i]) or "the payload"
                raise CheckpointError(f"{path}: a {found!r} checkpoint needs {dotted!r}, "
                                      f"which {where} does not hold")
            node = node[part]
        if kind is not None and not isinstance(node, kind):
            raise CheckpointError(f"{path}: {dotted!r} must be a {kind.__name__}, found {type(node).__name__}")
    for section in _OPTIONAL.get(found, ()):
        value = payload.get("config", {}).get(section)
        if value is not None and not isinstance(value, dict):
            raise CheckpointError(f"{path}: 'config.{section}' must be a dict or None, found {type(value).__name__}")
    for key in ("state_dict", "model"):
        if key in payload:
            sd = payload[key]
            if not isinstance(sd, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                                   for k, v in sd.items()):
                raise CheckpointError(f"{path}: {key!r} must map parameter names to tensors")


def _check_weights(path: Path, payload: dict) -> None:
    """Refuses a weight (floating tensor under :data:`_WEIGHTS`) holding inf or NaN, naming it."""
    for name, tensor in _tensors(payload, _WEIGHTS):
        if (tensor.is_floating_point() or tensor.is_complex()) and tensor.numel():
            bad = int((~torch.isfinite(tensor)).sum())
            if bad:
                raise CheckpointError(f"{path}: weight {name!r} holds {bad} non-finite value(s) (inf or NaN) "
                                      f"of {tensor.numel()}; refused")


def _tensors(obj, keys=None, prefix: str = ""):
    """``(dotted name, tensor)`` of every tensor in ``obj`` (under ``keys`` at the top level)."""
    if isinstance(obj, torch.Tensor):
        yield prefix, obj
    elif isinstance(obj, dict):
        for k, v in obj.items():
            if keys is None or k in keys:
                yield from _tensors(v, None, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            yield from _tensors(v, None, f"{prefix}[{i}]")


# What building a module from a config's values may raise on values no release wrote.
_BUILD_ERRORS = (TypeError, ValueError, KeyError, IndexError, AttributeError, RuntimeError, OverflowError,
                 ZeroDivisionError)


def _what(value) -> str:
    return f"the {type(value).__name__} {value!r}"[:120]


def check_config_fields(path, section: str, values, config_cls) -> None:
    """Refuses (:class:`CheckpointError`, naming the file and the field) a checkpoint's config
    section ``section`` (e.g. ``config.net``) whose entries are not the fields of the dataclass
    ``config_cls``, or whose values are not of their kind: an int field a positive int, a float
    field a finite number, a tuple field a list of non-negative ints. Nothing is built."""
    if not isinstance(values, dict):
        raise CheckpointError(f"{path}: field {section!r} must be an object, got {_what(values)}")
    fields = {f.name: f for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(values) - set(fields), key=str)
    if unknown:
        raise CheckpointError(f"{path}: field {section!r} holds unknown entries {unknown}; expected some of "
                              f"{sorted(fields)}")
    for name, value in values.items():
        default, where = fields[name].default, f"{section}.{name}"
        if isinstance(default, bool):
            ok, expected = isinstance(value, bool), "a bool"
        elif isinstance(default, int):
            ok = isinstance(value, int) and not isinstance(value, bool) and value >= 1
            expected = "a positive int"
        elif isinstance(default, float):
            ok = (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value))
            expected = "a finite number"
        elif isinstance(default, tuple):
            ok = isinstance(value, (list, tuple)) and all(
                isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in value)
            expected = "a list of non-negative ints"
        else:
            continue
        if not ok:
            raise CheckpointError(f"{path}: field {where!r} must be {expected}, got {_what(value)}")


def probe_module(path, build, section: str):
    """``build()`` run on the meta device (no memory allocated, whatever sizes the config holds):
    the module's skeleton, or a :class:`CheckpointError` naming the file and ``section``, the
    config field it is built from."""
    import warnings

    try:
        with torch.device("meta"), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a probe: e.g. torch's notice on a zero-width layer, refused after
            return build()
    except CheckpointError:
        raise
    except _BUILD_ERRORS as err:
        raise CheckpointError(f"{path}: field {section!r} does not describe a module: {err}") from err


def build_module(path, build, state_dict: dict, section: str, sections: dict | None = None):
    """``build()``'s module with the checkpoint's ``state_dict`` loaded, the config values it is
    built from checked first (:class:`CheckpointError` naming the file and ``section``, the config
    field it reads; ``sections`` maps a weight-name prefix to the field of its submodule): it is
    built on the meta device (:func:`probe_module`), its weights' names and shapes compared with
    the file's, and only then built for real, so no allocation is sized by a number of the file
    before it is checked.

    Examples:
        >>> import torch
        >>> sd = torch.nn.Linear(2, 3).state_dict()
        >>> build_module("net.pt", lambda: torch.nn.Linear(2, 3), sd, "config.net").out_features
        3
        >>> build_module("net.pt", lambda: torch.nn.Linear(2, 10 ** 12), sd, "config.net")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_a2.core.checkpoint.CheckpointError: net.pt: the weights do not match field 'config.net': weight 'state_dict.weight' has shape [3, 2] in the file, but the config makes it [1000000000000, 2]
    """
    probe = probe_module(path, build, section)
    field = lambda name: next((f for prefix, f in (sections or {}).items() if name.startswith(prefix)),  # noqa: E731
                              section)
    expected = {k: tuple(v.shape) for k, v in probe.state_dict().items()}
    del probe
    found = {k: tuple(v.shape) for k, v in state_dict.items()}
    missing, unexpected = sorted(set(expected) - set(found)), sorted(set(found) - set(expected))
    if missing or unexpected:
        names = missing or unexpected
        raise CheckpointError(f"{path}: the weights do not match field {field(names[0])!r}: "
                              + "; ".join(f"{what} {names[:3]}" + (f" and {len(names) - 3} more" if len(names) > 3
                                                                    else "")
                                          for what, names in (("missing", missing), ("unexpected", unexpected))
                                          if names))
    for name in expected:
        if expected[name] != found[name]:
            raise CheckpointError(f"{path}: the weights do not match field {field(name)!r}: weight "
                                  f"'state_dict.{name}' has shape {list(found[name])} in the file, but the config "
                                  f"makes it {list(expected[name])}")
    try:
        module = build()
        module.load_state_dict(state_dict)
    except _BUILD_ERRORS as err:
        raise CheckpointError(f"{path}: the weights do not match field {section!r}: {err}") from err
    return module


# ---------------------------------------------------------------------- the registry of kinds
#: Each kind of checkpoint the package writes -> ``"module:function"``, the loader that reads it:
#: ``function(path, device=None) -> (module, payload)``, imported on first use. The module that
#: writes a kind owns its loader; :func:`register_kind` adds one.
LOADERS: dict = {
    "dobnet": "torchrl_a2.modules.dobnet:load_dobnet",
    "quantized_dobnet": "torchrl_a2.modules.quantized:load_quantized",
    "axis_moore_net": "torchrl_a2.modules.axis_machine:load_axis_machine",
    "qbn": "torchrl_a2.modules.quantization:load_quantizer",
    "hybrid_controller": "torchrl_a2.explain.fitted_hybrid:load_hybrid_checkpoint",
    "recurrent_policy": "torchrl_a2.modules.recurrent_policies:load_recurrent_checkpoint",
    "moore_machine_net": "torchrl_a2.modules.moore_net:load_moore_machine_net",
    "hybrid_moore_net": "torchrl_a2.modules.hybrid_machine:load_hybrid_machine",
    "quantized_policy_codes": "torchrl_a2.explain.quantize:load_quantized_policy",
}


def register_kind(kind: str, loader) -> None:
    """Registers ``loader`` (a callable or ``"module:function"``) for checkpoints of ``kind``:
    ``loader(path, device=None)`` returns ``(module, payload)``."""
    if not isinstance(kind, str) or not kind:
        raise ValueError(f"a checkpoint kind must be a non-empty string, got {kind!r}")
    LOADERS[kind] = loader


def checkpoint_kind(path) -> str:
    """The kind of the checkpoint at ``path`` (checked as :func:`load_checkpoint` checks it)."""
    return load_checkpoint(path)["kind"]


def _loader(path, kind: str):
    entry = LOADERS.get(kind)
    if entry is None:
        raise CheckpointError(f"{path} holds a {kind!r} checkpoint, which no loader reads; known kinds: "
                              f"{sorted(LOADERS)}")
    if isinstance(entry, str):
        import importlib

        module, _, name = entry.partition(":")
        entry = getattr(importlib.import_module(module), name)
    return entry


def load_with_payload(path, device=None) -> tuple:
    """``(module, payload)`` of the checkpoint at ``path``, whichever kind it is, on ``device``.

    Loading is weights-only (tensors and plain containers: nothing in the file runs). A kind no
    loader reads is a :class:`CheckpointError` naming the file and the kinds known.

    Examples:
        >>> from torchrl_a2.core.pretrained import pretrained_path
        >>> net, payload = load_with_payload(pretrained_path("dobnet"))
        >>> type(net).__name__, payload["kind"]
        ('DOBNet', 'dobnet')
    """
    return _loader(path, checkpoint_kind(path))(path, device=device)


def load(path, device=None):
    """The module the checkpoint at ``path`` holds, whichever kind it is (:func:`load_with_payload`)."""
    return load_with_payload(path, device)[0]
