"""The hybrid Moore machine network, its extracted machine as a hybrid controller's switching, and the checks."""
import pytest
import torch

from torchrl_a2.analysis import MooreMachine
from torchrl_a2.explain.platform import record_axis_codes
from torchrl_a2.envs import PlatformConfig
from torchrl_a2.evaluation import evaluate
from torchrl_a2.explain.complete import complete_machine, minimize_complete
from torchrl_a2.explain.hybrid import (HybridExtractConfig, HybridMachineSource, MachineHybridController,
                                       extract_hybrid_machine, replay_modes, share_ci)
from torchrl_a2.modules import (BalancedTernaryQuantizer, DOBNet, DOBNetConfig, HybridMooreNet, HybridMooreNetConfig,
                                load_hybrid_machine, save_hybrid_machine)
from torchrl_a2.training import AxisImitationConfig, fit_hybrid_machine_inputs, imitate_axis_machine

PLATFORM = PlatformConfig(max_steps=30)


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    oq = BalancedTernaryQuantizer.fit(torch.randn(2000, 3), code_width=4, role="observation")
    return HybridMooreNet(oq, torch.tensor([0.5, 0.5, 1.0]), torch.tensor([-1.0, -2.0, -0.8, 0.0, 0.0]),
                          HybridMooreNetConfig(state_units=3, cells=(16,), mode_cells=(8,))).eval()


def test_step_is_a_moore_machine_of_state_and_code(net):
    obs, prev = torch.randn(7, 6), torch.randn(7, 3)
    action, state, codes = net.step(obs, prev, None)
    assert set(codes["hidden_code"].unique().tolist()) <= {-1.0, 0.0, 1.0}
    mode = codes["action_code"][..., 0] + 1
    lin = net.linear_action(net.features(obs, prev, None)[0])
    expected = torch.where(mode == 2, 2.0, torch.where(mode == 0, -2.0, lin))
    assert torch.allclose(action, expected)
    # the next state reads only the state and the code
    again = net.next_state(net.oq.decode(codes["observation_code"].reshape(-1, 4)), torch.zeros(21, 3))
    assert torch.equal(again.reshape(7, 3, 3), state[0])


def test_bad_shapes_are_named(net):
    with pytest.raises(ValueError, match="observation' \\[B, 6\\]"):
        net.step(torch.zeros(2, 5), torch.zeros(2, 3), None)
    with pytest.raises(ValueError, match="scale must be 3 positive"):
        HybridMooreNet(net.oq, torch.tensor([1.0, 0.0, 1.0]), torch.zeros(5))
    with pytest.raises(ValueError, match="law must be 5"):
        HybridMooreNet(net.oq, torch.ones(3), torch.zeros(4))


def test_save_load_round_trip(net, tmp_path):
    save_hybrid_machine(tmp_path / "h.pt", net)
    loaded, payload = load_hybrid_machine(tmp_path / "h.pt")
    obs, prev = torch.randn(4, 6), torch.randn(4, 3)
    assert torch.equal(loaded.step(obs, prev, None)[0], net.step(obs, prev, None)[0])
    assert payload["kind"] == "hybrid_moore_net"


def test_completed_machine_drives_the_controller_as_the_net_does(net):
    data, _ = record_axis_codes(net, episodes=8, seed=0, platform=PLATFORM)
    completed, info = complete_machine(MooreMachine.from_rollouts(data), HybridMachineSource(net))
    assert info["complete"]
    ctrl = MachineHybridController(minimize_complete(completed), net)
    # on the recorded episodes the machine alone is the net, step for step
    ours = evaluate(ctrl, PLATFORM, episodes=8, seed=0, return_trajectories=True)
    theirs = evaluate(net.policy, PLATFORM, episodes=8, seed=0, return_trajectories=True)
    assert torch.equal(ours.rollout["mode"], theirs.rollout["mode"])
    assert torch.allclose(ours.regulation_error, theirs.regulation_error)
    assert not bool(ours.rollout["machine_fallback"].any())
    # replaying the net on the controller's loop gives its modes back
    def step(o, p, s):
        _, s, codes = net.step(o, p, s)
        return (codes["action_code"][..., 0] + 1).long(), s
    replayed = replay_modes(step, ours.rollout["observation"], ours.rollout["prev_action"])
    assert torch.equal(replayed, ours.rollout["mode"])


def test_the_controller_refuses_bad_observations_by_name(net):
    from tensordict import TensorDict

    data, _ = record_axis_codes(net, episodes=2, seed=0, platform=PLATFORM)
    ctrl = MachineHybridController(minimize_complete(complete_machine(MooreMachine.from_rollouts(data),
                                                                      HybridMachineSource(net))[0]), net)
    with pytest.raises(ValueError, match=r"'observation' \[\.\.\., 6\] and 'prev_action' \[\.\.\., 3\], got \[2, 5\]"):
        ctrl(TensorDict(observation=torch.zeros(2, 5), prev_action=torch.zeros(2, 3), batch_size=[2]))
    with pytest.raises(ValueError, match=r"'observation' of shape \[2, 6\] holds NaN"):
        ctrl(TensorDict(observation=torch.full((2, 6), float("nan")), prev_action=torch.zeros(2, 3), batch_size=[2]))


def test_extract_reports_fidelity_on_held_out_episodes(net):
    teacher = DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,)))
    out = extract_hybrid_machine(net, teacher, HybridExtractConfig(episodes=8, key_episodes=4, fidelity_episodes=6),
                                 PLATFORM, progress=False)
    fid = out["fidelity"]
    assert fid["seed"] == 30_001 and fid["episodes"] == 6
    assert 0.9 <= fid["net_agreement"]["share"] <= 1.0
    assert 0.0 <= fid["fallback"]["share"] <= 0.1
    assert abs(sum(fid["mode_shares"]) - 1) < 1e-9
    assert len(out["key_machines"]) == 3 and len(out["cycles"]) == 3


def test_share_ci():
    hits = torch.tensor([[True, True], [True, False]])
    out = share_ci(hits)
    assert out["share"] == 0.75 and out["episodes"] == 2 and out["ci95"][0] < 0.75 < out["ci95"][1]


def test_imitation_with_the_mode_loss_trains(tmp_path):
    teacher = DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,)))
    oq, scale, law = fit_hybrid_machine_inputs(teacher, code_width=4, episodes=4, platform=PLATFORM)
    torch.manual_seed(0)
    net = HybridMooreNet(oq, scale, law, HybridMooreNetConfig(state_units=2, cells=(8,), mode_cells=(4,)))
    before = [p.detach().clone() for p in net.parameters()]
    cfg = AxisImitationConfig(iterations=2, episodes=4, eval_every=2, eval_episodes=4, mode_weight=1.0)
    out = imitate_axis_machine(net, teacher, tmp_path, cfg, platform=PLATFORM, logger=None, progress=False)
    assert out["iteration"] == 2
    assert any(not torch.equal(a, b) for a, b in zip(before, net.parameters()))
    with pytest.raises(ValueError, match="mode_weight must be a finite number >= 0"):
        AxisImitationConfig(mode_weight=-1.0)


@pytest.mark.slow
def test_the_default_pipeline_explains_the_hybrid_machine_and_its_report_opens_with_the_modes(tmp_path):
    import json

    from torchrl_a2.pipeline import default_config, run_pipeline

    config = default_config()
    assert config["explain"] == "hybrid_machine"
    config["evaluate"] = {"episodes": 16, "seed": 0, "references": ["dob-pd", "dob-pd-lead"]}
    config["extract"] = {"episodes": 8, "key_episodes": 4, "diagram_episodes": 1, "policy_episodes": 6}
    report = run_pipeline(tmp_path / "run", config, progress=False).read_text()
    first = report.index("## The explanation at a glance")
    assert first < report.index("## Every policy on the same episodes")
    assert report.index("![the machine's modes](figures/modes.") > first
    summary = json.loads((tmp_path / "run" / "machine" / "summary.json").read_text())
    h = summary["hybrid_machine"]
    assert h["fidelity"]["episodes"] == 6 and h["fidelity"]["seed"] == 30_001
    # 8 recorded episodes leave many codes unseen (the pipeline records 400: 0.5% fallback)
    assert h["fidelity"]["net_agreement"]["share"] >= 0.9 and h["fidelity"]["fallback"]["share"] <= 0.5
    assert 1 <= h["mode_diagram"]["nodes"] <= 3 and h["mode_diagram"]["coverage"] == 1.0
    # guards in the env's units: the law's output, the position and the velocity, as the report says
    assert h["mode_diagram"]["guards_read"] == ["u_lin", "q", "v"]
    assert "its guards read the linear law's output u_lin [N], the position q [m] and the velocity v [m/s]" in report
    assert summary["sizes"]["verified"] and summary["sizes"]["proven_minimal"]
    hybrid = json.loads((tmp_path / "run" / "hybrid" / "summary.json").read_text())
    assert hybrid["kind"] == "machine_hybrid" and hybrid["episodes"] == 16
    assert "| **hybrid controller, the machine switching** |" in report
    # the machine, run alone, regulates as the net does on the evaluation's episodes (it is the net there)
    assert abs(hybrid["regulation_error"]["mean"] - hybrid["compared"]["hybrid_machine"]["regulation_error"]["mean"]) < 0.05
    assert (tmp_path / "run" / "figures" / summary["hybrid_machine"]["mode_diagram"]["figure"]).exists()
