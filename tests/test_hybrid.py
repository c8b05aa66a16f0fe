"""The hybrid controller read off the DOB-net: the policy, its fit, its stage and its command."""
import json

import pytest
import torch

from torchrl_a2.controllers import make_reference
from torchrl_a2.controllers.hybrid import LINEAR, HybridController, axis_modes, hybrid_features
from torchrl_a2.envs import DisturbedPlatformEnv
from torchrl_a2.evaluation import evaluate, make_policy_env
from torchrl_a2.explain.fitted_hybrid import HybridConfig, fit_guards, fit_hybrid, load_hybrid, save_hybrid
from torchrl_a2.core.pretrained import load_pretrained

TINY_HYBRID = {"episodes": 32, "rounds": 1, "validation_episodes": 16, "min_steps": 20, "figure_episodes": 4}


@pytest.fixture(scope="module")
def fitted():
    net = load_pretrained("dobnet")
    return net, *fit_hybrid(net, HybridConfig(**TINY_HYBRID), progress=False)


@pytest.mark.slow
def test_fit_reads_a_regulating_controller_off_the_net_reproducibly(fitted):
    net, ctrl, fit = fitted
    hybrid = evaluate(ctrl, episodes=64, seed=0, return_trajectories=True)
    dob_pd = evaluate(make_reference("dob-pd"), episodes=64, seed=0)
    network = evaluate(net.policy, episodes=64, seed=0)
    # Fitted on 32 episodes only, it already regulates better than DOB+PD on the same episodes.
    assert hybrid.regulation_error.mean() < dob_pd.regulation_error.mean()
    assert hybrid.regulation_error.mean() > network.regulation_error.mean() * 0.9  # and is no better than the net
    td = hybrid.rollout
    with torch.no_grad():
        labels = net.act(net.observe_sequence(td["observation"], td["prev_action"])[0]).clamp(-2, 2)
    assert (td["mode"] == axis_modes(labels)).double().mean() > 0.85
    assert [r["round"] for r in fit["rounds"]] == [0, 1] and fit["kept_round"] in (0, 1)
    linear = [row for row in fit["law"] if row["mode"] == "linear"]
    assert len(linear) == 3 and all(0.3 < row["r2"] < 1 for row in linear)
    again, _ = fit_hybrid(net, HybridConfig(**TINY_HYBRID), progress=False)
    assert torch.equal(again.law, ctrl.law) and torch.equal(again.guard_weight, ctrl.guard_weight)


def test_online_steps_equal_the_offline_features_and_laws(fitted):
    _, ctrl, _ = fitted
    env = make_policy_env(DisturbedPlatformEnv(3, seed=5), ctrl)
    td = env.rollout(60, ctrl)
    features = hybrid_features(td["observation"], td["prev_action"])
    torch.testing.assert_close(td["disturbance_estimate"], features[..., 2])
    prev = torch.cat([torch.full_like(td["mode"][:, :1], LINEAR), td["mode"][:, :-1]], 1)
    assert torch.equal(ctrl.switch(features, prev), td["mode"])
    torch.testing.assert_close(ctrl.feedback(features, td["mode"]), td["action"])


def test_bad_input_is_refused_naming_the_key_and_shape(fitted, tmp_path):
    _, ctrl, fit = fitted
    from tensordict import TensorDict
    bad = TensorDict(observation=torch.zeros(2, 5), prev_action=torch.zeros(2, 3), batch_size=[2])
    with pytest.raises(ValueError, match=r"'observation' \[\.\.\., 6\].*\[2, 5\]"):
        ctrl(bad)
    nan = TensorDict(observation=torch.full((2, 6), float("nan")), prev_action=torch.zeros(2, 3), batch_size=[2])
    with pytest.raises(ValueError, match=r"'observation' of shape \[2, 6\] holds NaN"):
        ctrl(nan)
    with pytest.raises(ValueError, match=r"law must have shape \[3, 5\]"):
        HybridController(torch.zeros(3, 4), ctrl.guard_weight, ctrl.guard_bias)
    # A mode with too few recorded steps is refused, naming it and its count.
    features, modes = torch.randn(300, 3, 4), torch.ones(300, 3, dtype=torch.long)
    prev = modes.clone()
    prev[:3, 1], prev[3:30, 1] = 2, 0
    with pytest.raises(ValueError, match="axis x, switching from 'saturated low', has 0 recorded steps"):
        fit_guards(features, prev, modes, min_steps=5)
    prev[:30, 0] = 0
    prev[30:60, 0] = 2
    with pytest.raises(ValueError, match="axis y, switching from 'saturated high', has 3 recorded steps"):
        fit_guards(features, prev, modes, min_steps=5)
    with pytest.raises(ValueError, match="hybrid.rounds must be a non-negative int"):
        HybridConfig(rounds=-1)
    # Saved and loaded without running code; another kind of checkpoint is refused.
    save_hybrid(tmp_path / "hybrid.pt", ctrl, fit)
    loaded = load_hybrid(tmp_path / "hybrid.pt")
    assert torch.equal(loaded.law, ctrl.law) and loaded.parameter_count() == ctrl.parameter_count() == 150
    from torchrl_a2.core.checkpoint import CheckpointError
    from torchrl_a2.core.pretrained import pretrained_path
    with pytest.raises(CheckpointError, match="expected 'hybrid_controller'"):
        load_hybrid(pretrained_path("dobnet"))


@pytest.mark.slow
def test_hybrid_command_and_pipeline_stage_write_summary_and_report(tmp_path):
    from torchrl_a2.pipeline.cli import main
    from torchrl_a2.pipeline import default_config, run_pipeline

    config = default_config("axis_machine")  # the guards fitted to the DOB-net (the default's is the machine's)
    config["evaluate"] = {"episodes": 16, "seed": 0, "references": ["dob-pd", "dob-pd-lead"]}
    config["extract"] = {"episodes": 6, "key_episodes": 4, "diagram_episodes": 1, "policy_episodes": 4,
                         "minimize_time_limit": 2.0}
    config["hybrid"] = TINY_HYBRID
    path = tmp_path / "config.json"
    path.write_text(json.dumps(config))
    out = tmp_path / "hybrid_only"
    assert main(["hybrid", "--out", str(out), "--config", str(path), "--no-progress"]) == 0
    summary = json.loads((out / "hybrid" / "summary.json").read_text())
    assert summary["episodes"] == 16 and set(summary["regulation_error"]) >= {"mean", "median", "q10", "q90"}
    assert set(summary["compared"]) >= {"dobnet", "quantized", "dob-pd", "dob-pd-lead"}
    assert summary["parameters"]["hybrid"] == 150 < summary["parameters"]["network"]
    from torchrl_a2.core.artifacts import SCHEMA_VERSION
    assert summary["schema_version"] == SCHEMA_VERSION  # and the evaluation's, which it compares with
    assert json.loads((out / "evaluation" / "metrics.json").read_text())["schema_version"] == SCHEMA_VERSION
    assert (out / "stages" / "evaluate.json").exists()  # the comparison's evaluation ran first
    assert main(["hybrid", "--out", str(tmp_path / "x"), "--checkpoint", str(tmp_path / "missing.pt")]) == 2
    assert main(["evaluate", "--policy", str(out / "hybrid" / "controller.pt"), "--episodes", "16", "--json",
                 str(tmp_path / "ev.json")]) == 0  # the saved controller is a policy for `evaluate` too
    row = json.loads((tmp_path / "ev.json").read_text())[str(out / "hybrid" / "controller.pt")]
    assert row["regulation_error"]["mean"] == pytest.approx(summary["regulation_error"]["mean"], abs=1e-6)
    report = run_pipeline(tmp_path / "run", config, progress=False).read_text()
    assert "## Hybrid controller read off the network" in report and "| **hybrid controller** (150 parameters) |" in report
    assert (tmp_path / "run" / "figures" / "hybrid_modes.png").exists()
    # Left out under --force, the stage leaves no section of the config it no longer runs.
    off = dict(config, hybrid={**TINY_HYBRID, "enabled": False})
    report = run_pipeline(tmp_path / "run", off, force=True, progress=False).read_text()
    assert "Hybrid controller" not in report and not (tmp_path / "run" / "hybrid").exists()
