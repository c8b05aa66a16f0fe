"""The package's error types: one small hierarchy, so a caller can catch everything the package refuses.

Every refusal of bad input (a file, a config, an argument of an entry point) raises a subclass of
:class:`A2Error`. File problems are :class:`ArtifactError`\\ s and name the file, the field and what
was expected. Each class also derives from the builtin a caller would expect (``ValueError``,
``FileNotFoundError``), so existing ``except ValueError`` code keeps working.

This module imports nothing, so every layer may use it. The errors of the checkpoint and run
layers are defined beside the code that raises them and re-exported here on first use (so that
``from torchrl_a2.errors import CheckpointError`` works without this module importing torch):
:class:`CheckpointError` and :class:`MissingCheckpoint` (``torchrl_a2.core.checkpoint``),
:class:`StageMismatch` and :class:`MissingStageOutput` (``torchrl_a2.pipeline``).

Examples:
    >>> issubclass(MissingArtifact, ArtifactError) and issubclass(ArtifactError, A2Error)
    True
    >>> isinstance(ArtifactError("x"), ValueError)
    True
"""
from __future__ import annotations

from torchrl_a2._lazy import lazy_exports

__all__ = ["A2Error", "ArtifactError", "MissingArtifact"]


class A2Error(Exception):
    """Base of every error the package raises on purpose."""


class ArtifactError(A2Error, ValueError):
    """A file is missing, truncated, corrupt, or holds something that is not what it should."""


class MissingArtifact(ArtifactError, FileNotFoundError):
    """A file that should be there is not (an ``ArtifactError`` and a ``FileNotFoundError``)."""


class MachineFileError(ArtifactError):
    """A machine file (JSON of a MooreMachine, ReducedMooreMachine or KeyMooreMachine) is malformed:
    a field is missing, of the wrong type, out of range or inconsistent with the others."""


class RecordsError(ArtifactError):
    """A folder of recorded rollouts (``meta.json`` and ``*.memmap`` files) does not hold what the
    records writer writes: an unknown key, a wrong dtype or shape, a file of the wrong size."""


class SweepConfigError(ArtifactError):
    """A sweep file (or sweep dict) is malformed: an unknown key or option, a bad grid, too many points."""


class RecordedConflictError(A2Error, ValueError):
    """Recorded codes contradict themselves (a state emitting two actions, or a (state, observation)
    pair with two successors) where a machine was asked to refuse that (``on_conflict="raise"``)."""


__all__ += ["MachineFileError", "RecordsError", "SweepConfigError", "RecordedConflictError"]


class RunDirectoryError(A2Error, ValueError):
    """A run directory (``--out``) cannot be used: an existing file, a symlink out of it, a
    directory of another kind (not a run), or a run of another config (:class:`StageMismatch`)."""


class RunLocked(RunDirectoryError):
    """Another process is running in the run directory: it holds the directory's lock file."""


class SchemaError(ArtifactError):
    """An artifact of a schema this release does not read (a newer release's, or no release's)."""


__all__ += ["RunDirectoryError", "RunLocked", "SchemaError"]


#: Errors defined beside the code that raises them, importable from here (loaded on first use).
_ELSEWHERE = {"CheckpointError": "torchrl_a2.core.checkpoint", "MissingCheckpoint": "torchrl_a2.core.checkpoint",
              "StageMismatch": "torchrl_a2.pipeline", "MissingStageOutput": "torchrl_a2.pipeline"}


__getattr__, __dir__ = lazy_exports(globals(), _ELSEWHERE)
