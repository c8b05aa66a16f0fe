"""The stages of a run over one run directory: train, quantize, evaluate, extract, report.

Every stage records what it was run with in ``stages/<stage>.json`` (written last, atomically):
a stage whose record matches the current config and whose artifacts exist is skipped; one whose
record differs is refused unless ``force`` (a run directory never silently mixes two configs);
an interrupted stage has no record and runs again (training stages resume from their state files).
"""
from __future__ import annotations

import hashlib
import json
import shutil
import time
from pathlib import Path


from torchrl_a2.checkpoint import atomic_write_json, load_checkpoint

__all__ = ["Run", "StageMismatch", "load_config", "default_config", "run_pipeline", "run_cli_stage", "STAGES"]

STAGES = ("train", "quantize", "evaluate", "extract", "report")


class StageMismatch(ValueError):
    """A run directory holds another configuration's artifacts."""


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]


def _fingerprint(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def load_config(preset: str | None, config_file: str | None = None) -> dict:
    """A run config: the JSON file ``config_file`` if given, else the embedded ``preset``."""
    from torchrl_a2.presets import load_preset

    if config_file:
        path = Path(config_file)
        if not path.is_file():
            raise FileNotFoundError(f"config file not found: {path}")
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"config file {path} is not valid JSON: {err}") from err
    return load_preset(preset)


def default_config() -> dict:
    """The embedded default of ``torchrl-a2 pipeline``: the paper preset's counts, shipped nets."""
    from torchrl_a2.presets import load_preset

    config = load_preset("paper")
    config["name"] = "shipped"
    config["description"] = "Evaluation, extraction and report of the shipped DOB-net and quantized DOB-net."
    config["source"] = "shipped"
    return config


class Run:
    """A run directory: its resolved config, stage records and artifact paths.

    Examples:
        >>> import tempfile
        >>> run = Run(tempfile.mkdtemp(), {"name": "demo"})
        >>> run.is_done("evaluate", {"episodes": 10})
        False
    """

    def __init__(self, root, config: dict, force: bool = False):
        self.root, self.config, self.force = Path(root), config, force
        self.root.mkdir(parents=True, exist_ok=True)
        path = self.root / "config.json"
        if path.exists():
            try:
                old = json.loads(path.read_text())
            except json.JSONDecodeError:
                old = None
            if old is not None and _fingerprint(old) != _fingerprint(config) and not force:
                raise StageMismatch(
                    f"{self.root} holds a run with another config ({path}: name {old.get('name')!r}); "
                    f"use --force to replace its artifacts or choose another --out")
        atomic_write_json(path, config)

    def path(self, *parts) -> Path:
        return self.root.joinpath(*parts)

    def _record_path(self, stage: str) -> Path:
        return self.path("stages", f"{stage}.json")

    def record(self, stage: str) -> dict | None:
        p = self._record_path(stage)
        return json.loads(p.read_text()) if p.exists() else None

    def is_done(self, stage: str, inputs: dict, outputs: list[str] = ()) -> bool:
        """Whether ``stage`` ran with these inputs and its outputs exist; refuses a mismatch."""
        rec = self.record(stage)
        if rec is None:
            return False
        if rec["fingerprint"] != _fingerprint(inputs):
            if self.force:
                return False
            raise StageMismatch(f"{self._record_path(stage)}: stage {stage!r} was run with other inputs; "
                                f"use --force to redo it")
        return all(self.path(o).exists() for o in outputs)

    def fresh(self, *parts) -> Path:
        """The directory of a stage about to run: emptied first under ``force`` (nothing of the old
        config is reused), else kept so an interrupted stage resumes from what it left."""
        path = self.path(*parts)
        if self.force and path.exists():
            shutil.rmtree(path)
        path.mkdir(parents=True, exist_ok=True)
        return path

    def mark_done(self, stage: str, inputs: dict, seconds: float, **info) -> None:
        atomic_write_json(self._record_path(stage), {"stage": stage, "fingerprint": _fingerprint(inputs),
                                                     "inputs": inputs, "seconds": seconds, **info})

    def require(self, stage: str, path: Path) -> Path:
        if not path.exists():
            raise FileNotFoundError(f"{path} is missing: run the {stage!r} stage first "
                                    f"(torchrl-a2 {stage} --out {self.root}, or torchrl-a2 pipeline --out {self.root})")
        return path


def _progress(msg: str) -> None:
    print(f"[torchrl-a2] {msg}", flush=True)


# --- stages ---------------------------------------------------------------------------------
def stage_train(run: Run, logger="csv", progress=True) -> Path:
    from torchrl_a2.training.recipes import train_dobnet

    out = run.path("train", "dobnet.pt")
    inputs = {"net": run.config.get("net"), "train": run.config.get("train"), "platform": run.config.get("platform")}
    if run.is_done("train", inputs, ["train/dobnet.pt"]):
        _progress(f"train: up to date ({out})")
        return out
    t = time.perf_counter()
    _, metrics = train_dobnet(run.config, run.fresh("train"), logger=logger, progress=progress, resume=True)
    run.mark_done("train", inputs, time.perf_counter() - t, evaluation=metrics["evaluation"])
    return out


def stage_quantize(run: Run, checkpoint: Path, logger="csv", progress=True) -> Path:
    from torchrl_a2.training.quantize import quantize_dobnet

    out = run.path("quantize", "quantized_dobnet.pt")
    inputs = {"quantize": run.config.get("quantize"), "platform": run.config.get("platform"),
              "checkpoint": _file_digest(checkpoint)}
    if run.is_done("quantize", inputs, ["quantize/quantized_dobnet.pt"]):
        _progress(f"quantize: up to date ({out})")
        return out
    t = time.perf_counter()
    metrics = quantize_dobnet(checkpoint, run.fresh("quantize"), run.config, logger=logger, progress=progress)
    run.mark_done("quantize", inputs, time.perf_counter() - t, metrics=metrics)
    return out


def stage_evaluate(run: Run, dobnet: Path, quantized: Path, progress=True) -> Path:
    from torchrl_a2.report.evaluation import evaluate_run

    out = run.path("evaluation", "metrics.json")
    cfg = run.config.get("evaluate", {})
    inputs = {"evaluate": cfg, "platform": run.config.get("platform"), "dobnet": _file_digest(dobnet),
              "quantized": _file_digest(quantized)}
    if run.is_done("evaluate", inputs, ["evaluation/metrics.json", "evaluation/episodes.pt"]):
        _progress(f"evaluate: up to date ({out})")
        return out
    t = time.perf_counter()
    evaluate_run(run.fresh("evaluation"), dobnet, quantized, cfg, run.config.get("platform", {}), progress=progress)
    run.mark_done("evaluate", inputs, time.perf_counter() - t)
    return out


def stage_extract(run: Run, quantized: Path, progress=True) -> Path:
    from torchrl_a2.report.extraction import extract_machine

    out = run.path("machine", "summary.json")
    cfg = run.config.get("extract", {})
    inputs = {"extract": cfg, "platform": run.config.get("platform"), "quantized": _file_digest(quantized)}
    if run.is_done("extract", inputs, ["machine/summary.json", "machine/kmmn.json"]):
        _progress(f"extract: up to date ({out})")
        return out
    t = time.perf_counter()
    summary = extract_machine(quantized, run.fresh("machine"), cfg, run.config.get("platform", {}), progress=progress)
    run.mark_done("extract", inputs, time.perf_counter() - t, summary=summary)
    return out


def stage_report(run: Run) -> Path:
    from torchrl_a2.report import build_report

    run.require("evaluate", run.path("evaluation", "metrics.json"))
    run.require("extract", run.path("machine", "summary.json"))
    t = time.perf_counter()
    path = build_report(run.root)
    run.mark_done("report", {"time": time.time()}, time.perf_counter() - t)
    return path


def _shipped(name: str) -> Path:
    from torchrl_a2.pretrained import pretrained_path
    return pretrained_path(name)


def run_pipeline(out, config: dict | None = None, force: bool = False, logger="csv", progress=True) -> Path:
    """Runs every stage the config asks for; returns the path of ``report.md``.

    ``config["source"] == "shipped"`` (the default) starts from the shipped checkpoints; any other
    config trains the DOB-net (``train``) and quantizes it (``quantize``) first.
    """
    config = config if config is not None else default_config()
    run = Run(out, config, force=force)
    t0 = time.perf_counter()
    if config.get("source") == "shipped":
        dobnet, quantized = _shipped("dobnet"), _shipped("quantized")
    else:
        dobnet = stage_train(run, logger, progress)
        quantized = stage_quantize(run, dobnet, logger, progress)
    stage_evaluate(run, dobnet, quantized, progress)
    stage_extract(run, quantized, progress)
    report = stage_report(run)
    _progress(f"done in {time.perf_counter() - t0:.0f} s: {report}")
    return report


def run_cli_stage(stage: str, args, preset: dict | None) -> int:
    """Entry of the ``quantize``, ``extract``, ``report`` and ``pipeline`` commands."""
    logger = None if getattr(args, "logger", "csv") == "none" else getattr(args, "logger", "csv")
    progress = not getattr(args, "no_progress", False)
    if stage == "report":
        root = Path(args.run_dir)
        if not (root / "config.json").exists():
            raise FileNotFoundError(f"{root} is not a torchrl-a2 run directory (no config.json)")
        run = Run(root, json.loads((root / "config.json").read_text()))
        print(f"wrote {stage_report(run)}")
        return 0
    if stage == "pipeline":
        if args.config or args.preset:
            config = load_config(args.preset, args.config)
        else:
            config = default_config()
        run_pipeline(args.out, config, force=args.force, logger=logger, progress=progress)
        return 0
    config = dict(preset)
    config["source"] = "cli"
    run = Run(args.out, config, force=args.force)
    if stage == "quantize":
        checkpoint = Path(args.checkpoint) if args.checkpoint else _shipped("dobnet")
        load_checkpoint(checkpoint, "dobnet")  # refuse a wrong file before any work
        out = stage_quantize(run, checkpoint, logger, progress)
        print(f"wrote {out}")
        return 0
    if stage == "extract":
        checkpoint = Path(args.checkpoint) if args.checkpoint else _shipped("quantized")
        load_checkpoint(checkpoint, "quantized_dobnet")
        out = stage_extract(run, checkpoint, progress)
        print(json.dumps(json.loads(out.read_text()).get("sizes", {}), indent=2))
        return 0
    raise ValueError(f"unknown stage {stage!r}")
