"""What the report reads, checked before it is used: each JSON artifact against the fields the
report formats, refused (:class:`~torchrl_a2.errors.ArtifactError`) naming the file, the field and
what was expected, never a raw ``TypeError`` / ``KeyError`` from deep in the formatting.

A spec is a dict ``{field: kind}``: a kind is ``int``, ``float`` (any number), ``bool``, ``str``,
``list`` or ``dict`` (any such value), a nested spec (an object with those fields), ``[spec]`` (a
list of such values) or ``{"*": spec}`` (an object whose every value is such). A field whose name
ends in ``?`` may be absent (or ``null``).

Examples:
    >>> check_fields({"sizes": "lots"}, {"sizes": {"raw_states": int}}, "machine/summary.json")
    Traceback (most recent call last):
    ...
    torchrl_a2.errors.ArtifactError: machine/summary.json: field 'sizes' must be an object, got the str 'lots'
"""
from __future__ import annotations

import json
from pathlib import Path

from torchrl_a2.core.artifacts import check_schema
from torchrl_a2.errors import A2Error, ArtifactError, MissingArtifact

__all__ = ["check_fields", "read_checked_json", "MACHINE_SUMMARY", "METRICS", "HYBRID_SUMMARY", "reading"]

_STAT = {"mean": float, "median": float}
_NAMES = {int: "an int", float: "a number", bool: "true or false", str: "a string", list: "a list", dict: "an object"}

#: The fields of ``machine/summary.json`` the report reads (extraction's and per-axis extraction's).
MACHINE_SUMMARY = {
    "episodes": int, "steps": int, "net?": str, "per_axis?": bool, "axis_episodes?": int,
    "distinct_codes_joint?": {"hidden_code": int, "observation_code": int, "action_code": int},
    "warnings?": [str],
    "sizes": {"raw_states": int, "raw_observations": int, "actions_used": int, "action_code_space": int,
              "reduced_states": int, "state_lower_bound": int, "proven_minimal": bool, "observation_groups": int,
              "observation_lower_bound": int, "observation_proven_minimal?": bool, "verified": bool,
              "minimize_seconds": float, "recorded_steps?": int, "tree_of_recording?": bool},
    "key": {"threshold": float, "episodes": int, "states": list, "sweep": {"*": int}},
    "cycles": {"episodes": int, "cyclic_episodes": int, "paper_cyclic_episodes?": int, "min_repeats?": int,
               "patterns": [{"cycle": list, "episodes": int}],
               "axis?": {"min_switches": int, "n_cyclic": int, "episodes": int, "cyclic_per_axis": [int],
                         "mean_switches_per_axis": [float], "saturated_fraction_per_axis": [float]}},
    "hybrid_machine?": {"fidelity": dict, "completion": dict, "key_states_per_axis": [int],
                        "paper_cyclic_per_axis": [int], "strict_cyclic_per_axis": [int],
                        "mode_diagram": {"figure": str, "nodes": int, "coverage": float, "caption": str,
                                         "held_out": {"one_step": float, "free_running": float, "persistence": float}}},
    "machine_policy?": {"episodes": int, "R": float, "reward": float, "network_R": float, "network_reward": float,
                        "action_agreement": float, "fallback_fraction": float, "fallback?": str},
}

#: The fields of ``evaluation/metrics.json`` the report reads.
METRICS = {"episodes": int, "seed": int,
           "policies": {"*": {"label": str, "regulation_error": _STAT, "reward": _STAT}}}

#: The fields of ``hybrid/summary.json`` the report reads.
HYBRID_SUMMARY = {
    "features": [str], "law": [[float]], "episodes": int, "seed": int, "switches_per_episode": float,
    "network_switches_per_episode": float, "mode_agreement": float, "mode_agreement_per_axis": {"*": float},
    "modes": {"count": int}, "parameters": {"hybrid": int, "network": int},
    "regulation_error": _STAT, "reward": _STAT,
    "compared": {"*": {"label": str, "regulation_error": _STAT, "reward": _STAT}},
    "fit": {"level": float, "recorded_episodes": int, "kept_round": int,
            "rounds": [{"round": int, "validation_R": float}],
            "law": [{"axis": str, "mode": str, "steps": int}],
            "guards": [{"axis": str, "from": str, "steps": int, "accuracy": float}]},
}


def _is(value, kind) -> bool:
    if kind is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, kind)


def _got(value) -> str:
    text = repr(value)
    return f"the {type(value).__name__} {text if len(text) <= 60 else text[:57] + '...'}"


def check_fields(obj, spec, path, field: str = "") -> None:
    """Refuses ``obj`` (read from ``path``) where it lacks a field of ``spec`` or holds one of another kind."""
    where = f"field {field!r}" if field else "the file"
    if isinstance(spec, list):
        if not isinstance(obj, list):
            raise ArtifactError(f"{path}: {where} must be a list, got {_got(obj)}")
        for i, item in enumerate(obj):
            check_fields(item, spec[0], path, f"{field}[{i}]")
        return
    if isinstance(spec, dict):
        if not isinstance(obj, dict):
            raise ArtifactError(f"{path}: {where} must be an object, got {_got(obj)}")
        for name, kind in spec.items():
            if name == "*":
                for key, value in obj.items():
                    check_fields(value, kind, path, f"{field}.{key}" if field else key)
                continue
            optional, name = name.endswith("?"), name.rstrip("?")
            sub = f"{field}.{name}" if field else name
            if obj.get(name) is None:
                if not optional:
                    raise ArtifactError(f"{path}: field {sub!r} is missing (expected {_expected(kind)})")
                continue
            check_fields(obj[name], kind, path, sub)
        return
    if not _is(obj, spec):
        raise ArtifactError(f"{path}: {where} must be {_NAMES[spec]}, got {_got(obj)}")


def _expected(kind) -> str:
    return "an object" if isinstance(kind, dict) else "a list" if isinstance(kind, list) else _NAMES[kind]


def read_checked_json(path: Path, spec: dict, what: str, versioned: bool = False) -> dict:
    """The JSON object in ``path`` (``what``, for messages), checked against ``spec`` (and, where
    ``versioned``, its ``schema_version``: :func:`~torchrl_a2.core.artifacts.check_schema`)."""
    path = Path(path)
    if not path.is_file():
        raise MissingArtifact(f"{what} not found: {path}")
    try:
        obj = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ArtifactError(f"{path}: the {what} is not valid JSON: {err}") from err
    if not isinstance(obj, dict):
        raise ArtifactError(f"{path}: the {what} must be a JSON object, got {_got(obj)}")
    if versioned:
        check_schema(obj, path, what)
    check_fields(obj, spec, path)
    return obj


class reading:
    """A ``with`` block that turns any slip of the formatting on an artifact the checks let through
    (a ``KeyError``, ``TypeError``, ...) into an :class:`ArtifactError` naming the file."""

    def __init__(self, path):
        self.path = path

    def __enter__(self):
        return self

    def __exit__(self, kind, err, tb):
        if err is None or isinstance(err, A2Error) or not isinstance(
                err, (KeyError, TypeError, ValueError, IndexError, AttributeError)):
            return False
        raise ArtifactError(f"{self.path}: not what the stage that writes it writes ({type(err).__name__}: "
                            f"{err}); rerun that stage") from err
