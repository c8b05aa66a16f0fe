"""Sweeps: a grid of pipeline configurations run as Ray tasks, one run directory each.

A sweep file names a base config and a grid of options to vary::

    {"name": "extraction seeds",
     "base": {"preset": "quick"},                   # or a whole run config; omitted: the shipped nets
     "grid": {"extract.seed": [30000, 31000], "seed": [0, 1]}}

Every combination of the grid is one configuration (dotted keys set nested options). Each runs
:func:`~torchrl_a2.pipeline.run_pipeline` as a Ray task in ``OUT/runs/<index>``, with the resumable
stages of any run: a task whose worker is lost is retried and resumes where it stopped, and a
sweep started again skips the finished stages. The combined table (``summary.json``,
``summary.md``) and plot (``summary.png``) are written when every task is done.
"""
from __future__ import annotations

import copy
import itertools
import json
import math
import re
import time
from pathlib import Path

from torchrl_a2.core.artifacts import atomic_write_json, atomic_write_text, read_json
from torchrl_a2.errors import MissingArtifact, SweepConfigError

__all__ = ["expand_sweep", "run_sweep", "load_sweep", "run_configuration", "require_ray", "MAX_SWEEP_CONFIGURATIONS",
           "SweepConfigError", "check_sweep_directory", "SWEEP_ENTRIES"]


def require_ray():
    """The ``ray`` module, or an ImportError naming the extra to install."""
    try:
        import ray
    except ImportError as err:
        raise ImportError("torchrl-a2 sweep runs on Ray, which is not installed: "
                          "pip install 'torchrl-a2[distributed]'") from err
    return ray


#: The most configurations a sweep may have: a larger grid is refused before it is expanded.
MAX_SWEEP_CONFIGURATIONS = 1000
# The top-level options of a run config (see torchrl_a2.pipeline); sections whose options the pipeline
# itself refuses by name when unknown, so a grid may set one of theirs the base config leaves out.
_RUN_OPTIONS = ("name", "description", "seed", "source", "explain", "platform", "net", "train", "quantize",
                "extract", "evaluate", "hybrid")
_CHECKED_SECTIONS = ("extract", "quantize", "hybrid", "platform")
_OPTION_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*\Z")


def load_sweep(path) -> dict:
    """A sweep file (JSON), checked by :func:`expand_sweep` before it is returned: refused
    (:class:`~torchrl_a2.errors.SweepConfigError` naming the file and the key) when malformed."""
    path = Path(path)
    if not path.is_file():
        raise MissingArtifact(f"sweep file not found: {path}")
    try:
        sweep = json.loads(path.read_text())
    except (ValueError, RecursionError, OSError) as err:  # not JSON, not text, nested too deeply
        raise SweepConfigError(f"sweep file {path} is not valid JSON: {err}") from err
    try:
        expand_sweep(sweep)
    except SweepConfigError as err:
        raise SweepConfigError(f"sweep file {path}: {err}") from err
    return sweep


def _check_sweep_keys(sweep) -> None:
    """The sweep's own keys: an object with a non-empty ``grid`` object, a string ``name``, an object ``base``."""
    if not isinstance(sweep, dict) or not isinstance(sweep.get("grid"), dict) or not sweep["grid"]:
        raise SweepConfigError("a sweep needs a 'grid': an object mapping option names (e.g. 'extract.seed') to lists")
    unknown = set(sweep) - {"name", "base", "grid"}
    if unknown:
        raise SweepConfigError(f"unknown sweep key(s) {sorted(map(str, unknown))}; known: ['base', 'grid', 'name']")
    if not isinstance(sweep.get("name", ""), str):
        raise SweepConfigError(f"sweep 'name' must be a string, got {sweep['name']!r}"[:200])
    base = sweep.get("base")
    if base is not None and not isinstance(base, dict):
        raise SweepConfigError(f"sweep 'base' must be an object (a run config, or {{\"preset\": name}}), "
                               f"got {type(base).__name__}")
    if base is not None and not isinstance(base.get("preset", ""), (str, type(None))):
        raise SweepConfigError(f"sweep 'base.preset' must be a preset name, got {base['preset']!r}"[:200])


def _check_grid(grid: dict, base: dict) -> None:
    """Every grid option a dotted name of an option the run config knows, with a non-empty list of
    values; the number of configurations at most :data:`MAX_SWEEP_CONFIGURATIONS` (counted, not expanded)."""
    for key, values in grid.items():
        _check_option(key, base)
        if not isinstance(values, list) or not values:
            raise SweepConfigError(f"sweep grid option {key!r} must be a non-empty list, got {values!r}"[:200])
    total = math.prod(len(v) for v in grid.values())
    if total > MAX_SWEEP_CONFIGURATIONS:
        raise SweepConfigError(f"the sweep grid has {total} configurations, more than the "
                               f"{MAX_SWEEP_CONFIGURATIONS} a sweep may run; split it into smaller sweeps")


def _check_option(key, base: dict) -> None:
    """A grid option: dotted identifiers naming an option of ``base`` (the resolved base config), or
    one of a section the pipeline checks by name."""
    if not isinstance(key, str) or not _OPTION_NAME.match(key):
        raise SweepConfigError(f"sweep grid option {key!r} is not a dotted option name (e.g. 'extract.seed')"[:200])
    *path, last = key.split(".")
    if (path[0] if path else last) not in set(_RUN_OPTIONS) | set(base):
        raise SweepConfigError(f"sweep grid option {key!r}: unknown run config option {(path or [last])[0]!r}; "
                               f"known: {sorted(set(_RUN_OPTIONS) | set(base))}")
    node = base
    for part in path:
        node = node.get(part, {}) if isinstance(node, dict) else None
        if not isinstance(node, dict):
            raise SweepConfigError(f"sweep grid option {key!r}: {part!r} is not a config section")
    if path and last not in node and path[0] not in _CHECKED_SECTIONS:
        raise SweepConfigError(f"sweep grid option {key!r}: the base config has no option {last!r} in "
                               f"{'.'.join(path)!r} (known: {sorted(node)}); set it in 'base' to sweep it")


def _base_config(base: dict | None) -> dict:
    from torchrl_a2.pipeline import default_config, load_config

    base = dict(base or {})
    preset = base.pop("preset", None)
    try:
        config = load_config(preset) if preset else default_config()
    except ValueError as err:  # an unknown preset
        raise SweepConfigError(f"sweep 'base.preset': {err}") from err
    return _merge(config, base)


def _merge(config: dict, update: dict) -> dict:
    out = copy.deepcopy(config)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _set(config: dict, dotted: str, value) -> None:
    *path, last = dotted.split(".")
    node = config
    for part in path:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise SweepConfigError(f"sweep grid option {dotted!r}: {part!r} is not a config section")
    node[last] = value


def expand_sweep(sweep: dict) -> list[tuple[dict, dict]]:
    """Every configuration of the grid, in order: ``[(its grid values, its run config), ...]``.

    The sweep is checked before it is expanded (:class:`~torchrl_a2.errors.SweepConfigError`): its keys,
    each grid option (a dotted name of an option of the base config, or of a section the pipeline
    checks by name: extract, quantize, hybrid, platform), and the number of configurations (at most
    :data:`MAX_SWEEP_CONFIGURATIONS`). Each configuration is then checked
    (:func:`~torchrl_a2.pipeline.validate_config`) before any runs.

    Examples:
        >>> runs = expand_sweep({"grid": {"extract.seed": [1, 2], "seed": [0, 3]}})
        >>> [values for values, _ in runs]
        [{'extract.seed': 1, 'seed': 0}, {'extract.seed': 1, 'seed': 3}, {'extract.seed': 2, 'seed': 0}, {'extract.seed': 2, 'seed': 3}]
        >>> runs[1][1]["extract"]["seed"], runs[1][1]["seed"]
        (1, 3)
    """
    from torchrl_a2.pipeline import validate_config

    _check_sweep_keys(sweep)
    base = _base_config(sweep.get("base"))
    _check_grid(sweep["grid"], base)
    keys = list(sweep["grid"])
    runs = []
    for combo in itertools.product(*(sweep["grid"][k] for k in keys)):
        values = dict(zip(keys, combo))
        config = copy.deepcopy(base)
        for key, value in values.items():
            _set(config, key, value)
        config["name"] = f"{sweep.get('name', 'sweep')} " + ", ".join(f"{k}={v}" for k, v in values.items())
        try:
            validate_config(config)
        except (ValueError, TypeError, KeyError, AttributeError) as err:  # a grid value the config refuses
            raise SweepConfigError(f"sweep configuration {values}: {err}"[:2000]) from err
        runs.append((values, config))
    return runs


def run_configuration(config: dict, run_dir: str) -> dict:
    """One configuration's pipeline (one thread, one stage at a time), and the numbers the sweep's table shows."""
    import torch

    from torchrl_a2.pipeline import run_pipeline

    torch.set_num_threads(1)
    t = time.perf_counter()
    # jobs=1: each CPU already runs a configuration of its own, and a Ray worker's threads make
    # forking it unsafe
    run_pipeline(run_dir, config, logger=None, progress=False, jobs=1)
    root = Path(run_dir)
    metrics = _versioned(root / "evaluation" / "metrics.json", "evaluation metrics")
    row = {"seconds": time.perf_counter() - t,
           "R": {name: p["regulation_error"]["mean"] for name, p in metrics["policies"].items()},
           "reward": {name: p["reward"]["mean"] for name, p in metrics["policies"].items()}}
    machine = root / "machine" / "summary.json"
    if machine.exists():
        s = _versioned(machine, "machine summary")
        row["machine"] = {"reduced_states": s["sizes"]["reduced_states"],
                          "state_lower_bound": s["sizes"]["state_lower_bound"],
                          "key_states": len(s["key"]["states"]),
                          "action_agreement": s.get("machine_policy", {}).get("action_agreement")}
    hybrid = root / "hybrid" / "summary.json"
    if hybrid.exists():
        h = _versioned(hybrid, "hybrid summary")
        row["R"]["hybrid"], row["reward"]["hybrid"] = h["regulation_error"]["mean"], h["reward"]["mean"]
    return row


def _versioned(path: Path, what: str) -> dict:
    """A run's JSON artifact, its ``schema_version`` checked (a newer release's refused by name)."""
    from torchrl_a2.core.artifacts import check_schema
    from torchrl_a2.errors import ArtifactError

    obj = read_json(path, what)
    if not isinstance(obj, dict):
        raise ArtifactError(f"{path}: the {what} must be a JSON object, got a {type(obj).__name__}")
    check_schema(obj, path, what)
    return obj


def run_sweep(sweep: dict, out, address: str | None = None, num_cpus: int | None = None,
              max_retries: int = 2, progress: bool = True) -> Path:
    """Runs every configuration of ``sweep`` as a Ray task (one CPU each); returns ``summary.json``.

    ``address`` connects to a running Ray cluster (``"auto"``, ``"ray://host:10001"``); by default a
    local one starts with ``num_cpus`` CPUs (all of this machine's). A lost task is retried up to
    ``max_retries`` times and resumes from its run directory.
    """
    runs = expand_sweep(sweep)  # every configuration checked before anything starts
    out = Path(out)
    check_sweep_directory(out, sweep)  # a file, a directory of something else, another sweep: refused
    ray = require_ray()
    out.mkdir(parents=True, exist_ok=True)
    from torchrl_a2.core.artifacts import DirectoryLock
    lock = DirectoryLock(out).acquire()  # one sweep at a time in a directory (the second refused at once)
    try:
        check_sweep_directory(out, sweep)  # again under the lock
        atomic_write_json(out / "sweep.json", sweep)
        return _run_sweep(ray, sweep, runs, out, address, num_cpus, max_retries, progress)
    finally:
        lock.release()


#: What a sweep directory holds (besides dot files): anything else is not a sweep's, and refused.
SWEEP_ENTRIES = frozenset({"sweep.json", "runs", "summary.md", "summary.json", "summary.png"})


def check_sweep_directory(out, sweep: dict) -> None:
    """Refuses (:class:`~torchrl_a2.errors.RunDirectoryError`, naming the problem) a sweep
    directory ``out`` that is an existing file, a directory holding anything but a sweep's entries
    (:data:`SWEEP_ENTRIES`), a symlink among them that leads out of it, or a sweep of another
    ``sweep.json`` (naming the difference); a new or empty directory, or the same sweep's (which
    resumes), passes. Writes nothing."""
    from torchrl_a2.errors import RunDirectoryError
    from torchrl_a2.pipeline import check_output_directory, config_difference

    out = Path(out)
    check_output_directory(out, "sweep", SWEEP_ENTRIES.__contains__)
    path = out / "sweep.json"
    if not path.is_file():
        return
    try:
        old = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as err:
        raise RunDirectoryError(f"{path} is not valid JSON ({err}): the sweep directory is damaged; choose another "
                                f"--out") from err
    if json.loads(json.dumps(old, default=str)) != json.loads(json.dumps(sweep, default=str)):
        diff = (config_difference(old, sweep).replace("the run directory", "the sweep directory")
                .replace("this run", "this sweep") if isinstance(old, dict) else f"a JSON {type(old).__name__}")
        raise RunDirectoryError(f"--out {out} holds another sweep ({path}: {diff}); choose another --out, or rerun "
                                f"that sweep to resume it")


def _run_sweep(ray, sweep: dict, runs: list, out: Path, address, num_cpus, max_retries, progress) -> Path:
    """:func:`run_sweep`'s work over the (locked, checked) sweep directory ``out``."""
    from tqdm.auto import tqdm

    started_here = not ray.is_initialized()
    if started_here:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1, max_retries=max_retries)(run_configuration)
        t = time.perf_counter()
        pending = {task.remote(config, str(out / "runs" / f"{i:03d}")): i for i, (_, config) in enumerate(runs)}
        rows: dict[int, dict] = {}
        with tqdm(total=len(runs), desc="sweep", disable=not progress) as bar:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                i = pending.pop(done[0])
                rows[i] = {"run": f"runs/{i:03d}", "values": runs[i][0], **ray.get(done[0])}
                bar.update()
        wall = time.perf_counter() - t
    finally:
        if started_here:
            ray.shutdown()
    table = [rows[i] for i in range(len(runs))]
    summary = {"name": sweep.get("name", "sweep"), "configurations": len(runs), "wall_s": wall,
               "task_s": sum(r["seconds"] for r in table), "runs": table}
    atomic_write_text(out / "summary.md", sweep_table(table) + "\n")
    sweep_figure(table, out / "summary.png")
    return atomic_write_json(out / "summary.json", summary)


def sweep_table(rows: list[dict]) -> str:
    """Markdown: one row per configuration, its grid values and each policy's mean R."""
    policies = list(dict.fromkeys(name for r in rows for name in r["R"]))
    keys = list(dict.fromkeys(k for r in rows for k in r["values"]))
    head = "| run | " + " | ".join(keys) + " | " + " | ".join(f"R {p}" for p in policies) + " | states | seconds |"
    lines = [head, "| --- |" + " --- |" * len(keys) + " ---: |" * (len(policies) + 2)]
    for r in rows:
        states = r.get("machine", {}).get("reduced_states", "-")
        lines.append(f"| {r['run']} | " + " | ".join(str(r["values"][k]) for k in keys) + " | "
                     + " | ".join(f"{r['R'][p]:.3f}" if p in r["R"] else "-" for p in policies)
                     + f" | {states} | {r['seconds']:.0f} |")
    return "\n".join(lines)


def sweep_figure(rows: list[dict], path=None, *, ax=None):
    """Mean R of each policy per configuration (one marker per policy)."""
    from torchrl_a2.report.figures import _new_axes, _save

    fig, ax = _new_axes(ax, (max(5.0, 0.9 * len(rows) + 2), 3.4))
    policies = list(dict.fromkeys(name for r in rows for name in r["R"]))
    for k, name in enumerate(policies):
        ax.scatter(range(len(rows)), [r["R"].get(name, float("nan")) for r in rows], label=name, s=18,
                   marker="os^vD<>p*h"[k % 10])
    ax.set_xticks(range(len(rows)), [", ".join(f"{v}" for v in r["values"].values()) for r in rows], rotation=30,
                  ha="right", fontsize=7)
    ax.set_ylabel("mean R")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6)
    return _save(fig, path)
