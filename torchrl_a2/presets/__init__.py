"""Embedded run configurations: ``quick`` (minutes), ``paper`` (the paper's counts; the shipped nets' recipe), ``a2c``.

Examples:
    >>> load_preset("quick")["train"]["stages"], load_preset("paper")["train"]["stages"]
    (['backprop'], ['distill', 'backprop'])
"""
from __future__ import annotations

import copy
import dataclasses
import json
from importlib import resources

__all__ = ["load_preset", "available_presets", "config_from_section", "check_int_options"]


def available_presets() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files(__name__).iterdir() if p.name.endswith(".json"))


def load_preset(name: str) -> dict:
    """Returns a fresh copy of preset ``name``."""
    names = available_presets()
    if name not in names:
        raise ValueError(f"unknown preset {name!r}; available: {names}")
    return copy.deepcopy(json.loads(resources.files(__name__).joinpath(f"{name}.json").read_text()))


def check_int_options(config, section: str, positive: tuple = (), non_negative: tuple = ()) -> None:
    """Refuses (``ValueError`` naming ``section.option``) a field of ``config`` in ``positive`` that
    is not an int >= 1, or one in ``non_negative`` that is not an int >= 0 (bools are not ints here).

    Examples:
        >>> from types import SimpleNamespace
        >>> check_int_options(SimpleNamespace(episodes=0), "extract", positive=("episodes",))
        Traceback (most recent call last):
        ...
        ValueError: extract.episodes must be a positive int, got 0
    """
    for names, low, kind in ((positive, 1, "positive"), (non_negative, 0, "non-negative")):
        for name in names:
            value = getattr(config, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise ValueError(f"{section}.{name} must be a {kind} int, got {value!r}")


def config_from_section(cls, section: dict | None, name: str):
    """The dataclass ``cls`` built from a run config's ``name`` section: missing keys take the
    defaults, unknown keys are refused (naming them and the known ones), JSON lists become the
    tuples the tuple-typed fields hold.

    Examples:
        >>> from torchrl_a2.explain.extraction import ExtractConfig
        >>> config_from_section(ExtractConfig, {"sweep": [0.5, 1.0]}, "extract").sweep
        (0.5, 1.0)
    """
    section = dict(section or {})
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(section) - set(fields)
    if unknown:
        raise ValueError(f"unknown {name} option(s) {sorted(unknown)}; known: {sorted(fields)}")
    for key, value in section.items():
        if isinstance(value, list) and fields[key].type in ("tuple", tuple):
            section[key] = tuple(value)
    return cls(**section)
