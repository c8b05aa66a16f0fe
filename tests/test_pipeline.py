import json

import pytest

from torchrl_a2.modules import DOBNet, DOBNetConfig, action_quantizer, hidden_quantizer, observation_quantizer, save_dobnet
from torchrl_a2.pipeline import Run, StageMismatch, run_pipeline, run_stage
from torchrl_a2.modules.quantized import QuantizedDOBNet, load_quantized, save_quantized
from torchrl_a2.explain.extraction import extract_machine, record_quantized_codes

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


@pytest.mark.slow  # 3-5 s: the quick subset stays near 90 s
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


@pytest.mark.slow
def test_pipeline_on_given_checkpoints_skips_and_refuses(tmp_path, monkeypatch):
    dpath, qpath = _tiny_checkpoints(tmp_path)
    import torchrl_a2.pipeline.stages as pipeline
    monkeypatch.setattr(pipeline, "_shipped", lambda name: dpath if name == "dobnet" else qpath)
    config = pipeline.default_config("quantized")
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
    from torchrl_a2.pipeline.cli import main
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


@pytest.mark.slow
def test_shipped_coarse_net_has_codes_that_repeat_and_a_machine_that_can_be_checked(tmp_path, monkeypatch):
    """The shipped ``coarse`` net through the extract stage by name: its codes repeat, and its
    machine, falling back through the transitions recorded from its state, agrees with the net far
    more often than through the observation groups (measured on 20 held-out episodes)."""
    from torchrl_a2.analysis.io import load_machine
    from torchrl_a2.explain.machine_policy import MachinePolicy
    from torchrl_a2.envs import PlatformConfig
    from torchrl_a2.explain.platform import QuantizedNetSource
    from torchrl_a2.core.pretrained import load_pretrained

    cfg = {"episodes": 60, "key_episodes": 10, "diagram_episodes": 0, "policy_episodes": 20}
    summary_path = run_stage("extract", {"extract": cfg}, tmp_path / "run", "coarse", progress=False)
    summary = json.loads(summary_path.read_text())
    steps = 60 * 200
    assert summary["distinct_codes"]["hidden_code"] < 0.7 * steps
    assert summary["distinct_codes"]["observation_code"] < 0.4 * steps
    fidelity = summary["machine_policy"]
    assert fidelity["fallback"] == "recorded" and fidelity["action_agreement"] > 0.3
    qnet = load_pretrained("coarse")
    assert (qnet.oq.code_width, qnet.hq.code_width) == (12, 24)
    reduced = load_machine(tmp_path / "run" / "machine" / "reduced.json")
    original = MachinePolicy.from_quantized.__func__  # the same run with the observation-group fallback
    monkeypatch.setattr(MachinePolicy, "from_quantized",
                        classmethod(lambda cls, m, q, device=None: original(cls, m, q, device, fallback="group")))
    group = QuantizedNetSource(qnet).fidelity(reduced, qnet.policy, PlatformConfig(), 20, 30001, 200)
    assert group["action_agreement"] < fidelity["action_agreement"] / 2


def test_pipeline_explains_the_shipped_quantized_net_it_names(tmp_path, monkeypatch, capsys):
    import torchrl_a2.pipeline.stages as pipeline
    from torchrl_a2.pipeline.cli import main

    asked = []

    class Asked(Exception):
        pass

    def shipped(name):
        asked.append(name)
        if name != "dobnet":
            raise Asked
        return tmp_path / "dobnet.pt"

    monkeypatch.setattr(pipeline, "_shipped", shipped)
    config = pipeline.default_config("coarse")
    assert config["explain"] == "coarse" and "coarse" in config["description"]
    with pytest.raises(Asked):
        run_pipeline(tmp_path / "run", config, progress=False)
    assert asked == ["dobnet", "coarse"] and not (tmp_path / "run").exists()
    assert pipeline.default_config()["explain"] == "hybrid_machine"  # its machine drives the hybrid controller
    assert "explain" not in pipeline.default_config("quantized")
    with pytest.raises(ValueError, match=r"explain must be one of \['quantized', 'coarse', 'axis_machine', 'hybrid_machine'\].*'fine'"):
        run_pipeline(tmp_path / "bad", {**config, "explain": "fine"}, progress=False)
    assert main(["pipeline", "--out", str(tmp_path / "cli"), "--preset", "quick", "--explain", "coarse"]) == 2
    assert "explain names a shipped net" in capsys.readouterr().err
    assert not (tmp_path / "cli").exists()


@pytest.mark.slow
def test_pipeline_explains_the_shipped_axis_machine(tmp_path):
    """``explain: axis_machine``: the per-axis Moore machine network is evaluated beside the DOB-net
    and the near-lossless quantized net, and its machine is read off its axis-episodes."""
    import torchrl_a2.pipeline.stages as pipeline

    config = pipeline.default_config("axis_machine")
    config["evaluate"] = {"episodes": 16, "seed": 0, "references": ["dob-pd"]}
    config["extract"] = {"episodes": 20, "key_episodes": 10, "diagram_episodes": 1, "policy_episodes": 8}
    config["hybrid"] = {"enabled": False}
    report = run_pipeline(tmp_path / "run", config, progress=False).read_text()
    metrics = json.loads((tmp_path / "run" / "evaluation" / "metrics.json").read_text())
    assert {"dobnet", "quantized", "axis_machine", "dob-pd"} <= set(metrics["policies"])
    summary = json.loads((tmp_path / "run" / "machine" / "summary.json").read_text())
    assert summary["per_axis"] and summary["axis_episodes"] == 60 and summary["sizes"]["conflicts"] == 0
    assert summary["sizes"]["verified"] and summary["machine_policy"]["episodes"] == 8
    # one machine per axis: its codes repeat within an axis far more than the axes' joint tuples
    assert summary["distinct_codes"]["hidden_code"] < summary["distinct_codes_joint"]["hidden_code"]
    assert "per-axis Moore machine network" in report and "60 axis-episodes" in report


def test_a_machine_net_section_is_checked_before_anything_is_written(tmp_path):
    from test_reliability import _tiny_run_config

    from torchrl_a2.pipeline.stages import default_config

    for section, message in (({"iterations": 0}, "iterations"), ({"state_units": 0}, "machine_net.state_units"),
                             ({"colour": 1}, "machine_net: .*colour")):
        with pytest.raises(ValueError, match=message):
            run_pipeline(tmp_path / "bad", {**_tiny_run_config(), "machine_net": section}, progress=False)
        assert not (tmp_path / "bad").exists()
    with pytest.raises(ValueError, match="machine_net trains a machine network for a run that trains its DOB-net"):
        run_pipeline(tmp_path / "bad", {**default_config(), "machine_net": {"iterations": 2}}, progress=False)


def _assert_same_but_times(one, two, where: str) -> None:
    """Equal JSON values or checkpoints, but for their wall-clock fields (``*_s``, ``elapsed``,
    ``*seconds*``), which differ run to run."""
    import torch

    if isinstance(one, dict):
        keys = [k for k in one if not (isinstance(k, str) and (k.endswith("_s") or k == "elapsed" or "seconds" in k))]
        assert sorted(keys) == sorted(k for k in two if k in keys) and all(k in two for k in keys), where
        for k in keys:
            _assert_same_but_times(one[k], two[k], f"{where}/{k}")
    elif isinstance(one, (list, tuple)):
        assert len(one) == len(two), where
        for i, (a, b) in enumerate(zip(one, two)):
            _assert_same_but_times(a, b, f"{where}[{i}]")
    elif isinstance(one, torch.Tensor):
        assert torch.equal(one, two), where
    elif isinstance(one, str):  # paths inside the run directory differ by its name only
        assert one.replace("jobs1", "jobs2") == two, where
    else:
        assert one == two, where


@pytest.mark.slow
def test_a_preset_run_explains_the_machine_network_it_trains_side_by_side_or_not(tmp_path):
    """A run that trains its own DOB-net and a ``machine_net`` section: the per-axis Moore machine
    network imitating it is trained, evaluated beside it, and its machine is the one explained.
    ``jobs=2`` runs quantize beside machine_net and evaluate beside extract, in a child process:
    every artifact is the one ``jobs=1`` writes, bit for bit but for wall-clock times."""
    import torch
    from test_reliability import _tiny_run_config

    config = {**_tiny_run_config(), "machine_net": {
        "iterations": 2, "episodes": 4, "eval_every": 1, "eval_episodes": 2, "checkpoint_every": 1,
        "state_units": 3, "observation_digits": 4, "action_digits": 2}}
    roots = {jobs: tmp_path / f"jobs{jobs}" for jobs in (1, 2)}
    for jobs, root in roots.items():
        report = run_pipeline(root, config, logger=None, progress=False, jobs=jobs)
    root = roots[2]
    from torchrl_a2.core.checkpoint import checkpoint_kind
    assert checkpoint_kind(root / "machine_net" / "axis_machine.pt") == "axis_moore_net"
    summary = json.loads((root / "machine" / "summary.json").read_text())
    assert summary["per_axis"] is True and summary["machine_policy"]["action_agreement"] > 0.9
    assert "axis_machine" in json.loads((root / "evaluation" / "metrics.json").read_text())["policies"]
    assert report.is_file()
    records = {jobs: {p.name: json.loads(p.read_text()) for p in (root / "stages").glob("*.json")}
               for jobs, root in roots.items()}
    assert sorted(records[1]) == sorted(records[2])
    assert {name: r["beside"] for name, r in records[2].items() if "beside" in r} == {
        "quantize.json": "machine_net", "machine_net.json": "quantize", "evaluate.json": "extract",
        "extract.json": "evaluate"}
    assert not any("beside" in r for r in records[1].values())
    assert {"quantize", "machine_net", "evaluate", "extract"} <= {p.removesuffix(".json") for p in records[1]}
    for name, record in records[1].items():
        assert sorted(record["outputs"]) == sorted(records[2][name]["outputs"]), name
        for rel, digest in record["outputs"].items():
            if digest == records[2][name]["outputs"][rel]:
                continue
            assert rel.endswith((".json", ".pt")), f"{rel} differs between jobs=1 and jobs=2"
            read = ((lambda p: json.loads(p.read_text())) if rel.endswith(".json")
                    else (lambda p: torch.load(p, weights_only=True)))
            _assert_same_but_times(read(roots[1] / rel), read(roots[2] / rel), rel)
