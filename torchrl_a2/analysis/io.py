"""Machine files: JSON text of any machine, read back by its ``type``; every write is atomic.

Reading is validated (:mod:`torchrl_a2.analysis._json`, the JSON helpers and field checkers each
machine's ``from_dict`` shares): a malformed file raises
:class:`~torchrl_a2.errors.MachineFileError` naming the file, the field and what was expected.
This module sits above the three machines (it dispatches on their type), so none imports it.

Examples:
    >>> import os, tempfile
    >>> from torchrl_a2.analysis import MooreMachine, minimize, synthetic_machine_data
    >>> data = synthetic_machine_data(n_states=5, n_actions=3, n_episodes=10, n_steps=15, seed=1).data
    >>> path = os.path.join(tempfile.mkdtemp(), "reduced.json")
    >>> _ = save_machine(minimize(MooreMachine.from_rollouts(data)), path)
    >>> type(load_machine(path)).__name__
    'ReducedMooreMachine'
    >>> load_machine('{"type": "MooreMachine", "version": 1}')
    Traceback (most recent call last):
    ...
    torchrl_a2.errors.MachineFileError: machine JSON: missing field 'has_initial' (expected true or false)
"""
from __future__ import annotations

from pathlib import Path

# The JSON helpers, importable from here as before.
from ._json import (INT64_MAX, MAX_DENSE_CELLS, MachineFileError, _source, as_ints, check_type,  # noqa: F401
                    dump_json, is_int, load_json, read_bool, read_codes, read_field, read_int, read_ints,
                    read_machine, read_mean_action, read_offsets)
from .keymachine import KeyMooreMachine
from .moore import MooreMachine
from .reduced import ReducedMooreMachine

__all__ = ["save_machine", "load_machine", "dump_json", "load_json", "check_type", "MachineFileError"]


def save_machine(machine, path) -> Path:
    """Writes ``machine.to_dict()`` (any machine of the analysis) as JSON to ``path``, atomically."""
    dump_json(machine.to_dict(), path)
    return Path(path)


def load_machine(text_or_path):
    """The machine a :func:`save_machine` file (or JSON text) holds, of whichever ``type`` it names."""
    d = load_json(text_or_path, ReducedMooreMachine.JSON_TABLES)  # the only machine with a table
    kinds = {cls.__name__: cls for cls in (MooreMachine, ReducedMooreMachine, KeyMooreMachine)}
    kind = d.get("type") if isinstance(d, dict) else None
    if not isinstance(kind, str) or kind not in kinds:
        raise MachineFileError(f"{_source(text_or_path)} is not a machine file: type {kind!r}, "
                               f"expected one of {sorted(kinds)}")
    try:
        return kinds[kind].from_dict(d)
    except MachineFileError as err:
        raise MachineFileError(f"{_source(text_or_path)}: {err}") from err
