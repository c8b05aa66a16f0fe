"""Embedded run configurations: ``quick`` (minutes), ``paper`` (the paper's counts; the shipped nets' recipe), ``a2c``.

Examples:
    >>> load_preset("quick")["train"]["stages"]
    ['distill', 'backprop']
"""
from __future__ import annotations

import copy
import json
from importlib import resources

__all__ = ["load_preset", "available_presets"]


def available_presets() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files(__name__).iterdir() if p.name.endswith(".json"))


def load_preset(name: str) -> dict:
    """Returns a fresh copy of preset ``name``."""
    names = available_presets()
    if name not in names:
        raise ValueError(f"unknown preset {name!r}; available: {names}")
    return copy.deepcopy(json.loads(resources.files(__name__).joinpath(f"{name}.json").read_text()))
