"""The stages of a run over one run directory: train, quantize, evaluate, extract, hybrid, report.

Every stage records what it was run with in ``stages/<stage>.json`` (written last, atomically):
a stage whose record matches the current config and whose artifacts exist is skipped; one whose
record differs is refused unless ``force`` (a run directory never silently mixes two configs);
an interrupted stage has no record and runs again (training stages resume from their state files).

A run directory is new, empty or a run of the same config (:class:`Run` refuses anything else, by
name); one process at a time works in it (a ``flock`` on ``stages/.lock``, the second refused at
once). Stage records carry a ``schema_version`` (:data:`~torchrl_a2.core.artifacts.SCHEMA_VERSION`):
records without one, of the releases before it, are read as they are; a newer one is refused.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from functools import partial
from pathlib import Path


from torchrl_a2.core.artifacts import (SCHEMA_VERSION, ArtifactError, DirectoryLock, MissingArtifact, atomic_write_json,
                                  check_schema, file_digest, read_json)
from torchrl_a2.errors import RunDirectoryError, RunLocked
from torchrl_a2.core.checkpoint import CheckpointError, checkpoint_kind
from torchrl_a2.core.devices import resolve_device

__all__ = ["Run", "StageMismatch", "RunDirectoryError", "RunLocked", "check_run_directory", "check_output_directory",
           "check_output_file", "config_difference",
           "read_run_config", "load_config", "default_config", "validate_config", "apply_run_seed", "run_pipeline",
           "run_stage", "rebuild_report", "STAGES"]

STAGES = ("train", "quantize", "evaluate", "extract", "hybrid", "report")
# The folder of each stage's artifacts: every file in it is checksummed in the stage's record.
STAGE_DIRS = {"train": "train", "quantize": "quantize", "machine_net": "machine_net", "evaluate": "evaluation",
              "extract": "machine", "hybrid": "hybrid"}


class MissingStageOutput(MissingArtifact):
    """A stage's input is missing: an earlier stage has not run (the CLI exits 1: the work cannot go on)."""


class StageMismatch(RunDirectoryError):
    """A run directory holds another configuration's artifacts (a :class:`RunDirectoryError`, so an
    :class:`~torchrl_a2.errors.A2Error` and a ``ValueError``)."""


def _file_digest(path: Path) -> str:
    return file_digest(path)[:16]


def _fingerprint(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def load_config(preset: str | None, config_file: str | None = None) -> dict:
    """A run config: the JSON file ``config_file`` if given, else the embedded ``preset``."""
    from torchrl_a2.presets import load_preset

    if config_file:
        return read_json(config_file, "config file")
    return load_preset(preset)


#: The shipped net the default pipeline explains: the per-axis hybrid Moore machine network, whose
#: machine drives the hybrid controller and is checked against it (``axis_machine``, ``quantized``
#: or ``coarse`` on request).
DEFAULT_EXPLAIN = "hybrid_machine"


def default_config(explain: str = DEFAULT_EXPLAIN) -> dict:
    """The embedded default of ``torchrl-a2 pipeline``: the paper preset's counts, shipped nets, and
    the shipped net it explains (``hybrid_machine``, the default: the per-axis hybrid Moore machine
    network; ``axis_machine``, the per-axis Moore machine network; ``quantized``, the near-lossless
    quantized DOB-net; or ``coarse``)."""
    from torchrl_a2.presets import load_preset

    config = load_preset("paper")
    config["name"] = "shipped" if explain == DEFAULT_EXPLAIN else f"shipped {explain}"
    config["description"] = {
        "hybrid_machine": "Evaluation, extraction and report of the shipped per-axis hybrid Moore machine network (a "
                          "ternary-state machine shared by the three axes that chooses each axis's mode, saturated "
                          "low, linear or saturated high, with an affine law in the linear mode), its machine run "
                          "as a hybrid controller, beside the shipped DOB-net and quantized DOB-net.",
        "axis_machine": "Evaluation, extraction and report of the shipped per-axis Moore machine network (a "
                        "ternary-state machine shared by the three axes, trained to imitate the shipped DOB-net), "
                        "beside the shipped DOB-net and quantized DOB-net.",
        "quantized": "Evaluation, extraction and report of the shipped DOB-net and quantized DOB-net.",
        "coarse": "Evaluation, extraction and report of the shipped DOB-net and the shipped coarse quantized "
                  "DOB-net (OQ and HQ of 12 and 24 ternary units learned in the closed loop: codes that repeat)."
    }.get(explain, f"The shipped DOB-net and the shipped {explain!r} net.")
    config["source"] = "shipped"
    if explain != "quantized":  # a config without "explain" explains the quantized net, as before
        config["explain"] = explain
    return config


def apply_run_seed(config: dict) -> dict:
    """The run config with its top-level ``seed`` applied: a copy whose stage seeds are shifted by it.

    ``seed`` (default 0, which changes nothing) is added to every seed that draws training or
    recorded data: each training stage's ``seed``, ``quantize.seed`` and ``quantize.collect_seed``,
    ``extract.seed`` and ``hybrid.seed``; the DOB-net's initial weights are drawn from it too (``train``). The
    evaluation episodes (``evaluate.seed`` and the recipes' validation seeds) stay fixed, so runs
    with different seeds are compared on the same episodes.
    """
    seed = config.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    out = json.loads(json.dumps(config))
    if not seed:
        return out
    from torchrl_a2.training.a2c import ActorCriticConfig
    from torchrl_a2.training.backprop import BackpropConfig
    from torchrl_a2.training.distill import DistillConfig
    from torchrl_a2.training.quantize import QuantizeConfig
    from torchrl_a2.explain.extraction import ExtractConfig

    defaults = {"distill": DistillConfig.seed, "backprop": BackpropConfig.seed, "a2c": ActorCriticConfig.seed,
                "ppo": ActorCriticConfig.seed}
    train = out.setdefault("train", {})
    for stage in train.get("stages", []):
        section = train.setdefault(stage, {})
        section["seed"] = section.get("seed", defaults.get(stage, 0)) + seed
    quantize = out.setdefault("quantize", {})
    for key in ("seed", "collect_seed"):
        quantize[key] = quantize.get(key, getattr(QuantizeConfig, key)) + seed
    extract = out.setdefault("extract", {})
    extract["seed"] = extract.get("seed", ExtractConfig.seed) + seed
    from torchrl_a2.explain.fitted_hybrid import HybridConfig
    hybrid = out.setdefault("hybrid", {})
    hybrid["seed"] = hybrid.get("seed", HybridConfig.seed) + seed
    return out


def validate_config(config: dict) -> None:
    """Checks every stage section of a run config (``ValueError`` naming the option); writes nothing."""
    from torchrl_a2.explain.extraction import ExtractConfig
    from torchrl_a2.training.quantize import resolve_quantize_config
    from torchrl_a2.training.recipes import resolve_training_plan

    if not isinstance(config, dict):
        raise ValueError(f"a run config must be a JSON object, got {type(config).__name__}")
    apply_run_seed(config)
    from torchrl_a2.envs import PlatformConfig
    PlatformConfig.from_dict(config.get("platform", {}))
    if config.get("source") != "shipped":
        resolve_training_plan(config)
    from torchrl_a2.core.pretrained import EXPLAINABLE_PRETRAINED
    explained = config.get("explain", "quantized")
    if explained not in EXPLAINABLE_PRETRAINED:
        raise ValueError(f"explain must be one of {list(EXPLAINABLE_PRETRAINED)} (a shipped net), "
                         f"got {explained!r}")
    if "explain" in config and config.get("source") != "shipped":
        raise ValueError("explain names a shipped net; a run that trains its own (a preset or a config "
                         "without source 'shipped') explains the net it quantized")
    resolve_quantize_config(config)
    if config.get("machine_net"):
        if config.get("source") == "shipped":
            raise ValueError("machine_net trains a machine network for a run that trains its DOB-net; a run from "
                             "the shipped nets explains a shipped one (explain)")
        machine_net_plan(config)
    ExtractConfig.from_dict(config.get("extract", {}))
    from torchrl_a2.explain.fitted_hybrid import HybridConfig
    HybridConfig.from_dict(config.get("hybrid", {}))
    ev = config.get("evaluate", {})
    for name in ("episodes", "seed"):
        value = ev.get(name, 1 if name == "episodes" else 0)
        if not isinstance(value, int) or isinstance(value, bool) or value < (1 if name == "episodes" else 0):
            raise ValueError(f"evaluate.{name} must be a {'positive' if name == 'episodes' else 'non-negative'} "
                             f"int, got {value!r}")
    from torchrl_a2.evaluation.comparison import resolve_references
    resolve_references(ev)


#: What a run directory holds (besides dot files): a directory holding anything else and no
#: ``config.json`` is not a run, and is refused.
RUN_ENTRIES = frozenset({"config.json", "stages", "report.md", "figures", *STAGE_DIRS.values()})
#: What ``torchrl-a2 train --out DIR`` writes into ``DIR`` (``*_state.pt`` too): a stage may start a run there.
TRAIN_ENTRIES = frozenset({"dobnet.pt", "logs"})


def _ours(name: str) -> bool:
    """Whether an entry of a directory is one a run or ``torchrl-a2 train`` writes."""
    return name in RUN_ENTRIES or name in TRAIN_ENTRIES or name.endswith("_state.pt")


def _flatten(obj, prefix: str = "") -> dict:
    """A JSON value as ``{dotted key: leaf}`` (lists are leaves)."""
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix.rstrip("."): obj}


def config_difference(old: dict, new: dict, limit: int = 4) -> str:
    """The options in which the run config ``new`` differs from ``old``, the run directory's, in words.

    Examples:
        >>> config_difference({"name": "a", "extract": {"episodes": 6}}, {"name": "b", "extract": {}})
        "extract.episodes: 6 in the run directory, not set in this run; name: 'a' in the run directory, 'b' in this run"
    """
    a, b = _flatten(json.loads(json.dumps(old, default=str))), _flatten(json.loads(json.dumps(new, default=str)))
    missing = object()
    keys = sorted(k for k in set(a) | set(b) if a.get(k, missing) != b.get(k, missing))
    show = lambda d, k: repr(d[k]) if k in d else "not set"  # noqa: E731
    words = [f"{k or '(the whole config)'}: {show(a, k)} in the run directory, {show(b, k)} in this run"
             for k in keys[:limit]]
    more = f" (and {len(keys) - limit} more)" if len(keys) > limit else ""
    return "; ".join(words) + more if words else "the same options, in another layout (an empty section)"


def check_run_directory(root: Path) -> None:
    """Refuses (:class:`RunDirectoryError`) a run directory ``root`` that is an existing file, a
    directory that is neither empty nor a run (nor what ``torchrl-a2 train`` writes), or a run
    holding a symlink out of it."""
    if os.path.lexists(root) and not root.is_dir():
        what = (f"a symlink to {os.readlink(root)}, which is not a directory" if root.is_symlink()
                else "an existing file, not a directory")
        raise RunDirectoryError(f"--out {root} is {what}: a run directory must be a directory (new, empty, or "
                                f"a run's); choose another --out")
    if not root.is_dir():
        return
    names = sorted(p.name for p in root.iterdir() if not p.name.startswith("."))
    if (root / "sweep.json").exists() and "config.json" not in names:
        raise RunDirectoryError(f"{root} holds a sweep (sweep.json), not a run: its runs are in {root / 'runs'}; "
                                f"choose another --out, or one of the sweep's run directories")
    foreign = [n for n in names if not _ours(n)]
    if foreign and "config.json" not in names:
        shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        raise RunDirectoryError(f"{root} is not empty and holds no torchrl-a2 run (no config.json; it holds "
                                f"{shown}): refusing to write into it; choose a new or empty --out")
    _refuse_links_out(root)


def check_output_directory(root, what: str, ours, option: str = "--out") -> None:
    """Refuses (:class:`RunDirectoryError`, naming the problem) an output directory ``root`` of a
    command that writes outside :class:`Run` (``torchrl-a2 train --out``, ``sweep --out``): an
    existing file (or a symlink to something that is not a directory), a non-empty directory
    holding an entry that ``ours(name)`` does not accept (a directory of something else), or one
    whose entries hold a symlink that leads out of it. ``what`` names the directory in the message
    (e.g. ``"training directory"``). A new or empty directory, or one of the same kind, passes.

    Examples:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> _ = (d / "notes.txt").write_text("mine")
        >>> check_output_directory(d, "training directory", TRAIN_ENTRIES.__contains__)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_a2.errors.RunDirectoryError: --out ... is not empty and is not a training directory (it holds notes.txt): refusing to write into it; choose a new or empty --out
    """
    root = Path(root)
    if os.path.lexists(root) and not root.is_dir():
        kind = (f"a symlink to {os.readlink(root)}, which is not a directory" if root.is_symlink()
                else "an existing file, not a directory")
        raise RunDirectoryError(f"{option} {root} is {kind}: a {what} must be a directory (new, empty, or one "
                                f"of a previous run of the same command); choose another {option}")
    if not root.is_dir():
        return
    names = sorted(p.name for p in root.iterdir() if not p.name.startswith("."))
    foreign = [n for n in names if not ours(n)]
    if foreign:
        shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        raise RunDirectoryError(f"{option} {root} is not empty and is not a {what} (it holds {shown}): refusing "
                                f"to write into it; choose a new or empty {option}")
    _refuse_links_out(root, names, option)


def check_output_file(path, option: str) -> None:
    """Refuses (:class:`RunDirectoryError`) a file a command is to write (``torchrl-a2 evaluate
    --json PATH``) that is an existing directory, a symlink (writing would replace the link, or
    write where it leads), or whose folder is an existing file."""
    path = Path(path)
    if path.is_symlink():
        raise RunDirectoryError(f"{option} {path} is a symlink to {os.readlink(path)}: refusing to write through "
                                f"or over a link; pass the file itself, or another path")
    if path.is_dir():
        raise RunDirectoryError(f"{option} {path} is an existing directory, not a file: pass a file path (e.g. "
                                f"{path / 'metrics.json'})")
    for parent in path.parents:
        if os.path.lexists(parent):
            if not parent.is_dir():
                raise RunDirectoryError(f"{option} {path}: {parent} is an existing file, not a directory; choose "
                                        f"another {option}")
            break


def _refuse_links_out(root: Path, names=None, option: str = "--out") -> None:
    """Refuses a symlink, among what a run writes in ``root`` (or among ``names``), that leads out of ``root``."""
    base = root.resolve()
    for name in sorted(RUN_ENTRIES if names is None else names):
        top = root / name
        paths = [top] if not top.is_dir() or top.is_symlink() else [top, *sorted(top.rglob("*"))]
        for path in paths:
            if path.is_symlink() and not Path(os.path.realpath(path)).is_relative_to(base):
                raise RunDirectoryError(
                    f"{path} is a symlink to {os.path.realpath(path)}, outside the run directory {root}: a run "
                    f"reads and writes only inside its directory; replace the link by a copy, or choose "
                    f"another {option}")


def read_run_config(root: Path, force: bool = False) -> dict | None:
    """The config of the run in ``root`` (``None`` if it has none yet; a damaged one too under
    ``force``, which starts the run over); refuses one that is not a JSON object, by name."""
    path = root / "config.json"
    if not path.exists():
        return None
    try:
        old = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        if force:
            return None
        raise RunDirectoryError(f"{path} is not valid JSON ({err}): the run directory's config is damaged; use "
                                f"--force to start the run over in it, or choose another --out") from err
    if not isinstance(old, dict):
        if force:
            return None
        raise RunDirectoryError(f"{path} holds a JSON {type(old).__name__}, not a run config (a JSON object): "
                                f"{root} is not a torchrl-a2 run directory, or its config.json was replaced; use "
                                f"--force to start the run over in it, or choose another --out")
    return old


def check_record(rec, path: Path, stage: str) -> dict:
    """A stage record read from ``path``, checked: its schema, and the fields a run reads."""
    if not isinstance(rec, dict):
        raise ArtifactError(f"{path}: a stage record must be a JSON object, got a {type(rec).__name__}; delete "
                            f"it to redo the {stage!r} stage")
    check_schema(rec, path, "stage record")
    for field, kind, expected in (("fingerprint", str, "a string"), ("outputs", dict, "an object")):
        if not isinstance(rec.get(field, {} if field == "outputs" else None), kind):
            raise ArtifactError(f"{path}: field {field!r} must be {expected}, got {rec.get(field)!r}; delete the "
                                f"record to redo the {stage!r} stage")
    if not all(isinstance(v, str) for v in rec.get("outputs", {}).values()):
        raise ArtifactError(f"{path}: field 'outputs' must map file names to SHA-256 strings; delete the record "
                            f"to redo the {stage!r} stage")
    return rec


class Run:
    """A run directory: its resolved config, stage records and artifact paths.

    Nothing is written until a stage starts: a run refused at its config, or at a wrong input
    file, leaves the directory as it was. Each stage record lists the SHA-256 of every file the
    stage wrote; a file that no longer matches (truncated, corrupted, edited) makes the stage
    run again, and a stage reading it refuses it by name.

    The directory must be new, empty, or a run of the same config (another config is refused
    unless ``force``; an existing file, a directory of something else, or a symlink out of the
    run is refused: :func:`check_run_directory`). One process at a time works in it: a ``Run``
    holds the directory's lock (:class:`~torchrl_a2.core.artifacts.DirectoryLock`, a non-blocking
    ``flock``) from its start, or from its first write for a new directory, until :meth:`close`
    (a ``with`` block) or its process ends; a second process's ``Run`` is refused at once
    (:class:`~torchrl_a2.errors.RunLocked`, naming the holder). A stage the pipeline runs beside
    another works in a child process that closes its copy of the lock (it ends with the parent
    alone) and dies with its parent.

    Examples:
        >>> import tempfile
        >>> with Run(tempfile.mkdtemp(), {"name": "demo"}) as run:
        ...     run.is_done("evaluate", {"episodes": 10})
        False
    """

    def __init__(self, root, config: dict, force: bool = False):
        if not isinstance(config, dict):
            raise RunDirectoryError(f"a run config must be a JSON object, got a {type(config).__name__}")
        self.root, self.config, self.force = Path(root), config, force
        self._claimed = False
        self.beside = None  # the stage running at once in another process, noted in the records
        self._lock = DirectoryLock(self.root, "stages/.lock")  # beside the records, no stage's output
        self._check()  # before the lock: a refused run writes nothing, not even a lock file
        if self.root.is_dir():
            self._lock.acquire()
            try:
                self._check()  # again under the lock: another run may have claimed the directory meanwhile
            except BaseException:
                self._lock.release()
                raise

    def _check(self) -> None:
        """Refuses a directory that is not this run's (see :func:`check_run_directory`) or another config's."""
        check_run_directory(self.root)
        old = read_run_config(self.root, self.force)
        if old is not None and _fingerprint(old) != _fingerprint(self.config) and not self.force:
            raise StageMismatch(f"{self.root} holds a run with another config ({self.root / 'config.json'}: "
                                f"{config_difference(old, self.config)}); use --force to replace its artifacts or "
                                f"choose another --out")

    def close(self) -> None:
        """Releases the run directory's lock (also at the end of a ``with`` block, or of the process)."""
        self._lock.release()

    def __enter__(self) -> "Run":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        lock = getattr(self, "_lock", None)
        if lock is not None:
            try:
                lock.release()
            except Exception:  # noqa: BLE001 - at interpreter exit; the kernel drops the lock anyway
                pass

    def _claim(self) -> None:
        """Writes ``config.json`` when the first stage starts (not before: a refused run writes nothing)."""
        if self._claimed:
            return
        if not self._lock.held:  # a new directory: made and locked now, then checked again under the lock
            self.root.mkdir(parents=True, exist_ok=True)
            self._lock.acquire()
            self._check()
        atomic_write_json(self.root / "config.json", self.config)
        self._claimed = True

    def path(self, *parts) -> Path:
        return self.root.joinpath(*parts)

    def _record_path(self, stage: str) -> Path:
        return self.path("stages", f"{stage}.json")

    def record(self, stage: str) -> dict | None:
        """``stage``'s record (``None`` if it has not run), checked (:func:`check_record`)."""
        p = self._record_path(stage)
        if not p.exists():
            return None
        try:
            rec = json.loads(p.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ArtifactError(f"{p} is not valid JSON ({err}); delete it to redo the {stage!r} stage") from err
        return check_record(rec, p, stage)

    def is_done(self, stage: str, inputs: dict, outputs: list[str] = ()) -> bool:
        """Whether ``stage`` ran with these inputs and its outputs exist and match their checksums.

        A record of other inputs is refused (``StageMismatch``) unless ``force``.
        """
        rec = self.record(stage)
        if rec is None:
            return False
        if rec["fingerprint"] != _fingerprint(inputs):
            if self.force:
                return False
            raise StageMismatch(f"{self._record_path(stage)}: stage {stage!r} was run with other inputs; "
                                f"use --force to redo it")
        if not all(self.path(o).exists() for o in outputs):
            return False
        bad = self.damaged(stage)
        if bad:
            _progress(f"{stage}: {', '.join(bad)} no longer match the checksums in {self._record_path(stage)}; "
                      f"redoing the stage")
            return False
        return True

    def damaged(self, stage: str) -> list[str]:
        """The files of ``stage``'s record that are missing or differ from their recorded checksum."""
        rec = self.record(stage) or {}
        return [rel for rel, digest in rec.get("outputs", {}).items()
                if not self.path(rel).is_file() or file_digest(self.path(rel)) != digest]

    def verified(self, stage: str, *parts) -> Path:
        """The path of an artifact of ``stage``, refused (naming it) if missing or not what the stage wrote."""
        path = self.require(stage, self.path(*parts))
        rel = str(Path(*parts))
        digest = (self.record(stage) or {}).get("outputs", {}).get(rel)
        if digest is not None and file_digest(path) != digest:
            raise ArtifactError(f"{path} does not match the checksum recorded in {self._record_path(stage)} "
                             f"(truncated or modified); rerun the {stage!r} stage (torchrl-a2 pipeline --out "
                             f"{self.root} redoes it)")
        return path

    def fresh(self, *parts) -> Path:
        """The directory of a stage about to run: emptied first under ``force`` (nothing of the old
        config is reused), else kept so an interrupted stage resumes from what it left."""
        self._claim()
        path = self.path(*parts)
        if self.force and path.exists():
            shutil.rmtree(path)
        path.mkdir(parents=True, exist_ok=True)
        for stale in path.rglob(".*.tmp"):  # left by a write a kill interrupted (atomic_write's temp files)
            stale.unlink()
        return path

    def mark_done(self, stage: str, inputs: dict, seconds: float, **info) -> None:
        """Records ``stage`` with its inputs' fingerprint and the checksum of every file in its folder."""
        self._claim()
        folder = STAGE_DIRS.get(stage)
        outputs = {}
        if folder is not None and self.path(folder).is_dir():
            for f in sorted(self.path(folder).rglob("*")):
                if f.is_file() and not any(part.startswith(".") for part in f.relative_to(self.root).parts):
                    outputs[str(f.relative_to(self.root))] = file_digest(f)
        atomic_write_json(self._record_path(stage), {"schema_version": SCHEMA_VERSION, "stage": stage,
                                                     "fingerprint": _fingerprint(inputs),
                                                     "inputs": inputs, "seconds": seconds, "outputs": outputs,
                                                     **({"beside": self.beside} if self.beside else {}), **info})

    def require(self, stage: str, path: Path) -> Path:
        if not path.exists():
            raise MissingStageOutput(f"{path} is missing: run the {stage!r} stage first "
                                    f"(torchrl-a2 {stage} --out {self.root}, or torchrl-a2 pipeline --out {self.root})")
        return path


def _progress(msg: str) -> None:
    print(f"[torchrl-a2] {msg}", flush=True)


# --- stages ---------------------------------------------------------------------------------
def _stage(run: Run, stage: str, inputs: dict, outputs: list[str], work) -> Path:
    """Skips ``stage`` when its record and outputs are intact, else runs ``work(folder) -> info`` in
    its (kept or, under ``force``, emptied) folder and records it; returns its first output."""
    out = run.path(outputs[0])
    if run.is_done(stage, inputs, outputs):
        legacy = "schema_version" not in run.record(stage)
        _progress(f"{stage}: up to date ({out}" + ("; recorded by a release before schema 2, read as it is)"
                                                   if legacy else ")"))
        return out
    t = time.perf_counter()
    info = work(run.fresh(STAGE_DIRS[stage]))
    run.mark_done(stage, inputs, time.perf_counter() - t, **(info or {}))
    return out


def stage_train(run: Run, logger="csv", progress=True, device=None) -> Path:
    from torchrl_a2.training.recipes import train_dobnet

    config = apply_run_seed(run.config)
    inputs = {"net": config.get("net"), "train": config.get("train"), "platform": config.get("platform")}
    if config.get("seed", 0):
        inputs["seed"] = config["seed"]  # the initial weights' seed (seed 0 keeps older records valid)

    def work(folder):
        _, metrics = train_dobnet(config, folder, logger=logger, progress=progress, resume=True, device=device)
        return {"evaluation": metrics["evaluation"], "device": str(device or "cpu")}
    return _stage(run, "train", inputs, ["train/dobnet.pt"], work)


def stage_quantize(run: Run, checkpoint: Path, logger="csv", progress=True, device=None) -> Path:
    from torchrl_a2.training.quantize import quantize_dobnet

    config = apply_run_seed(run.config)
    inputs = {"quantize": config.get("quantize"), "platform": config.get("platform"),
              "checkpoint": _file_digest(checkpoint)}

    def work(folder):
        return {"metrics": quantize_dobnet(checkpoint, folder, config, logger=logger, progress=progress, device=device),
                "device": str(device or "cpu")}
    return _stage(run, "quantize", inputs, ["quantize/quantized_dobnet.pt"], work)


#: The shape of a preset's per-axis Moore machine network (``"machine_net"``; the rest of the
#: section is :class:`~torchrl_a2.training.AxisImitationConfig`).
MACHINE_NET_SHAPE = {"state_units": 8, "observation_digits": 8, "action_digits": 3}


def machine_net_plan(config: dict) -> tuple[dict, object]:
    """``(shape, AxisImitationConfig)`` of a run config's ``"machine_net"`` section (refused by name)."""
    from torchrl_a2.training import AxisImitationConfig

    section = dict(config.get("machine_net") or {})
    shape = {k: section.pop(k, v) for k, v in MACHINE_NET_SHAPE.items()}
    for k, v in shape.items():
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"machine_net.{k} must be a positive int, got {v!r}")
    try:
        return shape, AxisImitationConfig(**section)
    except TypeError as err:
        raise ValueError(f"machine_net: {err} (its options: {sorted(MACHINE_NET_SHAPE)} and AxisImitationConfig's)") \
            from None


def stage_machine_net(run: Run, dobnet: Path, logger="csv", progress=True, device=None) -> Path:
    """A per-axis Moore machine network trained to imitate the run's DOB-net (``"machine_net"``):
    the net whose machine a preset's run explains, since its codes are its own."""
    from torchrl_a2.core.checkpoint import load
    from torchrl_a2.envs import PlatformConfig
    from torchrl_a2.modules import AxisMooreNet, AxisMooreNetConfig, save_axis_machine
    from torchrl_a2.training import fit_axis_observation_quantizer, imitate_axis_machine

    config = apply_run_seed(run.config)
    shape, recipe = machine_net_plan(config)
    inputs = {"machine_net": config.get("machine_net"), "platform": config.get("platform"),
              "dobnet": _file_digest(dobnet)}

    def work(folder):
        import torch

        teacher, platform = load(dobnet), PlatformConfig.from_dict(config.get("platform", {}))
        oq = fit_axis_observation_quantizer(teacher, code_width=shape["observation_digits"], platform=platform)
        with torch.random.fork_rng():
            torch.manual_seed(recipe.seed)
            net = AxisMooreNet(oq, AxisMooreNetConfig(state_units=shape["state_units"],
                                                      action_digits=shape["action_digits"]))
        best = imitate_axis_machine(net, teacher, folder, recipe, platform=platform, logger=logger, progress=progress,
                                    device=device)
        validation = {k: v for k, v in best.items() if k != "history"}
        save_axis_machine(folder / "axis_machine.pt", net.cpu(), metrics={"validation": validation})
        return {"validation": validation, "device": str(device or "cpu")}
    return _stage(run, "machine_net", inputs, ["machine_net/axis_machine.pt"], work)


def stage_evaluate(run: Run, dobnet: Path, quantized: Path, progress=True, device=None,
                   axis_machine: Path | None = None) -> Path:
    from torchrl_a2.evaluation.comparison import compare_policies

    cfg = run.config.get("evaluate", {})
    inputs = {"evaluate": cfg, "platform": run.config.get("platform"), "dobnet": _file_digest(dobnet),
              "quantized": _file_digest(quantized)}
    if axis_machine is not None:
        inputs["axis_machine"] = _file_digest(axis_machine)

    def work(folder):
        compare_policies(folder, dobnet, quantized, cfg, run.config.get("platform", {}), progress=progress, device=device,
                         axis_machine_path=axis_machine)
        return {"device": str(device or "cpu")}
    return _stage(run, "evaluate", inputs, ["evaluation/metrics.json", "evaluation/episodes.pt"], work)


def _is_per_axis_net(path: Path) -> bool:
    return checkpoint_kind(path) in ("axis_moore_net", "hybrid_moore_net")


def stage_extract(run: Run, quantized: Path, progress=True, device=None) -> Path:
    """The machine of ``quantized``: a quantized DOB-net or a per-axis (hybrid) Moore machine network."""
    cfg = apply_run_seed(run.config).get("extract", {})
    inputs = {"extract": cfg, "platform": run.config.get("platform"), "quantized": _file_digest(quantized)}
    from torchrl_a2.explain.extraction import extract_machine

    axis = _is_per_axis_net(quantized)  # a small net, extracted on the CPU

    def work(folder):
        summary = extract_machine(quantized, folder, cfg, run.config.get("platform", {}), progress=progress,
                                  device=device)
        return {"summary": summary, "device": "cpu" if axis else str(device or "cpu")}
    return _stage(run, "extract", inputs, ["machine/summary.json", "machine/kmmn.json"], work)


def stage_hybrid(run: Run, dobnet: Path, progress=True, device=None, machine_net: Path | None = None) -> Path:
    """The hybrid controller: driven by the extract stage's machine where ``machine_net`` is a hybrid
    Moore machine network, else read off the DOB-net with fitted guards."""
    if machine_net is not None and checkpoint_kind(machine_net) == "hybrid_moore_net":
        return _stage_machine_hybrid(run, machine_net)
    from torchrl_a2.explain.fitted_hybrid import run_hybrid

    cfg = apply_run_seed(run.config).get("hybrid", {})
    # The summary copies the evaluation's rows for its comparison: a new evaluation redoes the stage.
    evaluation = run.verified("evaluate", "evaluation", "metrics.json")
    inputs = {"hybrid": cfg, "platform": run.config.get("platform"), "evaluate": run.config.get("evaluate", {}),
              "dobnet": _file_digest(dobnet), "evaluation": _file_digest(evaluation)}

    def work(folder):
        metrics = read_json(evaluation, "evaluation metrics")
        summary = run_hybrid(dobnet, folder, cfg, run.config.get("platform", {}), run.config.get("evaluate", {}),
                             metrics, progress=progress, device=device)
        return {"regulation_error": summary["regulation_error"], "reward": summary["reward"],
                "device": str(device or "cpu")}
    return _stage(run, "hybrid", inputs, ["hybrid/summary.json", "hybrid/controller.pt"], work)


def _stage_machine_hybrid(run: Run, machine_net: Path) -> Path:
    from torchrl_a2.explain.hybrid import run_machine_hybrid

    evaluation = run.verified("evaluate", "evaluation", "metrics.json")
    machine = run.verified("extract", "machine", "reduced.json")
    inputs = {"platform": run.config.get("platform"), "evaluate": run.config.get("evaluate", {}),
              "machine_net": _file_digest(machine_net), "evaluation": _file_digest(evaluation),
              "machine": _file_digest(machine)}

    def work(folder):
        summary = run_machine_hybrid(machine_net, machine.parent, folder, run.config.get("evaluate", {}),
                                     run.config.get("platform", {}), read_json(evaluation, "evaluation metrics"))
        return {"regulation_error": summary["regulation_error"], "reward": summary["reward"], "device": "cpu"}
    return _stage(run, "hybrid", inputs, ["hybrid/summary.json"], work)


def stage_report(run: Run) -> Path:
    from torchrl_a2.report import build_report

    # Every artifact the report reads, checked against the checksums its stage recorded.
    for stage, parts in (("evaluate", ("evaluation", "metrics.json")), ("evaluate", ("evaluation", "episodes.pt")),
                         ("extract", ("machine", "summary.json"))):
        run.verified(stage, *parts)
    for name in ("synchronisation.pt", "reduced.json"):  # reduced.json: the y and z axes of a per-axis machine
        if run.path("machine", name).exists():
            run.verified("extract", "machine", name)
    for name in ("summary.json", "modes.pt"):
        if run.path("hybrid", name).exists():
            run.verified("hybrid", "hybrid", name)
    t = time.perf_counter()
    path = build_report(run.root)
    run.mark_done("report", {"time": time.time()}, time.perf_counter() - t)
    return path


def _shipped(name: str) -> Path:
    from torchrl_a2.core.pretrained import pretrained_path
    return pretrained_path(name)


def run_pipeline(out, config: dict | None = None, force: bool = False, logger="csv", progress=True,
                 device=None, jobs: int | None = None) -> Path:
    """Runs every stage the config asks for, on ``device`` (``cpu``, ``auto``, ``cuda[:N]``; each
    stage's record names the device it ran on); returns the path of ``report.md``.

    ``jobs`` (default 2 on 2 cores or more, else 1) is how many stages run at once: two stages that
    need only what earlier stages wrote (``quantize`` and ``machine_net``, ``evaluate`` and
    ``extract``) run side by side, one in a child process (:mod:`~torchrl_a2.pipeline.beside`);
    their outputs are the same bit for bit as one after the other.

    ``config["source"] == "shipped"`` (the default) starts from the shipped checkpoints, and explains
    the shipped net that ``config["explain"]`` names (:func:`default_config`'s ``hybrid_machine``, the
    hybrid Moore machine network whose machine switches the hybrid controller; ``axis_machine``;
    ``quantized``, also when the key is absent; or ``coarse``); any other config trains the DOB-net
    (``train``) and quantizes it (``quantize``) first. The config and ``jobs`` are checked before
    anything is written.
    """
    if jobs is not None and (isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1):
        raise ValueError(f"jobs must be None (as many as the cores allow, up to 2) or an int >= 1, got {jobs!r}")
    config = config if config is not None else default_config()
    validate_config(config)
    device = resolve_device(device)
    with Run(out, config, force=force) as run:
        return _run_stages(run, config, logger, progress, device, jobs)


def _beside(run: Run, here, there, jobs, device, names: tuple[str, str]):
    """``(here(), there())``, the stages ``names``, side by side where ``jobs`` allows
    (:func:`~torchrl_a2.pipeline.beside.run_beside`); each one's record names the other ("beside"),
    since its seconds were shared with it."""
    from torchrl_a2.pipeline.beside import run_beside, runs_beside

    run._claim()  # config.json written once, here, before the child exists
    if not runs_beside(jobs, device):
        return here(), there()

    def noting(other, call):
        run.beside = other
        try:
            return call()
        finally:
            run.beside = None

    def in_child():
        # the lock ends with the parent alone; the child dies with it, so it cannot write into a
        # directory that another run has taken since
        DirectoryLock.drop_inherited()
        return noting(names[0], there)
    return run_beside(partial(noting, names[1], here), in_child, jobs=jobs, device=device,
                      name=f"the {names[1]!r} stage")


def _run_stages(run: Run, config: dict, logger, progress, device, jobs=None) -> Path:
    """:func:`run_pipeline`'s stages over the (locked) ``run``; the path of ``report.md``."""
    t0 = time.perf_counter()
    axis_machine = None
    if config.get("source") == "shipped":
        dobnet, explained = _shipped("dobnet"), _shipped(config.get("explain", "quantized"))
        quantized = explained
        if config.get("explain") in ("axis_machine", "hybrid_machine"):  # beside the near-lossless quantized net
            axis_machine, quantized = explained, _shipped("quantized")
    else:
        dobnet = stage_train(run, logger, progress, device)
        quantize = partial(stage_quantize, run, dobnet, logger, progress, device)
        if config.get("machine_net"):  # a machine network imitating the DOB-net is what the run explains
            quantized, axis_machine = _beside(run, quantize, partial(stage_machine_net, run, dobnet, logger, progress,
                                                                     device), jobs, device, ("quantize", "machine_net"))
            explained = axis_machine
        else:
            quantized = explained = quantize()
    _beside(run, partial(stage_evaluate, run, dobnet, quantized, progress, device, axis_machine=axis_machine),
            partial(stage_extract, run, explained, progress, device), jobs, device, ("evaluate", "extract"))
    from torchrl_a2.explain.fitted_hybrid import HybridConfig
    if HybridConfig.from_dict(config.get("hybrid")).enabled:
        stage_hybrid(run, dobnet, progress, device, machine_net=axis_machine)
    elif run.record("hybrid") is not None:  # left by a config that ran it (replaced under --force)
        shutil.rmtree(run.path("hybrid"), ignore_errors=True)
        run._record_path("hybrid").unlink()
    report = stage_report(run)
    _progress(f"done in {time.perf_counter() - t0:.0f} s: {report}")
    return report


def rebuild_report(run_dir) -> Path:
    """``report.md`` of an existing run directory, drawn again from its (checksum-verified) artifacts."""
    root = Path(run_dir)
    check_run_directory(root)
    config = read_run_config(root) if root.is_dir() else None
    if config is None:
        raise MissingArtifact(f"{root} is not a torchrl-a2 run directory (no config.json)")
    with Run(root, config) as run:
        return stage_report(run)


def run_stage(stage: str, config: dict, out, checkpoint=None, force: bool = False, logger="csv",
              progress: bool = True, device=None) -> Path:
    """The ``quantize``, ``extract`` or ``hybrid`` stage alone over the run directory ``out``, from
    ``checkpoint`` (a path or a shipped name, e.g. ``coarse``; default: the shipped DOB-net, or for
    ``extract`` the shipped quantized net);
    returns the stage's main output. ``hybrid`` runs the evaluation stage first where it has not run
    (its comparison reads it), with the shipped quantized net beside the DOB-net.

    A wrong checkpoint or option is refused before the run directory is touched.
    """
    if stage not in ("quantize", "extract", "hybrid"):
        raise ValueError(f"unknown stage {stage!r}; run_stage runs 'quantize', 'extract' or 'hybrid'")
    kind, default = {"quantize": ("dobnet", "dobnet"),
                     "extract": (("quantized_dobnet", "axis_moore_net", "hybrid_moore_net"), "quantized"),
                     "hybrid": ("dobnet", "dobnet")}[stage]
    from torchrl_a2.core.pretrained import PRETRAINED

    if not checkpoint or (checkpoint in PRETRAINED and not Path(checkpoint).exists()):  # a file of that name wins
        checkpoint = _shipped(checkpoint or default)
    checkpoint = Path(checkpoint)
    kinds = kind if isinstance(kind, tuple) else (kind,)
    found = checkpoint_kind(checkpoint)
    if found not in kinds:
        raise CheckpointError(f"{checkpoint} holds a {found!r} checkpoint, expected "
                              + " or ".join(repr(k) for k in kinds))
    device = resolve_device(device)
    if stage == "quantize":
        from torchrl_a2.training.quantize import resolve_quantize_config
        resolve_quantize_config(apply_run_seed(config))
    elif stage == "extract":
        from torchrl_a2.explain.extraction import ExtractConfig
        ExtractConfig.from_dict(apply_run_seed(config).get("extract", {}))
    else:
        validate_config({**config, "source": "shipped"})
    with Run(out, config, force=force) as run:
        return _one_stage(stage, run, checkpoint, logger, progress, device)


def _one_stage(stage: str, run: Run, checkpoint: Path, logger, progress, device) -> Path:
    """:func:`run_stage`'s work over the (locked) ``run``: ``stage``'s main output."""
    if stage == "quantize":
        return stage_quantize(run, checkpoint, logger, progress, device)
    if stage == "extract":
        return stage_extract(run, checkpoint, progress, device)
    # The comparison's quantized net: the run's own where it quantized one, else the shipped one.
    quantized = (run.verified("quantize", "quantize", "quantized_dobnet.pt") if run.record("quantize")
                 else _shipped("quantized"))
    stage_evaluate(run, checkpoint, quantized, progress, device)
    return stage_hybrid(run, checkpoint, progress, device)
