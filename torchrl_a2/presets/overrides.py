"""``--set PATH=VALUE``: one field of a resolved run config changed from the command line.

``PATH`` is a dotted path into the config (``train.backprop.lr``, ``extract.episodes``,
``platform.disturbance.amplitude``); ``VALUE`` is read as JSON (``3e-4``, ``true``, ``[0.5, 1.0]``,
``null``, ``{"rounds": 2}``) and is a plain string when it is not JSON (``explain=quantized``).
The field must exist: a section backed by a config dataclass knows its options (so an option the
preset leaves at its default can be set), any other field must already be in the config. The value
must have the field's type (the dataclass annotation, else the type of the value it replaces); an
int is taken where a float is expected. A wrong path or type is a ``ValueError`` naming the field
and what it expects (the CLI exits 2); the whole config is then checked as any config is.

Examples:
    >>> config = {"train": {"stages": ["backprop"], "backprop": {"lr": 0.001}}, "extract": {}}
    >>> apply_overrides(config, ["train.backprop.lr=3e-4", "extract.episodes=50"])["train"]["backprop"]["lr"]
    0.0003
    >>> apply_overrides(config, ["extract.episodes=many"])
    Traceback (most recent call last):
    ...
    ValueError: --set extract.episodes=many: extract.episodes expects int, got str 'many'
    >>> apply_overrides(config, ["extract.episdoes=5"])  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: --set extract.episdoes=5: unknown field 'episdoes' in extract; known: [...'episodes', ...]
"""
from __future__ import annotations

import copy
import dataclasses
import importlib
import json

__all__ = ["apply_overrides", "parse_override", "expected_type"]

#: Sections whose options are a config dataclass's fields ("module:Class").
SECTION_CLASSES = {
    "platform": "torchrl_a2.envs.platform:PlatformConfig",
    "platform.disturbance": "torchrl_a2.envs.disturbances:SinusoidalDisturbance",
    "net": "torchrl_a2.modules.dobnet:DOBNetConfig",
    "train.distill": "torchrl_a2.training.distill:DistillConfig",
    "train.backprop": "torchrl_a2.training.backprop:BackpropConfig",
    "train.a2c": "torchrl_a2.training.a2c:ActorCriticConfig",
    "train.ppo": "torchrl_a2.training.a2c:ActorCriticConfig",
    "quantize": "torchrl_a2.training.quantize:QuantizeConfig",
    "extract": "torchrl_a2.explain.extraction:ExtractConfig",
    "hybrid": "torchrl_a2.explain.fitted_hybrid:HybridConfig",
}
#: Sections without a dataclass: option -> type.
SECTION_FIELDS = {
    "": {"name": "str", "description": "str", "seed": "int", "source": "str", "explain": "str",
         "platform": "dict", "net": "dict", "train": "dict", "quantize": "dict", "extract": "dict",
         "hybrid": "dict", "evaluate": "dict"},
    "train": {"stages": "list", "distill": "dict", "backprop": "dict", "a2c": "dict", "ppo": "dict"},
    "evaluate": {"episodes": "int", "seed": "int", "references": "list"},
}
_CHECKS = {
    "int": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "float": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
    "bool": lambda v: isinstance(v, bool),
    "str": lambda v: isinstance(v, str),
    "None": lambda v: v is None,
    "tuple": lambda v: isinstance(v, list), "list": lambda v: isinstance(v, list),
    "Sequence": lambda v: isinstance(v, list), "dict": lambda v: isinstance(v, dict),
}
_JSON_TYPES = ((bool, "bool"), (int, "int"), (float, "float"), (str, "str"), (list, "list"), (dict, "dict"))


def parse_override(text: str) -> tuple[list[str], object]:
    """``"a.b=VALUE"`` as (``["a", "b"]``, the JSON value, or the text when it is not JSON)."""
    path, sep, raw = text.partition("=")
    keys = path.strip().split(".")
    if not sep or not all(k.strip() for k in keys):
        raise ValueError(f"--set takes PATH=VALUE with a dotted PATH (e.g. train.backprop.lr=3e-4), got {text!r}")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return [k.strip() for k in keys], value


def _section_fields(section: str) -> dict | None:
    """Option -> type annotation (text) of a known section, None for a section of free fields."""
    if section in SECTION_FIELDS:
        return SECTION_FIELDS[section]
    target = SECTION_CLASSES.get(section)
    if target is None:
        return None
    module, name = target.split(":")
    cls = getattr(importlib.import_module(module), name)
    return {f.name: f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
            for f in dataclasses.fields(cls)}


def _current(config: dict, keys: list[str]):
    """The value at ``keys`` in ``config``, or a sentinel when it is not there."""
    node = config
    for key in keys:
        if not isinstance(node, dict) or key not in node:
            return _MISSING
        node = node[key]
    return node


_MISSING = object()


def expected_type(config: dict, keys: list[str]) -> str | None:
    """The type the field at ``keys`` takes (annotation text), None when any JSON value goes.

    Raises ``ValueError`` for a field that is neither a known option nor in ``config``.
    """
    section, name = ".".join(keys[:-1]), keys[-1]
    fields = _section_fields(section)
    if fields is not None:
        if name not in fields:
            raise ValueError(f"unknown field {name!r} in {section or 'the config'}; known: {sorted(fields)}")
        return fields[name]
    current = _current(config, keys)
    if current is _MISSING:
        raise ValueError(f"unknown field {'.'.join(keys)!r}: not in the resolved config "
                         f"(--print-config shows it) and {section!r} is not a section of known options")
    return next((kind for t, kind in _JSON_TYPES if isinstance(current, t)), None)


def _alternatives(annotation: str) -> list[str]:
    """``"tuple[int, int] | None"`` -> ``["tuple", "None"]``: the top-level union's base names."""
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(annotation + "|"):
        depth += ch == "["
        depth -= ch == "]"
        if ch == "|" and depth == 0:
            parts.append(annotation[start:i].split("[")[0].strip())
            start = i + 1
    return parts


def _check_type(path: str, value, annotation: str | None) -> None:
    """Refuses ``value`` unless it fits ``annotation`` (unknown names, e.g. a class, accept anything)."""
    if annotation is None:
        return
    kinds = _alternatives(annotation)
    if any(k not in _CHECKS for k in kinds) or any(_CHECKS[k](value) for k in kinds):
        return
    raise ValueError(f"{path} expects {annotation}, got {type(value).__name__} {value!r}")


def _set(config: dict, keys: list[str], value) -> None:
    """Sets ``config[k0][k1]... = value``, creating missing sections."""
    node = config
    for i, key in enumerate(keys[:-1]):
        child = node.setdefault(key, {})
        if not isinstance(child, dict):
            raise ValueError(f"{'.'.join(keys[:i + 1])} is a {type(child).__name__}, not a section: "
                             f"cannot set {'.'.join(keys)}")
        node = child
    node[keys[-1]] = value


def apply_overrides(config: dict, overrides: list[str] | tuple[str, ...] = ()) -> dict:
    """A copy of ``config`` with each ``PATH=VALUE`` of ``overrides`` set, in order (the last wins).

    Each field is checked against its type before it is set (``ValueError`` naming the override,
    the field and the expected type); the values themselves are the config's checks' business.
    """
    out = copy.deepcopy(config)
    for text in overrides:
        keys, value = parse_override(text)
        path = ".".join(keys)
        try:
            _check_type(path, value, expected_type(out, keys))
            _set(out, keys, value)
        except ValueError as err:
            raise ValueError(f"--set {text}: {err}") from None
    return out
