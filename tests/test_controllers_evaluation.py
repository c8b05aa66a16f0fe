import json

import pytest
import torch
from torchrl.collectors import Collector

from torchrl_a2.pipeline.cli import main
from torchrl_a2.controllers import DisturbanceObserverPD, SaturatedPD, ZeroController, make_reference
from torchrl_a2.envs import DisturbedPlatformEnv, PlatformConfig
from torchrl_a2.evaluation import evaluate, make_policy_env, regulation_error
from torchrl_a2.controllers.teacher import TeacherPolicy


def test_dob_estimate_is_last_step_disturbance():
    env = make_policy_env(DisturbedPlatformEnv(3, seed=0), DisturbanceObserverPD())
    td = env.rollout(20, DisturbanceObserverPD())
    assert td["disturbance_estimate"][:, 0].abs().max() == 0  # no estimate before a velocity change
    torch.testing.assert_close(td["disturbance_estimate"][:, 1:], td["disturbance"][:, :-1], atol=2e-3, rtol=0)


def test_pd_saturates():
    td = SaturatedPD()(make_policy_env(DisturbedPlatformEnv(2, seed=0), SaturatedPD()).reset())
    assert td["action"].abs().max() <= 2.0


def test_references_in_a_collector():
    policy = DisturbanceObserverPD()
    env = make_policy_env(DisturbedPlatformEnv(4, seed=0), policy)
    collector = Collector(env, policy, frames_per_batch=40, total_frames=80)
    batches = [b for b in collector]
    collector.shutdown()
    assert batches[0].shape == (4, 10) and batches[0]["disturbance_estimate"][:, 2:].abs().sum() > 0


def test_evaluate_same_episodes_for_all_policies():
    a = evaluate(ZeroController(), episodes=6, seed=3, return_trajectories=True, batch_size=4)
    b = evaluate(SaturatedPD(), episodes=6, seed=3, return_trajectories=True, batch_size=4)
    torch.testing.assert_close(a.rollout["observation"][:, 0], b.rollout["observation"][:, 0])
    torch.testing.assert_close(a.rollout["disturbance"], b.rollout["disturbance"])
    c = evaluate(SaturatedPD(), episodes=6, seed=3, batch_size=4)
    torch.testing.assert_close(b.regulation_error, c.regulation_error)
    assert b.summary()["regulation_error"]["mean"] < a.summary()["regulation_error"]["mean"]


def test_regulation_error_definition():
    states = torch.zeros(2, 201, 6)
    states[0, 149, 0] = 10.0  # outside the window
    states[0, 175, 1] = 3.0
    states[1, 200, 2] = 4.0
    torch.testing.assert_close(regulation_error(states), torch.tensor([3.0, 4.0]))
    with pytest.raises(ValueError, match="shape"):
        regulation_error(torch.zeros(2, 201, 5))


def test_reference_quality_small_sample():
    # 100 episodes: DOB+PD regulates much better than saturated PD, the teacher better still.
    pd = evaluate(SaturatedPD(), episodes=100, seed=0).summary()["regulation_error"]["mean"]
    dob = evaluate(DisturbanceObserverPD(), episodes=100, seed=0).summary()["regulation_error"]["mean"]
    teacher = evaluate(lambda env: TeacherPolicy(env, horizon=60), episodes=100, seed=0).summary()
    assert 2.5 < pd < 3.5 and 1.1 < dob < 1.7 and teacher["regulation_error"]["mean"] < dob


def test_evaluate_bad_input():
    with pytest.raises(ValueError, match="episodes"):
        evaluate(ZeroController(), episodes=0)
    with pytest.raises(ValueError, match="multiple"):
        evaluate(ZeroController(), DisturbedPlatformEnv(4), episodes=6)
    with pytest.raises(ValueError, match="unknown reference"):
        make_reference("lqr")


def test_cli_evaluate_json(tmp_path, capsys):
    out = tmp_path / "eval.json"
    assert main(["evaluate", "--policy", "zero", "pd", "--episodes", "10", "--seed", "1", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| pd | 10 |" in printed
    data = json.loads(out.read_text())
    assert set(data) == {"zero", "pd"} and data["pd"]["episodes"] == 10


def test_custom_platform_config_evaluates():
    res = evaluate(SaturatedPD(bound=3.0), PlatformConfig(action_bound=3.0, max_steps=200), episodes=4, seed=0)
    assert res.summary()["episodes"] == 4


def test_lead_dob_pd_extrapolates_and_beats_the_default():
    from torchrl_a2.controllers import TUNED_LEAD_DOB_PD, lead_dob_pd

    td = make_policy_env(DisturbedPlatformEnv(2, seed=3), lead_dob_pd()).rollout(6, lead_dob_pd())
    est = td["disturbance_estimate"][0]
    # step 3 acts on d_hat_3 + L (d_hat_3 - d_hat_2); steps 0-1 without lead (two estimates needed)
    q, v = td["observation"][0, 3, :3], td["observation"][0, 3, 3:]
    target = est[3] + TUNED_LEAD_DOB_PD["lead"] * (est[3] - est[2])
    ctrl = lead_dob_pd()
    assert torch.allclose(td["action"][0, 3], (-target - ctrl.kp * q - ctrl.kd * v).clamp(-2, 2), atol=1e-5)
    # lead 0 is the default controller exactly
    runs = [make_policy_env(DisturbedPlatformEnv(4, seed=5), c).rollout(20, c)["action"]
            for c in (DisturbanceObserverPD(lead=0.0), DisturbanceObserverPD())]
    assert torch.equal(*runs)
    lead = evaluate(make_reference("dob-pd-lead"), episodes=100, seed=0).summary()["regulation_error"]["mean"]
    default = evaluate(make_reference("dob-pd"), episodes=100, seed=0).summary()["regulation_error"]["mean"]
    assert lead < 0.85 * default
    with pytest.raises(ValueError, match="lead must be >= 0"):
        DisturbanceObserverPD(lead=-1.0)
