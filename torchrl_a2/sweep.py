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
import time
from pathlib import Path

from torchrl_a2.artifacts import atomic_write_json, atomic_write_text, read_json

__all__ = ["expand_sweep", "run_sweep", "load_sweep", "run_configuration", "require_ray"]


def require_ray():
    """The ``ray`` module, or an ImportError naming the extra to install."""
    try:
        import ray
    except ImportError as err:
        raise ImportError("torchrl-a2 sweep runs on Ray, which is not installed: "
                          "pip install 'torchrl-a2[distributed]'") from err
    return ray


def load_sweep(path) -> dict:
    """A sweep file (JSON), checked: ``grid`` maps option names to non-empty lists."""
    sweep = read_json(path, "sweep file")
    expand_sweep(sweep)
    return sweep


def _base_config(base: dict | None) -> dict:
    from torchrl_a2.pipeline import default_config, load_config

    base = dict(base or {})
    preset = base.pop("preset", None)
    config = load_config(preset) if preset else default_config()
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
            raise ValueError(f"sweep grid option {dotted!r}: {part!r} is not a config section")
    node[last] = value


def expand_sweep(sweep: dict) -> list[tuple[dict, dict]]:
    """Every configuration of the grid, in order: ``[(its grid values, its run config), ...]``.

    Each configuration is checked (:func:`~torchrl_a2.pipeline.validate_config`) before any runs.

    Examples:
        >>> runs = expand_sweep({"grid": {"extract.seed": [1, 2], "seed": [0, 3]}})
        >>> [values for values, _ in runs]
        [{'extract.seed': 1, 'seed': 0}, {'extract.seed': 1, 'seed': 3}, {'extract.seed': 2, 'seed': 0}, {'extract.seed': 2, 'seed': 3}]
        >>> runs[1][1]["extract"]["seed"], runs[1][1]["seed"]
        (1, 3)
    """
    from torchrl_a2.pipeline import validate_config

    if not isinstance(sweep, dict) or not isinstance(sweep.get("grid"), dict) or not sweep["grid"]:
        raise ValueError("a sweep needs a 'grid': an object mapping option names (e.g. 'extract.seed') to lists")
    unknown = set(sweep) - {"name", "base", "grid"}
    if unknown:
        raise ValueError(f"unknown sweep key(s) {sorted(unknown)}; known: ['base', 'grid', 'name']")
    for key, values in sweep["grid"].items():
        if not isinstance(values, list) or not values:
            raise ValueError(f"sweep grid option {key!r} must be a non-empty list, got {values!r}")
    base = _base_config(sweep.get("base"))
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
        except ValueError as err:
            raise ValueError(f"sweep configuration {values}: {err}") from err
        runs.append((values, config))
    return runs


def run_configuration(config: dict, run_dir: str) -> dict:
    """One configuration's pipeline (one thread), and the numbers the sweep's table shows."""
    import torch

    from torchrl_a2.pipeline import run_pipeline

    torch.set_num_threads(1)
    t = time.perf_counter()
    run_pipeline(run_dir, config, logger=None, progress=False)
    root = Path(run_dir)
    metrics = read_json(root / "evaluation" / "metrics.json", "evaluation metrics")
    row = {"seconds": time.perf_counter() - t,
           "R": {name: p["regulation_error"]["mean"] for name, p in metrics["policies"].items()},
           "reward": {name: p["reward"]["mean"] for name, p in metrics["policies"].items()}}
    machine = root / "machine" / "summary.json"
    if machine.exists():
        s = read_json(machine, "machine summary")
        row["machine"] = {"reduced_states": s["sizes"]["reduced_states"],
                          "state_lower_bound": s["sizes"]["state_lower_bound"],
                          "key_states": len(s["key"]["states"]),
                          "action_agreement": s.get("machine_policy", {}).get("action_agreement")}
    hybrid = root / "hybrid" / "summary.json"
    if hybrid.exists():
        h = read_json(hybrid, "hybrid summary")
        row["R"]["hybrid"], row["reward"]["hybrid"] = h["regulation_error"]["mean"], h["reward"]["mean"]
    return row


def run_sweep(sweep: dict, out, address: str | None = None, num_cpus: int | None = None,
              max_retries: int = 2, progress: bool = True) -> Path:
    """Runs every configuration of ``sweep`` as a Ray task (one CPU each); returns ``summary.json``.

    ``address`` connects to a running Ray cluster (``"auto"``, ``"ray://host:10001"``); by default a
    local one starts with ``num_cpus`` CPUs (all of this machine's). A lost task is retried up to
    ``max_retries`` times and resumes from its run directory.
    """
    from tqdm.auto import tqdm

    runs = expand_sweep(sweep)  # every configuration checked before anything starts
    ray = require_ray()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "sweep.json", sweep)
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
