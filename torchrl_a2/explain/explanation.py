"""An explanation: the machines extracted from a policy, and how well they reproduce it.

:class:`Explanation` holds the minimized machine, the key machine, the key-state paths and cycles of
the studied episodes, a summary (sizes, how much of the machine was recorded and how much queried,
timings, warnings) and the held-out fidelity record (:func:`~torchrl_a2.explain.machine_fidelity`).
:meth:`Explanation.machine_policy` runs the machine in any TorchRL rollout; :meth:`Explanation.save`
writes the artifacts into a folder atomically (a new folder replaces the old in one rename), and
:meth:`Explanation.load` reads them back without executing code from them.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path


from torchrl_a2.analysis import KeyMooreMachine, ReducedMooreMachine, analyse_cycles
from torchrl_a2.analysis.diagrams import kmmn_to_dot, render, write_dot
from torchrl_a2.core.artifacts import SCHEMA_VERSION, atomic_write_json, atomic_write_text, read_json
from torchrl_a2.errors import ArtifactError
import torchrl_a2.modules  # noqa: F401  (registers the quantizer kinds Quantizer.from_config reads)

from .source import CodeSource

__all__ = ["Explanation"]


class Explanation:
    """The result of :func:`~torchrl_a2.explain.explain` (see the module's docstring).

    Attributes:
        source: the code source the machine was read from (:class:`~torchrl_a2.explain.MachineNetSource`,
            or a platform net's, :mod:`~torchrl_a2.explain.platform`).
        reduced: the minimized machine (:class:`~torchrl_a2.analysis.ReducedMooreMachine`).
        key: the key machine of the studied episodes.
        summary: sizes, recorded and queried shares, timings, warnings, the config.
        fidelity: the machine run alone on held-out episodes beside the policy.
        records, recorded, verification, held_out: (``worked``'s entries) what
            :func:`~torchrl_a2.explain.explain` worked from (the recorded codes and rollout, the recorded machine, the check that the minimized
            machine replays every recorded step, the held-out rollout where the source keeps it);
            ``None`` after :meth:`load` (they are not saved).
    """

    def __init__(self, source: CodeSource, reduced: ReducedMooreMachine, key: KeyMooreMachine,
                 summary: dict, fidelity: dict, worked: dict | None = None):
        self.source, self.reduced, self.key = source, reduced, key
        self.summary, self.fidelity = summary, fidelity
        worked = worked or {}
        self.records, self.recorded = worked.get("records"), worked.get("recorded")
        self.verification, self.held_out = worked.get("verification"), worked.get("held_out")
        self.cycles = analyse_cycles(key)

    def machine_policy(self):
        """The reduced machine as a TorchRL policy (:meth:`CodeSource.machine_policy`): it reads the
        env's observation, codes it as the source does, and writes the env action of its state."""
        return self.source.machine_policy(self.reduced)

    def key_state_paths(self) -> list[list[int]]:
        """Each studied episode's key-state path (consecutive repeats kept)."""
        return [list(map(int, p)) for p in self.key.state_sequences()]

    # ------------------------------------------------------------------ files
    @staticmethod
    def check_directory(directory) -> Path:
        """Refuses, before any work, a ``directory`` :meth:`save` would not write: a file, a symlink, or a
        folder holding something else than an explanation (another run, your files). Usage:
        ``Explanation.check_directory(out)`` before ``explain(...)``, so a bad ``--out`` costs no training."""
        directory = Path(directory)
        if directory.is_symlink():
            raise ArtifactError(f"{directory} is a symlink: refusing to write through it")
        if directory.exists() and not directory.is_dir():
            raise ArtifactError(f"{directory} is an existing file, not a directory")
        if directory.is_dir() and any(directory.iterdir()) and not (directory / "explanation.json").is_file():
            held = sorted(p.name for p in directory.iterdir())[:5]
            raise ArtifactError(f"{directory} exists and holds no explanation (no explanation.json; it holds {held}): "
                                "refusing to replace it; choose another directory")
        return directory

    def save(self, directory) -> Path:
        """Writes the artifacts into ``directory`` (replacing a previous explanation there whole):
        ``explanation.json``, ``source.pt`` (weights only), ``machine/reduced.json``, ``machine/kmmn.json``,
        ``machine/kmmn.dot`` (and ``.svg`` with Graphviz) and ``report.md``. Everything is written into
        a temporary folder beside it first: a failure leaves ``directory`` as it was."""
        directory = self.check_directory(directory)
        directory.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", dir=directory.parent))
        try:
            self._write(tmp)
            if directory.exists():
                self.check_directory(directory)  # it may have changed while writing
                old = Path(tempfile.mkdtemp(prefix=f".{directory.name}.old.", dir=directory.parent))
                os.replace(directory, old / "x")
                try:
                    os.replace(tmp, directory)
                except BaseException:  # put the previous explanation back rather than leave none
                    os.replace(old / "x", directory)  # (if this fails too, it stays in `old`, hidden, not lost)
                    old.rmdir()
                    raise
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(tmp, directory)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        return directory

    def _write(self, out: Path) -> None:
        (out / "machine").mkdir(parents=True)
        self.source.save(out / "source.pt")
        self.reduced.to_json(out / "machine" / "reduced.json")
        self.key.to_json(out / "machine" / "kmmn.json")
        dot = kmmn_to_dot(self.key, title=f"key machine of {self.summary.get('policy', 'the policy')}")
        write_dot(dot, out / "machine" / "kmmn.dot")
        try:
            render(dot, out / "machine" / "kmmn.svg")
        except Exception:  # Graphviz missing: the DOT file is the diagram
            pass
        record = {"schema_version": SCHEMA_VERSION, "summary": self.summary, "fidelity": self.fidelity,
                  "keys": {"observation": getattr(self.source, "observation_key", "observation"),
                           "action": getattr(self.source, "action_key", "action")},
                  "cycles": {"converged": [None if c is None else list(c) for c in self.cycles.converged]}}
        atomic_write_json(out / "explanation.json", record)
        from .report import explanation_report  # the report reads what was written

        atomic_write_text(out / "report.md", explanation_report(self))

    @classmethod
    def load(cls, directory) -> "Explanation":
        """Reads :meth:`save`'s folder back (JSON and a weights-only checkpoint of any kind the
        package writes, through its registry: no code runs)."""
        directory = Path(directory)
        record = read_json(directory / "explanation.json", "explanation")
        if not isinstance(record, dict) or not isinstance(record.get("summary"), dict) \
                or not isinstance(record.get("fidelity"), dict) or not isinstance(record.get("keys"), dict):
            raise ArtifactError(f"{directory / 'explanation.json'}: expected an object with 'summary', 'fidelity' "
                                "and 'keys' objects")
        from torchrl_a2.core.checkpoint import load

        from .platform import source_of

        keys = record["keys"]
        source = source_of(load(directory / "source.pt"), keys.get("observation", "observation"),
                           keys.get("action", "action"))
        reduced = ReducedMooreMachine.from_json(directory / "machine" / "reduced.json")
        key = KeyMooreMachine.from_json(directory / "machine" / "kmmn.json")
        return cls(source, reduced, key, record["summary"], record["fidelity"])

    def __repr__(self) -> str:
        f = self.fidelity
        kind = "memoryless policy: " if self.summary.get("memoryless") else ""
        return (f"Explanation({kind}{self.reduced.n_states} states, {len(self.key.key_states)} key states; held-out "
                f"agreement {f.get('agreement', float('nan')):.3f}, fallback {f.get('fallback', float('nan')):.3f}, "
                f"return {f.get('machine_return', float('nan')):.4g} vs {f.get('policy_return', float('nan')):.4g})")
