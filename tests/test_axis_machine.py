import importlib
from dataclasses import replace

import pytest
import torch
from tensordict import TensorDict

from torchrl_a2.analysis import MooreMachine, minimize
from torchrl_a2.core.checkpoint import CheckpointError
from torchrl_a2.envs import DisturbedPlatformEnv, PlatformConfig
from torchrl_a2.evaluation import evaluate, evaluation_episodes, regulation_window
from torchrl_a2.modules import (AxisMooreNet, AxisMooreNetConfig, BalancedTernaryQuantizer, DOBNet, DOBNetConfig,
                                load_axis_machine, save_axis_machine, save_dobnet)
from torchrl_a2.core.pretrained import load_pretrained
from torchrl_a2.training import (AxisImitationConfig, closed_loop_norms, fit_axis_observation_quantizer,
                                 imitate_axis_machine)
from torchrl_a2.training.backprop import regulation_loss

loop_module = importlib.import_module("torchrl_a2.training.loop")  # where the schedule reads cosine_lr
TINY = AxisMooreNetConfig(state_units=3, cells=(16,), action_cells=(8,))
PLATFORM = PlatformConfig(max_steps=20)
CFG = AxisImitationConfig(iterations=4, episodes=8, lr=3e-3, eval_every=2, eval_episodes=4, checkpoint_every=1)


def _oq():
    g = torch.Generator().manual_seed(0)
    return BalancedTernaryQuantizer.fit(torch.randn(400, 2, generator=g), code_width=6, role="observation")


def _net(seed=0, config=TINY):
    torch.manual_seed(seed)
    return AxisMooreNet(_oq(), config)


def _teacher():
    torch.manual_seed(1)
    return DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,), critic_cells=(8,), aux_horizons=()), max_steps=20)


def _gap(net, teacher):
    """Mean squared difference of the net's actions from the teacher's on the net's closed loop."""
    env, errors = evaluation_episodes(8, seed=5, config=PLATFORM), []

    def step(obs, prev, carried):
        state, teacher_state = (None, None) if carried is None else carried
        features, teacher_state = teacher.observe_sequence(obs.unsqueeze(1), prev.unsqueeze(1), teacher_state)
        action, state, _ = net.step(obs, prev, state)
        errors.append((action - teacher.act(features[:, 0]).clamp(-2, 2)).pow(2).mean())
        return action, (state, teacher_state)

    with torch.no_grad():
        closed_loop_norms(step, env.reset()["observation"], env.disturbance_params, PLATFORM)
    return torch.stack(errors).mean().item()


def test_codes_are_ternary_and_the_action_is_its_level():
    net = _net()
    action, state, codes = net.step(torch.randn(7, 6), torch.zeros(7, 3), None)
    assert state.shape == (7, 3, 3) and codes["hidden_code"].shape == (7, 3, 3)
    for key, value in codes.items():
        assert set(value.unique().tolist()) <= {-1.0, 0.0, 1.0}, key
    assert bool(torch.isin(action, net.action_levels).all())
    torch.testing.assert_close(net.decode_action(codes["action_code"]).squeeze(-1), action)
    idx = torch.arange(9.0)  # every level's code decodes back to it
    torch.testing.assert_close(net.decode_action(net.action_code(idx)).squeeze(-1), net.action_levels)


def test_its_recorded_machine_is_deterministic_and_reproduces_it():
    """The state is a function of (previous state, observation code): the machine recorded from the
    net has no conflict, and run as a policy on the recorded episodes it acts as the net did."""
    net = _net()
    with torch.no_grad():
        roll = evaluate(net.policy, PLATFORM, episodes=6, seed=0, return_trajectories=True).rollout
    e, t = roll.shape
    per_axis = lambda x: x.permute(2, 0, 1, 3).reshape(3 * e, t, x.shape[-1])  # noqa: E731
    hidden = per_axis(roll["hidden_code"])
    data = TensorDict(observation_code=per_axis(roll["observation_code"]),
                      hidden_code=torch.cat([hidden, hidden.new_zeros(3 * e, t, 1)], -1),
                      action_code=per_axis(roll["action_code"]), mask=torch.ones(3 * e, t, dtype=torch.bool),
                      initial_hidden_code=torch.cat([torch.zeros(3 * e, t, 3), torch.ones(3 * e, t, 1)], -1),
                      batch_size=[3 * e, t])
    mmn = MooreMachine.from_rollouts(data, on_conflict="raise")
    assert len(mmn.conflicts) == 0 and mmn.n_states > 1
    assert minimize(mmn).verify(data).ok


def test_policy_resets_its_state_on_a_new_episode():
    net = _net()
    policy = net.policy
    obs = torch.randn(2, 6)
    td = TensorDict(observation=obs, prev_action=torch.zeros(2, 3), is_init=torch.tensor([[True], [False]]),
                    axis_machine={"state": torch.ones(2, 3, 3)}, batch_size=[2])
    out = policy(td)
    fresh, _, _ = net.step(obs[:1], torch.zeros(1, 3), None)
    carried, _, _ = net.step(obs[1:], torch.zeros(1, 3), torch.ones(1, 3, 3))
    torch.testing.assert_close(out["action"], torch.cat([fresh, carried]))


def test_bad_input_is_refused_by_name():
    net = _net()
    with pytest.raises(ValueError, match=r"'observation' \[B, 6\]"):
        net.step(torch.zeros(2, 5), torch.zeros(2, 3), None)
    with pytest.raises(ValueError, match=r"'observation' \[B, 6\]"):
        net.step(torch.zeros(2, 4, 6), torch.zeros(2, 4, 3), None)
    with pytest.raises(ValueError, match=r"state must be \[B, 3, 3\]"):
        net.step(torch.zeros(2, 6), torch.zeros(2, 3), torch.zeros(2, 3, 5))
    with pytest.raises(ValueError, match="'observation' of shape .* NaN"):
        net.step(torch.full((2, 6), float("nan")), torch.zeros(2, 3), None)
    with pytest.raises(ValueError, match="in_features 2"):
        AxisMooreNet(BalancedTernaryQuantizer.fit(torch.randn(50, 3), code_width=4), TINY)
    for field, value in (("state_units", 0), ("state_units", True), ("action_digits", 5), ("action_digits", 1.5),
                         ("bound", 0.0), ("bound", "2")):
        with pytest.raises(ValueError, match=field):
            AxisMooreNetConfig(**{field: value})


def test_checkpoint_round_trip_and_refusals(tmp_path):
    net = _net()
    path = tmp_path / "axis.pt"
    save_axis_machine(path, net, metrics={"R": 1.0})
    loaded, payload = load_axis_machine(path)
    obs = torch.randn(4, 6)
    torch.testing.assert_close(loaded.step(obs, torch.zeros(4, 3), None)[0], net.step(obs, torch.zeros(4, 3), None)[0])
    assert payload["metrics"] == {"R": 1.0}
    save_dobnet(tmp_path / "dobnet.pt", _teacher())
    with pytest.raises(CheckpointError, match="axis_moore_net"):
        load_axis_machine(tmp_path / "dobnet.pt")


@pytest.mark.slow  # 3-5 s: the quick subset stays near 90 s
def test_imitation_moves_the_machine_to_the_teacher_and_leaves_the_global_rng(tmp_path):
    teacher = load_pretrained("dobnet")  # a random net mixes the axes, which one machine per axis cannot follow
    oq = fit_axis_observation_quantizer(teacher, code_width=6, episodes=4, platform=PLATFORM)
    torch.manual_seed(0)
    net = AxisMooreNet(oq, TINY)
    torch.manual_seed(123)
    expected = torch.rand(1)
    before = _gap(net, teacher)
    torch.manual_seed(123)
    cfg = AxisImitationConfig(iterations=40, episodes=8, lr=1e-2, eval_every=20, eval_episodes=4)
    out = imitate_axis_machine(net, teacher, tmp_path, cfg, PLATFORM, logger="csv", progress=False)
    assert torch.equal(torch.rand(1), expected)  # the caller's generator is untouched
    after = _gap(net, teacher)
    assert after < 0.5 * before, (before, after)
    assert list((tmp_path / "logs").rglob("*.csv"))
    best = min(r["eval_R"] for r in out["history"])
    assert out["eval_R"] == best


@pytest.mark.parametrize("cfg", [CFG, replace(CFG, task_weight=0.5)], ids=["imitation", "with-task-loss"])
def test_imitation_resumes_to_the_same_weights(tmp_path, monkeypatch, cfg):
    teacher = _teacher()
    straight = _net()
    imitate_axis_machine(straight, teacher, tmp_path / "a", cfg, PLATFORM, logger=None, progress=False)
    original = loop_module.cosine_lr

    def interrupt(step, *args):
        if step == 3:
            raise KeyboardInterrupt
        return original(step, *args)

    resumed = _net()
    monkeypatch.setattr(loop_module, "cosine_lr", interrupt)
    with pytest.raises(KeyboardInterrupt):
        imitate_axis_machine(resumed, teacher, tmp_path / "b", cfg, PLATFORM, logger=None, progress=False)
    monkeypatch.setattr(loop_module, "cosine_lr", original)
    fresh = _net()
    imitate_axis_machine(fresh, teacher, tmp_path / "b", cfg, PLATFORM, logger=None, progress=False)
    for p, q in zip(straight.parameters(), fresh.parameters()):
        torch.testing.assert_close(p, q)


def test_imitation_config_refuses_bad_values():
    with pytest.raises(ValueError, match="iterations"):
        AxisImitationConfig(iterations=0)
    with pytest.raises(ValueError, match="lr_min"):
        AxisImitationConfig(lr=1e-3, lr_min=1e-2)
    for bad in (-0.1, float("nan"), True):
        with pytest.raises(ValueError, match="task_weight"):
            AxisImitationConfig(task_weight=bad)


def test_task_weight_adds_the_regulation_loss_of_the_same_rollout(tmp_path):
    """The first iteration's loss with ``task_weight`` w is the imitation loss plus w times the
    smooth regulation error of the very episodes the machine regulated."""
    teacher, cfg, losses = _teacher(), replace(CFG, iterations=1, eval_every=1), {}
    for w in (0.0, 2.0):
        out = imitate_axis_machine(_net(), teacher, tmp_path / str(w), replace(cfg, task_weight=w), PLATFORM,
                                   logger=None, progress=False)
        losses[w] = out["history"][0]["loss"]
    net, env = _net(), DisturbedPlatformEnv(cfg.episodes, PLATFORM, seed=cfg.seed * 1_000_003)
    with torch.no_grad():
        norms = closed_loop_norms(lambda o, a, s: net.step(o, a, s)[:2], env.reset()["observation"],
                                  env.disturbance_params, PLATFORM)
    task = regulation_loss(norms, regulation_window(PLATFORM.max_steps), temperature=0.05).item()
    assert task > 0
    assert losses[2.0] - losses[0.0] == pytest.approx(2.0 * task, rel=1e-4)


def test_axis_machine_policy_refuses_other_nets_and_bad_observations():
    from torchrl_a2.explain.platform import AxisMachineSource, record_axis_codes

    net = _net()
    records, _ = record_axis_codes(net, episodes=4, seed=0, platform=PLATFORM)
    reduced = minimize(MooreMachine.from_rollouts(records, on_conflict="raise"))
    other = AxisMooreNet(BalancedTernaryQuantizer.fit(torch.randn(400, 2), code_width=8, role="observation"), TINY)
    with pytest.raises(ValueError, match="observation codes have width 6 but the net writes width 8"):
        AxisMachineSource(other).machine_policy(reduced)
    policy = AxisMachineSource(net).machine_policy(reduced)  # one machine per axis of a [*B, 6] observation
    init = torch.ones(1, 1, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"'observation' of shape \[1, 5\]"):
        policy(TensorDict(observation=torch.zeros(1, 5), is_init=init, batch_size=[1]))
    with pytest.raises(ValueError, match="NaN"):
        policy(TensorDict(observation=torch.full((1, 6), float("nan")), is_init=init, batch_size=[1]))
    rows = [0, 4, 8]  # episode 0's x, y and z axis-episodes (axis-major rows)
    obs = records["observation"][rows, 0].T.reshape(1, 6)  # [q_x, q_y, q_z, v_x, v_y, v_z]
    td = policy(TensorDict(observation=obs, is_init=init, batch_size=[1]))
    torch.testing.assert_close(td["action"], records["action"][rows, 0].reshape(1, 3))  # the net's action
    assert td["machine_fallback"].shape == (1, 3)


def test_extraction_refuses_a_platform_of_another_saturation(tmp_path):
    from torchrl_a2.explain.extraction import extract_machine

    save_axis_machine(tmp_path / "axis.pt", _net())
    with pytest.raises(ValueError, match=r"action_bound is \[1.5, 1.5, 1.5\]"):
        extract_machine(tmp_path / "axis.pt", tmp_path / "m", {"episodes": 4, "key_episodes": 2},
                        platform={"action_bound": 1.5, "max_steps": 20}, progress=False)


@pytest.mark.slow  # 3-5 s: the quick subset stays near 90 s
def test_cli_explains_a_platform_net_as_its_own_code_source(tmp_path, capsys):
    """``torchrl-a2 explain --policy CHECKPOINT``: the one extraction path over the net's own codes on
    the platform's episodes; the saved explanation reloads and runs its machine per axis."""
    from tensordict import TensorDict

    from torchrl_a2.explain import Explanation
    from torchrl_a2.pipeline.cli import main

    save_axis_machine(tmp_path / "axis.pt", _net())
    args = ["explain", "--policy", str(tmp_path / "axis.pt"), "--episodes", "4", "--set", "key_episodes=2",
            "--set", "fidelity_episodes=2", "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "ex")]) == 0
    ex = Explanation.load(tmp_path / "ex")
    assert ex.summary["completion"]["complete"] and ex.summary["sizes"]["verified"]
    assert ex.summary["route"] == "machine_net" and 0.0 <= ex.fidelity["entry_agreement"] <= 1.0
    td = ex.machine_policy()(TensorDict(observation=torch.zeros(1, 6), is_init=torch.ones(1, 1, dtype=torch.bool),
                                        batch_size=[1]))
    assert td["action"].shape == (1, 3) and td["machine_fallback"].shape == (1, 3)
    assert main([*args, "--out", str(tmp_path / "ex2"), "--env", "CartPole-v1"]) == 2
    assert "explained on the platform's fixed-seed episodes" in capsys.readouterr().err
