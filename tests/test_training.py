import pytest
import torch
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import A2CLoss

from torchrl_a2.envs import DisturbedPlatformEnv, PlatformConfig
from torchrl_a2.evaluation import evaluate, make_policy_env
from torchrl_a2.modules import DOBNet, DOBNetConfig, load_dobnet
from torchrl_a2.presets import load_preset
from torchrl_a2.training import (ActorCriticConfig, BackpropConfig, DistillConfig, RecedingHorizonTeacher,
                                 backprop_finetune, distill, train_actor_critic)
from torchrl_a2.training.recipes import train_dobnet

TINY = DOBNetConfig(hidden_size=8, head_cells=(8,), critic_cells=(8,), aux_horizons=(0, 5))
TINY_DISTILL = DistillConfig(rounds=2, episodes_per_round=4, updates_per_round=2, batch_size=2, eval_every=1,
                             eval_episodes=4, teacher_horizon=20, checkpoint_every=1)


def test_actor_never_reads_disturbance():
    net = DOBNet(TINY)
    assert "disturbance" not in net.policy.in_keys and "disturbance" not in net.actor.in_keys
    assert "disturbance" in net.critic.in_keys


def test_sequential_equals_recurrent_and_tensor_api():
    net = DOBNet(TINY)
    env = make_policy_env(DisturbedPlatformEnv(3, seed=0), net.policy)
    td = env.rollout(20, net.policy)
    features, _ = net.observe_sequence(td["observation"], td["prev_action"])
    torch.testing.assert_close(net.act(features), td["action"])
    with set_recurrent_mode(True):
        again = net.policy(td.exclude("action", "action_mean", "features").clone())
    torch.testing.assert_close(again["action"], td["action"])


def test_a2c_loss_takes_the_dobnet():
    net = DOBNet(TINY)
    env = make_policy_env(DisturbedPlatformEnv(2, seed=0), net.actor)
    with torch.no_grad():
        td = env.rollout(10, net.actor)
    loss = A2CLoss(net.actor, net.critic)
    with set_recurrent_mode(True):
        out = loss(td)
    (out["loss_objective"] + out["loss_critic"]).backward()
    assert net.observer.gru.weight_ih_l0.grad.abs().sum() > 0


def test_teacher_near_optimal_on_short_horizon():
    env = DisturbedPlatformEnv(8, seed=0)
    td = env.reset()
    teacher = RecedingHorizonTeacher(env.config, horizon=30, first_iterations=400)
    u = teacher(td["observation"], td["step_count"], env.disturbance_params)
    assert u.abs().max() <= 2.0 + 1e-6
    with pytest.raises(ValueError, match="scalar mass"):
        RecedingHorizonTeacher(PlatformConfig(mass=((1, 0, 0), (0, 2, 0), (0, 0, 1))))


@pytest.mark.slow
def test_distill_is_deterministic_and_resumes(tmp_path, monkeypatch):
    a = DOBNet(TINY)
    torch.manual_seed(0)
    b = DOBNet(TINY)
    b.load_state_dict(a.state_dict())
    distill(a, tmp_path / "a", TINY_DISTILL, logger=None, progress=False)
    # interrupted after one round, then resumed: the same weights as the straight run
    one = DistillConfig(**{**TINY_DISTILL.__dict__, "rounds": 2})
    from torchrl_a2.training import DAggerPolicy
    calls = {"n": 0}
    original = DAggerPolicy.forward

    def interrupt(self, td):
        if self.beta < 1.0 and calls["n"] == 0:
            calls["n"] += 1
            raise KeyboardInterrupt
        return original(self, td)

    monkeypatch.setattr(DAggerPolicy, "forward", interrupt)
    with pytest.raises(KeyboardInterrupt):
        distill(b, tmp_path / "b", one, logger=None, progress=False)
    monkeypatch.setattr(DAggerPolicy, "forward", original)
    assert (tmp_path / "b" / "distill_state.pt").exists()
    c = DOBNet(TINY)
    distill(c, tmp_path / "b", one, logger=None, progress=False)
    for p, q in zip(a.parameters(), c.parameters()):
        torch.testing.assert_close(p, q)


@pytest.mark.slow  # 3-5 s: the quick subset stays near 90 s
def test_resume_refuses_other_config(tmp_path):
    distill(DOBNet(TINY), tmp_path, TINY_DISTILL, logger=None, progress=False)
    other = DistillConfig(**{**TINY_DISTILL.__dict__, "lr": 0.5})
    with pytest.raises(ValueError, match="lr"):
        distill(DOBNet(TINY), tmp_path, other, logger=None, progress=False)


@pytest.mark.slow
def test_backprop_lowers_the_loss(tmp_path):
    net = DOBNet(TINY)
    cfg = BackpropConfig(iterations=30, episodes=16, lr=3e-3, eval_every=30, eval_episodes=16, checkpoint_every=30)
    before = evaluate(net.policy, episodes=16, seed=cfg.eval_seed).summary()["reward"]["mean"]
    out = backprop_finetune(net, tmp_path, cfg, logger="csv", progress=False)
    assert out["eval_reward"] > before
    assert list((tmp_path / "logs").rglob("*.csv"))


@pytest.mark.slow  # 3-5 s: the quick subset stays near 90 s
def test_a2c_and_ppo_run(tmp_path):
    for algo in ("a2c", "ppo"):
        net = DOBNet(TINY)
        cfg = ActorCriticConfig(algorithm=algo, total_frames=80, envs=2, rollout_steps=20, eval_every=2,
                                eval_episodes=2, ppo_epochs=2)
        out = train_actor_critic(net.actor, net.critic, tmp_path / algo, cfg, eval_policy=net.policy, model=net,
                                 logger=None, progress=False)
        assert out["frames"] == 80 and "eval_R" in out
    with pytest.raises(ValueError, match="divide"):
        train_actor_critic(net.actor, net.critic, tmp_path / "x", ActorCriticConfig(rollout_steps=30), model=net)


@pytest.mark.slow
def test_a2c_collects_in_worker_processes_reproducibly(tmp_path):
    """``num_workers=2``: MultiSyncCollector batches of [envs, T]; the same seed, the same weights."""
    weights = []
    for run in ("a", "b"):
        torch.manual_seed(0)
        net = DOBNet(TINY)
        cfg = ActorCriticConfig(total_frames=160, envs=4, rollout_steps=20, eval_every=2, eval_episodes=2,
                                num_workers=2)
        threads = torch.get_num_threads()
        out = train_actor_critic(net.actor, net.critic, tmp_path / run, cfg, eval_policy=net.policy, model=net,
                                 logger=None, progress=False)
        assert out["frames"] == 160 and torch.get_num_threads() == threads
        weights.append({k: v.clone() for k, v in net.state_dict().items()})
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
    assert not torch.equal(weights[0]["observer.gru.weight_ih_l0"], DOBNet(TINY).state_dict()["observer.gru.weight_ih_l0"])
    from torchrl_a2.envs import PlatformConfig
    from torchrl_a2.training.a2c import _collector
    collector = _collector(cfg, PlatformConfig(), net.actor, 0, 80)
    try:  # the workers' [2, 20] batches join along the batch (platforms), never along time
        assert next(iter(collector)).shape == torch.Size([4, 20])
    finally:
        collector.shutdown()
    with pytest.raises(ValueError, match=r"envs \(3\) must be a multiple of num_workers \(2\)"):
        ActorCriticConfig(envs=3, num_workers=2)


@pytest.mark.slow
def test_train_recipe_writes_checkpoint(tmp_path):
    preset = load_preset("quick")
    preset["net"] = {"hidden_size": 8, "head_cells": [8], "critic_cells": [8], "aux_horizons": [0]}
    preset["train"]["stages"] = ["distill", "backprop"]  # the quick preset backprops alone
    preset["train"]["distill"] = {**TINY_DISTILL.__dict__}
    preset["train"]["backprop"] = {"iterations": 2, "episodes": 4, "eval_every": 2, "eval_episodes": 4}
    preset["evaluate"] = {"episodes": 8, "seed": 0}
    net, metrics = train_dobnet(preset, tmp_path, logger=None, progress=False)
    loaded, payload = load_dobnet(tmp_path / "dobnet.pt")
    assert payload["metrics"]["evaluation"]["episodes"] == 8
    assert payload["recipe"]["stages"] == ["distill", "backprop"]


@pytest.mark.slow
def test_coarse_codes_resume_to_the_same_net_and_refuse_bad_budgets(tmp_path, monkeypatch):
    from torchrl_a2.modules import action_quantizer
    from torchrl_a2.training import CoarseCodeConfig, train_coarse_codes
    from torchrl_a2.training import coarse

    cfg = CoarseCodeConfig(observation_code=3, hidden_code=4, pretrain_episodes=4, pretrain_steps=20, iterations=4,
                           ramp=2, episodes=4, eval_every=4, eval_episodes=4, checkpoint_every=2)

    def run(where):
        torch.manual_seed(0)
        return train_coarse_codes(DOBNet(TINY), action_quantizer(seed=0), where, cfg, logger=None, progress=False)

    straight, summary = run(tmp_path / "a")
    assert straight.hq.code_width == 4 and straight.oq.code_width == 3 and "eval_R" in summary
    original, calls = coarse.closed_loop_norms, {"n": 0}

    def interrupt(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 4:  # the pretraining recording, then iterations 1 and 2 (saved), then stop in 3
            raise KeyboardInterrupt
        return original(*args, **kwargs)

    monkeypatch.setattr(coarse, "closed_loop_norms", interrupt)
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path / "b")
    monkeypatch.setattr(coarse, "closed_loop_norms", original)
    resumed, _ = run(tmp_path / "b")
    for (name, p), q in zip(straight.named_parameters(), resumed.parameters()):
        torch.testing.assert_close(p, q, msg=name)
    for bad, match in (({"hidden_code": 0}, "coarse.hidden_code must be a positive int"),
                       ({"observation_code": 2.5}, "coarse.observation_code must be a positive int"),
                       ({"ramp": -1}, "coarse.ramp must be a non-negative int"),
                       ({"observation_code": 65}, r"coarse.observation_code \(65\) exceeds the 64 units of coarse.observation_cells"),
                       ({"hidden_code": 8, "hidden_cells": (4,)}, r"coarse.hidden_code \(8\) exceeds the 4 units")):
        with pytest.raises(ValueError, match=match):
            CoarseCodeConfig(**bad)
    with pytest.raises(ValueError, match=r"coarse.hidden_code \(9\) exceeds the 8 GRU units"):
        train_coarse_codes(DOBNet(TINY), action_quantizer(seed=0), tmp_path / "c",
                           CoarseCodeConfig(hidden_code=9, hidden_cells=(16,)), logger=None, progress=False)
