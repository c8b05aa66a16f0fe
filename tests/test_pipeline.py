import json

import pytest

from torchrl_a2.modules import DOBNet, DOBNetConfig, action_quantizer, hidden_quantizer, observation_quantizer, save_dobnet
from torchrl_a2.pipeline import Run, StageMismatch, run_pipeline
from torchrl_a2.quantized import QuantizedDOBNet, load_quantized, save_quantized
from torchrl_a2.extraction import extract_machine, record_quantized_codes

TINY_NET = {"hidden_size": 8, "head_cells": [8], "critic_cells": [8], "aux_horizons": [0]}


def _tiny_checkpoints(tmp_path):
    net = DOBNet(DOBNetConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in TINY_NET.items()}))
    save_dobnet(tmp_path / "dobnet.pt", net)
    q = QuantizedDOBNet(net, observation_quantizer(6, 8, (16,), (16,), seed=0), action_quantizer(3, 2, seed=0),
                        hidden_quantizer(8, 6, (16,), (16,), seed=0))
    save_quantized(tmp_path / "quantized.pt", q)
    return tmp_path / "dobnet.pt", tmp_path / "quantized.pt"


def test_record_codes_layout(tmp_path):
    _, qpath = _tiny_checkpoints(tmp_path)
    qnet, _ = load_quantized(qpath)
    data = record_quantized_codes(qnet, episodes=3, seed=0)
    assert data.shape == (3, 200)
    assert data["hidden_code"].shape[-1] == 7 and (data["hidden_code"][..., -1] == 0).all()
    assert (data["initial_hidden_code"][..., -1] == 1).all()
    assert set(data["observation_code"].unique().tolist()) <= {-1.0, 0.0, 1.0}
    assert data["mask"].all() and "initial_action_code" in data.keys()


def test_extract_machine_artifacts(tmp_path):
    _, qpath = _tiny_checkpoints(tmp_path)
    cfg = {"episodes": 6, "key_episodes": 4, "diagram_episodes": 2, "policy_episodes": 4, "minimize_time_limit": 2.0}
    sizes = extract_machine(qpath, tmp_path / "machine", cfg)
    assert sizes["verified"] and sizes["reduced_states"] <= sizes["raw_states"]
    assert sizes["state_lower_bound"] <= sizes["reduced_states"]
    summary = json.loads((tmp_path / "machine" / "summary.json").read_text())
    assert summary["machine_policy"]["episodes"] == 4
    for name in ("mmn.json", "reduced.json", "kmmn.json", "kmmn.dot", "key_states.md", "records/meta.json"):
        assert (tmp_path / "machine" / name).exists(), name
    with pytest.raises(ValueError, match="unknown extract option"):
        extract_machine(qpath, tmp_path / "m2", {"episdes": 3})


def test_pipeline_on_given_checkpoints_skips_and_refuses(tmp_path, monkeypatch):
    dpath, qpath = _tiny_checkpoints(tmp_path)
    import torchrl_a2.pipeline as pipeline
    monkeypatch.setattr(pipeline, "_shipped", lambda name: dpath if name == "dobnet" else qpath)
    config = pipeline.default_config()
    config["evaluate"] = {"episodes": 4, "seed": 0}
    config["extract"] = {"episodes": 6, "key_episodes": 4, "diagram_episodes": 2, "policy_episodes": 4,
                         "minimize_time_limit": 2.0}
    with pytest.raises(ValueError, match="axis x, switching from 'saturated low', has 0 recorded steps"):
        run_pipeline(tmp_path / "refused", config, progress=False)  # a random tiny net never saturates
    config["hybrid"] = {"enabled": False}
    out = tmp_path / "run"
    report = run_pipeline(out, config, progress=False)
    text = report.read_text()
    assert "Moore machine network" in text and "| DOB + PD |" in text
    assert (out / "figures" / "reward_comparison.png").exists()
    first = json.loads((out / "stages" / "extract.json").read_text())
    run_pipeline(out, config, progress=False)  # everything up to date: extraction not redone
    assert json.loads((out / "stages" / "extract.json").read_text()) == first
    other = dict(config, name="another")
    with pytest.raises(StageMismatch, match="--force"):
        run_pipeline(out, other, progress=False)
    (out / "report.md").unlink()
    from torchrl_a2.cli import main
    assert main(["report", str(out)]) == 0 and (out / "report.md").exists()


def test_missing_stage_is_named(tmp_path):
    run = Run(tmp_path, {"name": "x"})
    from torchrl_a2.pipeline import stage_report
    with pytest.raises(FileNotFoundError, match="'evaluate' stage"):
        stage_report(run)


def test_force_empties_a_stage_directory_before_it_runs(tmp_path):
    run = Run(tmp_path, {"name": "a"})
    (run.fresh("quantize") / "oq.pt").write_text("old")
    assert (Run(tmp_path, {"name": "a"}).fresh("quantize") / "oq.pt").exists()  # resume keeps it
    with pytest.raises(StageMismatch):
        Run(tmp_path, {"name": "b"})
    forced = Run(tmp_path, {"name": "b"}, force=True)
    assert not (forced.fresh("quantize") / "oq.pt").exists()


def test_a_rerun_stage_removes_the_temporary_files_a_kill_left(tmp_path):
    run = Run(tmp_path, {"name": "x"})
    folder = run.fresh("machine")
    stale = folder / ".mmn.json.k3x9.tmp"  # what atomic_write leaves when killed mid-write
    stale.write_text("{half")
    (folder / "kept.json").write_text("{}")
    run.fresh("machine")
    assert not stale.exists() and (folder / "kept.json").exists()
