"""Writes outside :class:`~torchrl_a2.pipeline.Run` and what the CLI says after a stage: ``train --out``,
``evaluate --json`` and ``sweep --out`` refuse paths they must not write; ``extract`` and ``pipeline``
print the extraction's warnings; the evaluation's metrics and the hybrid summary carry their schema."""
import json
import os
import shutil
import sys
from pathlib import Path

import pytest

import torchrl_a2.pipeline.stages as pipeline
from torchrl_a2.core.artifacts import SCHEMA_VERSION, file_digest
from torchrl_a2.pipeline.cli import main
from torchrl_a2.errors import RunDirectoryError

sys.path.insert(0, str(Path(__file__).parent))

TREE = "Not a finite-state explanation: the machine has 201 raw states for 200 recorded steps"


# --- (a) the CLI prints the extraction's warnings ---------------------------------------------------
def _summary(path: Path, warnings: list) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"schema_version": 2, "sizes": {"raw_states": 201, "reduced_states": 7},
                                "warnings": warnings}))
    return path


def test_extract_prints_the_summarys_warnings_to_stderr(tmp_path, monkeypatch, capsys):
    written = _summary(tmp_path / "run" / "machine" / "summary.json", [TREE, "a second warning"])
    monkeypatch.setattr(pipeline, "run_stage", lambda stage, *a, **k: written)
    assert main(["extract", "--out", str(tmp_path / "run"), "--no-progress"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out) == {"raw_states": 201, "reduced_states": 7}  # stdout: the sizes, JSON alone
    assert err.splitlines() == [f"warning: {TREE}", "warning: a second warning"]


def test_extract_of_a_machine_without_warnings_prints_none(tmp_path, monkeypatch, capsys):
    for summary in ([], None):  # an empty list; a previous release's summary, without the field
        written = _summary(tmp_path / "run" / "machine" / "summary.json", summary or [])
        if summary is None:
            written.write_text(json.dumps({"sizes": {"raw_states": 3}}))
        monkeypatch.setattr(pipeline, "run_stage", lambda stage, *a, **k: written)
        assert main(["extract", "--out", str(tmp_path / "run"), "--no-progress"]) == 0
        assert "warning" not in capsys.readouterr().err


def test_pipeline_prints_the_summarys_warnings_to_stderr(tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"

    def fake_pipeline(root, config, **kwargs):
        _summary(Path(root) / "machine" / "summary.json", [TREE])
        return Path(root) / "report.md"
    monkeypatch.setattr(pipeline, "run_pipeline", fake_pipeline)
    assert main(["pipeline", "--out", str(out), "--no-progress", "--logger", "none"]) == 0
    assert capsys.readouterr().err.strip() == f"warning: {TREE}"


@pytest.mark.slow
def test_extract_warns_of_a_tree_on_a_real_tiny_run(tmp_path, monkeypatch, capsys):
    """A tiny random net over 2 episodes of 40 steps: its hidden codes never repeat."""
    from test_pipeline import _tiny_checkpoints
    _, qpath = _tiny_checkpoints(tmp_path)
    config = pipeline.default_config("quantized")
    config.update(platform={"max_steps": 40}, extract={"episodes": 2, "key_episodes": 2, "diagram_episodes": 0,
                                                        "policy_episodes": 2, "minimize_time_limit": 5.0})
    path = tmp_path / "config.json"
    path.write_text(json.dumps(config))
    assert main(["extract", "--out", str(tmp_path / "run"), "--config", str(path), "--checkpoint", str(qpath),
                 "--no-progress"]) == 0
    summary = json.loads((tmp_path / "run" / "machine" / "summary.json").read_text())
    err = capsys.readouterr().err
    assert summary["sizes"]["tree_of_recording"] == bool(summary["warnings"])
    assert ("warning: Not a finite-state explanation" in err) == bool(summary["warnings"])


# --- (e) writes outside Run refuse what they must not write -----------------------------------------
def test_train_out_that_is_a_file_a_foreign_directory_or_has_a_link_out_is_refused(tmp_path, capsys):
    afile = tmp_path / "notes.txt"
    afile.write_text("mine")
    assert main(["train", "--out", str(afile), "--no-progress", "--logger", "none"]) == 2
    assert f"--out {afile} is an existing file, not a directory" in capsys.readouterr().err
    foreign = tmp_path / "photos"
    foreign.mkdir()
    (foreign / "cat.jpg").write_text("meow")
    assert main(["train", "--out", str(foreign), "--no-progress", "--logger", "none"]) == 2
    assert "is not empty and is not a training directory (dobnet.pt, logs, *_state.pt) (it holds cat.jpg)" \
        in capsys.readouterr().err
    linked = tmp_path / "linked"
    linked.mkdir()
    (tmp_path / "elsewhere").mkdir()
    (linked / "logs").symlink_to(tmp_path / "elsewhere")
    assert main(["train", "--out", str(linked), "--no-progress", "--logger", "none"]) == 2
    assert "logs is a symlink to" in capsys.readouterr().err
    assert afile.read_text() == "mine" and sorted(os.listdir(foreign)) == ["cat.jpg"]
    assert sorted(os.listdir(linked)) == ["logs"] and not os.listdir(tmp_path / "elsewhere")  # nothing written


def test_train_out_of_a_previous_training_passes_the_check():
    from torchrl_a2.pipeline.cli import _train_entry
    for name in ("dobnet.pt", "logs", "distill_state.pt", "ppo_state.pt"):
        assert _train_entry(name), name
    assert not _train_entry("config.json")


def test_evaluate_json_that_is_a_directory_or_a_symlink_is_refused_before_evaluating(tmp_path, monkeypatch, capsys):
    import torchrl_a2.evaluation as evaluation

    def no_evaluation(*a, **k):
        raise AssertionError("the evaluation ran before --json was checked")
    monkeypatch.setattr(evaluation, "evaluate", no_evaluation)
    adir = tmp_path / "results"
    adir.mkdir()
    assert main(["evaluate", "--policy", "pd", "--episodes", "2", "--json", str(adir)]) == 2
    assert f"--json {adir} is an existing directory, not a file" in capsys.readouterr().err
    target = tmp_path / "elsewhere.json"
    target.write_text("{}")
    (tmp_path / "link.json").symlink_to(target)
    assert main(["evaluate", "--policy", "pd", "--episodes", "2", "--json", str(tmp_path / "link.json")]) == 2
    assert "link.json is a symlink to" in capsys.readouterr().err and target.read_text() == "{}"
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    assert main(["evaluate", "--policy", "pd", "--episodes", "2", "--json", str(blocker / "ev.json")]) == 2
    assert f"{blocker} is an existing file, not a directory" in capsys.readouterr().err


def test_evaluate_json_still_writes_a_plain_path(tmp_path, capsys):
    path = tmp_path / "new" / "ev.json"
    assert main(["evaluate", "--policy", "zero", "--episodes", "2", "--json", str(path)]) == 0
    assert "zero" in json.loads(path.read_text())


_SWEEP = {"name": "s", "base": {"extract": {"episodes": 6, "key_episodes": 4, "policy_episodes": 4}},
          "grid": {"extract.seed": [1, 2]}}


def _sweep_file(tmp_path, sweep=_SWEEP) -> Path:
    path = tmp_path / "sweep_config.json"
    path.write_text(json.dumps(sweep))
    return path


def test_sweep_out_that_is_a_file_a_run_or_another_sweep_is_refused(tmp_path, capsys):
    from torchrl_a2.pipeline.sweep import check_sweep_directory
    config = _sweep_file(tmp_path)
    afile = tmp_path / "notes.txt"
    afile.write_text("mine")
    assert main(["sweep", "--config", str(config), "--out", str(afile)]) == 2
    assert f"--out {afile} is an existing file, not a directory" in capsys.readouterr().err
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text("{}")
    assert main(["sweep", "--config", str(config), "--out", str(run)]) == 2
    assert "is not empty and is not a sweep (it holds config.json)" in capsys.readouterr().err
    other = tmp_path / "other"
    other.mkdir()
    (other / "sweep.json").write_text(json.dumps({**_SWEEP, "grid": {"extract.seed": [3]}}))
    assert main(["sweep", "--config", str(config), "--out", str(other)]) == 2
    assert ("holds another sweep" in (err := capsys.readouterr().err) and "grid.extract.seed: [3] in the sweep "
            "directory, [1, 2] in this sweep" in err)
    linked = tmp_path / "linked"
    (linked / "runs").mkdir(parents=True)
    (tmp_path / "elsewhere").mkdir()
    (linked / "runs" / "000").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(RunDirectoryError, match="000 is a symlink to .*outside the run directory"):
        check_sweep_directory(linked, _SWEEP)
    same = tmp_path / "same"
    (same / "runs").mkdir(parents=True)
    (same / "sweep.json").write_text(json.dumps(_SWEEP))
    check_sweep_directory(same, json.loads(json.dumps(_SWEEP)))  # the same sweep: it resumes
    check_sweep_directory(tmp_path / "new", _SWEEP)
    assert not (tmp_path / "new").exists()


# --- (f) evaluation/metrics.json and hybrid/summary.json carry their schema ---------------------------
def _previous_release(tmp_path, monkeypatch) -> Path:
    fixture = Path(__file__).parent / "data" / "run_5266490"
    shutil.copytree(fixture, tmp_path / "old")
    ck = tmp_path / "old" / "checkpoints"
    monkeypatch.setattr(pipeline, "_shipped", lambda name: ck / ("dobnet.pt" if name == "dobnet" else "quantized.pt"))
    return tmp_path / "old" / "run"


@pytest.mark.slow  # 9 s: the not-slow subset stays under 90 s
def test_a_newer_schema_of_metrics_or_hybrid_summary_is_refused_and_the_old_one_read(tmp_path, monkeypatch, capsys):
    root = _previous_release(tmp_path, monkeypatch)
    metrics_path = root / "evaluation" / "metrics.json"
    metrics = json.loads(metrics_path.read_text())
    assert "schema_version" not in metrics  # the previous release's: read as schema 1
    pipeline.rebuild_report(root)
    record_path = root / "stages" / "evaluate.json"
    record = json.loads(record_path.read_text())
    metrics_path.write_text(json.dumps({**metrics, "schema_version": 5}))
    record["outputs"]["evaluation/metrics.json"] = file_digest(metrics_path)
    record_path.write_text(json.dumps(record))
    assert main(["report", str(root)]) == 1
    assert "metrics.json: a evaluation metrics of schema_version 5, newer than" in capsys.readouterr().err
    metrics_path.write_text(json.dumps({**metrics, "schema_version": SCHEMA_VERSION}))
    record["outputs"]["evaluation/metrics.json"] = file_digest(metrics_path)
    record_path.write_text(json.dumps(record))
    pipeline.rebuild_report(root)  # the current schema reads
    hybrid = root / "hybrid"
    hybrid.mkdir()
    (hybrid / "summary.json").write_text(json.dumps({"schema_version": 9}))
    assert main(["report", str(root)]) == 1
    assert "hybrid/summary.json: a hybrid summary of schema_version 9, newer than" in capsys.readouterr().err
    (hybrid / "summary.json").write_text(json.dumps({"schema_version": "2"}))
    assert main(["report", str(root)]) == 1
    assert "field 'schema_version' must be an int of 1 or more, got '2'" in capsys.readouterr().err


def test_the_evaluation_writes_its_schema(tmp_path):
    from test_pipeline import _tiny_checkpoints
    from torchrl_a2.evaluation.comparison import compare_policies
    dpath, qpath = _tiny_checkpoints(tmp_path)
    compare_policies(tmp_path / "evaluation", dpath, qpath, {"episodes": 2, "seed": 0, "references": ["pd"]},
                     {"max_steps": 10}, progress=False)
    metrics = json.loads((tmp_path / "evaluation" / "metrics.json").read_text())
    assert metrics["schema_version"] == SCHEMA_VERSION and "dobnet" in metrics["policies"]
