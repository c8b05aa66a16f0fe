"""Machine files: JSON text of any machine, read back by its ``type``; every write is atomic.

Examples:
    >>> import os, tempfile
    >>> from torchrl_a2.analysis import MooreMachine, minimize, synthetic_machine_data
    >>> data = synthetic_machine_data(n_states=5, n_actions=3, n_episodes=10, n_steps=15, seed=1).data
    >>> path = os.path.join(tempfile.mkdtemp(), "reduced.json")
    >>> _ = save_machine(minimize(MooreMachine.from_rollouts(data)), path)
    >>> type(load_machine(path)).__name__
    'ReducedMooreMachine'
"""
from __future__ import annotations

import json
from pathlib import Path

from torchrl_a2.artifacts import atomic_write_text, read_json

__all__ = ["save_machine", "load_machine", "dump_json", "load_json", "check_type"]


def dump_json(d: dict, path=None) -> str:
    """Compact JSON text of ``d``; also written (atomically) to ``path`` when given."""
    text = json.dumps(d, separators=(",", ":"))
    if path is not None:
        atomic_write_text(path, text)
    return text


def load_json(text_or_path) -> dict:
    """A dict from JSON text or from the path of a file holding it."""
    if isinstance(text_or_path, Path) or (isinstance(text_or_path, str) and not text_or_path.lstrip().startswith("{")):
        return read_json(text_or_path, "machine file")
    return json.loads(text_or_path)


def check_type(d: dict, name: str) -> None:
    """Refuses JSON of another machine type, naming both."""
    if not isinstance(d, dict) or d.get("type") != name:
        found = d.get("type") if isinstance(d, dict) else type(d).__name__
        raise ValueError(f"expected JSON of a {name}, found type {found!r}")


def save_machine(machine, path) -> Path:
    """Writes ``machine.to_dict()`` (any machine of the analysis) as JSON to ``path``, atomically."""
    dump_json(machine.to_dict(), path)
    return Path(path)


def load_machine(text_or_path):
    """The machine a :func:`save_machine` file (or JSON text) holds, of whichever ``type`` it names."""
    from .keymachine import KeyMooreMachine
    from .moore import MooreMachine
    from .reduced import ReducedMooreMachine

    d = load_json(text_or_path)
    kinds = {cls.__name__: cls for cls in (MooreMachine, ReducedMooreMachine, KeyMooreMachine)}
    kind = d.get("type") if isinstance(d, dict) else None
    if kind not in kinds:
        raise ValueError(f"not a machine file: type {kind!r}, expected one of {sorted(kinds)}")
    return kinds[kind].from_dict(d)
