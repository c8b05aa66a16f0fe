"""The run directory as users and attackers push it: what ``--out`` may be, the lock that keeps two
runs out of one directory, interrupted stages, schema versions (the previous release's run loads),
a report that validates what it reads, and the warning for a machine whose states never repeat."""
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

import torchrl_a2.pipeline.stages as pipeline
from torchrl_a2.core.artifacts import file_digest
from torchrl_a2.errors import A2Error, ArtifactError, RunDirectoryError, RunLocked, SchemaError
from torchrl_a2.pipeline import Run, StageMismatch

FIXTURE = Path(__file__).parent / "data" / "run_5266490"  # written by commit 5266490: see its README.md


def _claimed(root, config) -> Run:
    run = Run(root, config)
    run.fresh("machine")  # the first stage's start: config.json written, the directory locked
    return run


# --- what --out may be ---------------------------------------------------------------------------
def test_out_that_is_a_file_a_foreign_directory_or_a_list_config_is_refused(tmp_path, capsys):
    afile = tmp_path / "notes.txt"
    afile.write_text("mine")
    with pytest.raises(RunDirectoryError, match="notes.txt is an existing file, not a directory"):
        Run(afile, {"name": "x"})
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    with pytest.raises(RunDirectoryError, match="dangling is a symlink to .*nowhere, which is not a directory"):
        Run(tmp_path / "dangling", {"name": "x"})
    with pytest.raises(RunDirectoryError, match=r"holds no torchrl-a2 run \(no config.json; it holds dangling, "
                                                r"notes.txt\): refusing to write into it"):
        Run(tmp_path, {"name": "x"})
    listed = tmp_path / "listed"
    listed.mkdir()
    (listed / "config.json").write_text("[1, 2]")
    with pytest.raises(RunDirectoryError, match="config.json holds a JSON list, not a run config"):
        Run(listed, {"name": "x"})
    from torchrl_a2.pipeline.cli import main
    assert main(["extract", "--out", str(listed), "--no-progress"]) == 2
    assert "holds a JSON list, not a run config" in capsys.readouterr().err
    assert (listed / "config.json").read_text() == "[1, 2]" and sorted(os.listdir(listed)) == ["config.json"]
    assert main(["report", str(listed)]) == 2
    assert "holds a JSON list" in capsys.readouterr().err


def test_a_symlink_out_of_the_run_directory_is_refused(tmp_path):
    root, outside = tmp_path / "run", tmp_path / "elsewhere"
    outside.mkdir()
    _claimed(root, {"name": "x"}).close()
    shutil.rmtree(root / "machine")
    (root / "machine").symlink_to(outside)
    with pytest.raises(RunDirectoryError, match="machine is a symlink to .*elsewhere, outside the run directory"):
        Run(root, {"name": "x"})
    (root / "machine").unlink()
    (root / "machine").mkdir()
    (root / "machine" / "summary.json").symlink_to(outside / "secret.json")
    with pytest.raises(RunDirectoryError, match="summary.json is a symlink to .*secret.json, outside"):
        Run(root, {"name": "x"})
    (root / "machine" / "summary.json").unlink()
    (root / "machine" / "summary.json").symlink_to(root / "config.json")  # a link inside the run is fine
    Run(root, {"name": "x"}).close()


def test_another_config_is_refused_naming_the_difference(tmp_path):
    config = {"name": "a", "extract": {"episodes": 6}}
    _claimed(tmp_path / "run", config).close()
    with pytest.raises(StageMismatch, match=r"extract.episodes: 6 in the run directory, 8 in this run\); use --force"):
        Run(tmp_path / "run", {"name": "a", "extract": {"episodes": 8}})
    assert issubclass(StageMismatch, A2Error) and issubclass(StageMismatch, ValueError)
    Run(tmp_path / "run", dict(config)).close()  # the same config resumes


# --- the lock ------------------------------------------------------------------------------------
_HOLDER = textwrap.dedent("""
    import json, sys, time
    from torchrl_a2.pipeline import Run
    run = Run(sys.argv[1], json.loads(sys.argv[2]))
    run.fresh("machine")
    print("holding", flush=True)
    time.sleep(120)
""")


@pytest.mark.slow  # 3-5 s: the quick subset stays near 90 s
def test_a_second_process_is_refused_at_once_and_the_lock_dies_with_its_holder(tmp_path, capsys):
    from torchrl_a2.pipeline import load_config
    config = {**load_config("quick"), "source": "cli"}  # what `torchrl-a2 extract` runs with
    root = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, str(root), json.dumps(config)],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "holding"
        t = time.perf_counter()
        with pytest.raises(RunLocked, match=rf"{root} is in use by another run: process {holder.pid} on .* holds "
                                            r"its lock"):
            Run(root, config)
        assert time.perf_counter() - t < 1.0  # refused at once, not after waiting
        from torchrl_a2.pipeline.cli import main
        assert main(["extract", "--out", str(root), "--no-progress"]) == 2
        assert f"in use by another run: process {holder.pid}" in capsys.readouterr().err
        assert not list((root / "stages").glob("*.json"))  # the refused run wrote nothing
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait()
        holder.stdout.close()
    Run(root, config).close()  # the kernel dropped the killed holder's lock


# --- interrupted stages ------------------------------------------------------------------------
_PIPELINE = textwrap.dedent("""
    import json, sys
    from pathlib import Path
    import torch
    torch.set_num_threads(1)
    import torchrl_a2.pipeline.stages as pipeline
    dobnet, quantized, out, config = sys.argv[1:5]
    pipeline._shipped = lambda name: Path(dobnet if name == "dobnet" else quantized)
    # one stage after the other (jobs=1): killed in extract, evaluate is done (test_reliability kills
    # a run whose extract runs beside evaluate)
    pipeline.run_pipeline(out, json.loads(config), progress=False, jobs=1)
""")


def _tiny_config(extract: dict) -> dict:
    config = pipeline.default_config("quantized")
    config.update(platform={"max_steps": 40}, evaluate={"episodes": 4, "seed": 0}, hybrid={"enabled": False})
    config["extract"] = {"key_episodes": 4, "diagram_episodes": 2, "policy_episodes": 4, "minimize_time_limit": 30.0,
                         **extract}
    return config


def _without_times(obj):
    if isinstance(obj, dict):
        return {k: _without_times(v) for k, v in obj.items() if k != "timing" and "seconds" not in k}
    return [_without_times(v) for v in obj] if isinstance(obj, list) else obj


def _digests(root: Path) -> dict:
    """A run's artifacts, less what holds wall times (stage records, timing fields) and the figures."""
    out = {}
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        rel = str(path.relative_to(root))
        if rel.startswith("stages/") or path.suffix == ".png" or path.name.startswith("."):
            continue
        if path.suffix == ".json":
            out[rel] = _without_times(json.loads(path.read_text()))
        elif path.name == "report.md":
            out[rel] = [ln for ln in path.read_text().replace(str(root), "<run>").splitlines() if "took" not in ln]
        else:
            out[rel] = file_digest(path)
    return out


@pytest.mark.slow
def test_a_stage_killed_or_interrupted_midway_keeps_the_previous_result_and_resumes(tmp_path, monkeypatch):
    """SIGKILL and SIGINT while the extract stage writes its records: the evaluate stage's result is
    intact, the lock is free, and a rerun resumes to what an uninterrupted run writes."""
    sys.path.insert(0, str(Path(__file__).parent))
    from test_pipeline import _tiny_checkpoints
    dpath, qpath = _tiny_checkpoints(tmp_path)
    config = _tiny_config({"episodes": 100, "policy_episodes": 50})
    monkeypatch.setattr(pipeline, "_shipped", lambda name: dpath if name == "dobnet" else qpath)
    pipeline.run_pipeline(tmp_path / "whole", config, progress=False)
    whole = _digests(tmp_path / "whole")
    script = tmp_path / "run.py"
    script.write_text(_PIPELINE)
    for sig in (signal.SIGKILL, signal.SIGINT):
        out = tmp_path / sig.name
        args = [sys.executable, str(script), str(dpath), str(qpath), str(out), json.dumps(config)]
        # SIGINT's default action restored: a suite started in the background (nohup, `&`) ignores
        # SIGINT, and its children would inherit that and never be interrupted
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        deadline = time.time() + 300
        while not (out / "machine" / "records" / "meta.json").exists() and time.time() < deadline:
            assert proc.poll() is None, "the run ended before it could be interrupted"
            time.sleep(0.02)
        os.kill(proc.pid, sig)
        assert proc.wait(timeout=120) != 0
        run = Run(out, config)  # the lock is free again
        assert run.record("evaluate") is not None and run.damaged("evaluate") == []
        assert run.record("extract") is None and not (out / "report.md").exists()
        run.close()
        # the resume runs here (the monkeypatched checkpoints): a process of its own would add only
        # its start-up, the killed one already was one
        pipeline.run_pipeline(out, config, progress=False)
        assert _digests(out) == whole, sig.name


# --- schema versions and the previous release ----------------------------------------------------
def _previous_release(tmp_path, monkeypatch) -> tuple[Path, dict]:
    """A copy of the fixture run of commit 5266490, its checkpoints standing in for the shipped nets."""
    shutil.copytree(FIXTURE, tmp_path / "old")
    ck = tmp_path / "old" / "checkpoints"
    monkeypatch.setattr(pipeline, "_shipped", lambda name: ck / ("dobnet.pt" if name == "dobnet" else "quantized.pt"))
    root = tmp_path / "old" / "run"
    return root, json.loads((root / "config.json").read_text())


@pytest.mark.slow  # 3-5 s: the quick subset stays near 90 s
def test_the_previous_release_run_resumes_and_its_report_is_the_same(tmp_path, monkeypatch, capsys):
    root, config = _previous_release(tmp_path, monkeypatch)
    assert "schema_version" not in json.loads((root / "stages" / "extract.json").read_text())  # schema 1
    old_report = (root / "report.md").read_text()
    before = {name: file_digest(root / "stages" / f"{name}.json") for name in ("evaluate", "extract")}
    pipeline.run_pipeline(root, config, progress=False)
    out = capsys.readouterr().out
    assert "evaluate: up to date" in out and "extract: up to date" in out  # nothing redone
    assert "recorded by a release before schema 2, read as it is" in out
    assert {name: file_digest(root / "stages" / f"{name}.json") for name in before} == before
    new_report = (root / "report.md").read_text()
    assert "Rebuild with `torchrl-a2 report " in new_report and "Warning" not in new_report
    strip = lambda text: [re.sub(r"report \S+`", "report <run>`", ln) for ln in text.splitlines()  # noqa: E731
                          if "took" not in ln]
    # Issue 29 reworded captions and table heads (units, what is drawn, every axis); every other line
    # stands, in order, and so does every number.
    reworded = ("Rebuild with", "## Continuous vs quantized DOB-net and the references", "| policy |", "Per-episode ",
                "Example trajectories", "| cyclic episodes, by definition |", "| per axis:", "Steps at a saturation",
                "| cyclic pattern", "Disturbance and the additive inverse", "| mean R |")
    kept = [ln for ln in strip(old_report) if not ln.startswith(reworded) and ln != "| --- | ---: |"]
    lines = iter(strip(new_report))
    assert all(ln in lines for ln in kept)  # a subsequence of the new report
    numbers = lambda text: Counter(re.findall(r"-?\d+(?:\.\d+)?%?", "\n".join(strip(text))))  # noqa: E731
    assert not numbers(old_report) - numbers(new_report)
    assert json.loads((root / "stages" / "report.json").read_text())["schema_version"] == 2


def test_a_newer_schema_is_refused_with_what_to_do(tmp_path, monkeypatch, capsys):
    root, config = _previous_release(tmp_path, monkeypatch)
    record_path = root / "stages" / "extract.json"
    record = json.loads(record_path.read_text())
    record_path.write_text(json.dumps({**record, "schema_version": 3}))
    with pytest.raises(SchemaError, match="extract.json: a stage record of schema_version 3, newer than the schemas "
                                          r"this release of torchrl-a2 reads \(1 to 2\): it was written by a newer "
                                          "release; upgrade torchrl-a2"):
        pipeline.run_pipeline(root, config, progress=False)
    record_path.write_text(json.dumps(record))
    summary_path = root / "machine" / "summary.json"
    _rewrite(root, summary_path, {**json.loads(summary_path.read_text()), "schema_version": 7})
    from torchrl_a2.pipeline.cli import main
    assert main(["report", str(root)]) == 1
    assert "summary.json: a machine summary of schema_version 7, newer than" in capsys.readouterr().err


def _rewrite(root: Path, path: Path, obj) -> None:
    """Writes ``obj`` into ``path`` and updates the checksum the extract stage recorded for it (what
    an attacker who edits both would do)."""
    path.write_text(json.dumps(obj))
    record_path = root / "stages" / "extract.json"
    record = json.loads(record_path.read_text())
    record["outputs"][str(path.relative_to(root))] = file_digest(path)
    record_path.write_text(json.dumps(record))


# --- the report validates what it reads ------------------------------------------------------------
@pytest.mark.slow  # 3-5 s: the quick subset stays near 90 s
def test_the_report_refuses_a_malformed_summary_or_metrics_naming_file_and_field(tmp_path, monkeypatch, capsys):
    from torchrl_a2.pipeline.cli import main
    root, _ = _previous_release(tmp_path, monkeypatch)
    summary_path = root / "machine" / "summary.json"
    summary = json.loads(summary_path.read_text())
    bad = {k: v for k, v in summary.items() if k != "key"}
    _rewrite(root, summary_path, {**bad, "sizes": "lots"})
    assert main(["report", str(root)]) == 1
    assert f"{summary_path}: field 'sizes' must be an object, got the str 'lots'" in capsys.readouterr().err
    _rewrite(root, summary_path, bad)
    with pytest.raises(ArtifactError, match=r"summary.json: field 'key' is missing \(expected an object\)"):
        pipeline.rebuild_report(root)
    _rewrite(root, summary_path, {**summary, "sizes": {**summary["sizes"], "raw_states": "2"}})
    with pytest.raises(ArtifactError, match="field 'sizes.raw_states' must be an int, got the str '2'"):
        pipeline.rebuild_report(root)
    _rewrite(root, summary_path, summary)
    metrics_path = root / "evaluation" / "metrics.json"
    metrics = json.loads(metrics_path.read_text())
    metrics["policies"]["dobnet"]["reward"] = {"mean": None, "median": 1.0}
    metrics_path.write_text(json.dumps(metrics))
    record_path = root / "stages" / "evaluate.json"
    record = json.loads(record_path.read_text())
    record["outputs"]["evaluation/metrics.json"] = file_digest(metrics_path)
    record_path.write_text(json.dumps(record))
    with pytest.raises(ArtifactError, match=r"metrics.json: field 'policies.dobnet.reward.mean' is missing "
                                            r"\(expected a number\)"):
        pipeline.rebuild_report(root)


# --- a machine whose states are not revisited ----------------------------------------------------
def _distinct_codes(n: int, width: int = 12) -> torch.Tensor:
    """``n`` distinct balanced ternary codes of ``width`` digits (the base-3 digits of 1..n, less 1)."""
    digits = (np.arange(1, n + 1)[:, None] // 3 ** np.arange(width)) % 3
    return torch.from_numpy(digits.astype(np.float32) - 1)


@pytest.mark.slow  # 3-5 s: the quick subset stays near 90 s
def test_a_tree_of_the_recording_is_reported_as_such(tmp_path, monkeypatch):
    from torchrl_a2.analysis import MooreMachine
    from torchrl_a2.explain.extraction import is_tree_of_recording, recorded_steps, tree_warning
    e, t = 4, 50  # every step a new hidden code, as the near-lossless net's 80,000 steps
    hidden = _distinct_codes(e * t + 1)
    data = TensorDict({"hidden_code": hidden[1:].reshape(e, t, -1),
                       "initial_hidden_code": hidden[:1].expand(e, t, -1).clone(),
                       "observation_code": _distinct_codes(e * t).reshape(e, t, -1),
                       "action_code": torch.zeros(e, t, 4)}, batch_size=[e, t])
    mmn = MooreMachine.from_rollouts(data)
    assert (mmn.n_states, recorded_steps(mmn)) == (e * t + 1, e * t) and is_tree_of_recording(mmn.n_states, e * t)
    warning = tree_warning(mmn.n_states, recorded_steps(mmn), 78)
    for words in ("Not a finite-state explanation", "201 raw states for 200 recorded steps", "a tree of the recording",
                  "coarser codes", "machine-network route", "more episodes"):
        assert words in warning, words
    assert tree_warning(20, 200) is None and not is_tree_of_recording(100, 200)
    # The report shows it: from a summary's warnings, and for a previous release's summary, from its sizes.
    root, _ = _previous_release(tmp_path, monkeypatch)
    summary_path = root / "machine" / "summary.json"
    summary = json.loads(summary_path.read_text())
    _rewrite(root, summary_path, {**summary, "episodes": 400, "steps": 200,
                                  "sizes": {**summary["sizes"], "raw_states": 80001, "reduced_states": 78}})
    text = pipeline.rebuild_report(root).read_text()
    assert "> **Warning.** Not a finite-state explanation: the machine has 80001 raw states for 80000" in text
    _rewrite(root, summary_path, {**summary, "schema_version": 2, "warnings": ["a warning of the extraction"]})
    assert "> **Warning.** a warning of the extraction" in pipeline.rebuild_report(root).read_text()


def test_the_extraction_summary_carries_its_schema_and_warnings(tmp_path):
    sys.path.insert(0, str(Path(__file__).parent))
    from test_pipeline import _tiny_checkpoints
    from torchrl_a2.explain.extraction import extract_machine
    _, qpath = _tiny_checkpoints(tmp_path)
    sizes = extract_machine(qpath, tmp_path / "machine", {"episodes": 3, "key_episodes": 2, "diagram_episodes": 0,
                                                          "policy_episodes": 2}, {"max_steps": 20}, progress=False)
    summary = json.loads((tmp_path / "machine" / "summary.json").read_text())
    assert summary["schema_version"] == 2 and summary["warnings"] == []
    assert sizes["recorded_steps"] == 60 and sizes["tree_of_recording"] is False
