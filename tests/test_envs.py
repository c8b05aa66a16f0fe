import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import GymWrapper
from torchrl.envs.utils import check_env_specs

from torchrl_a2.envs import DisturbedPlatformEnv, PlatformConfig, SinusoidalDisturbance, platform_step


def test_check_env_specs_and_truncation():
    env = DisturbedPlatformEnv(batch_size=3, seed=0)
    check_env_specs(env)
    td = env.rollout(200, break_when_any_done=False)
    assert td.shape == (3, 200)
    assert not td["next", "truncated"][:, :-1].any()
    assert td["next", "truncated"][:, -1].all() and not td["next", "terminated"].any()
    # reward is -||x|| of the state after the step
    torch.testing.assert_close(td["next", "reward"].squeeze(-1), -td["next", "observation"].norm(dim=-1))


def test_dynamics_zero_order_hold_exact():
    dt, f = 0.05, torch.tensor([[1.0, -2.0, 0.5]])
    q, v = platform_step(torch.zeros(1, 3), torch.ones(1, 3), f, dt, torch.eye(3) / 2.0)  # mass 2
    torch.testing.assert_close(v, 1.0 + dt * f / 2)
    torch.testing.assert_close(q, dt * 1.0 + dt * dt / 2 * f / 2)


def test_gravity_and_inertia_matrix():
    cfg = PlatformConfig(mass=((2.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 4.0)), gravity=(0.0, 0.0, 1.0))
    env = DisturbedPlatformEnv(1, cfg, seed=0)
    td = env.reset()
    d = td["disturbance"]
    td["action"] = torch.zeros(1, 3)
    out = env.step(td)["next"]
    acc = (out["observation"][:, 3:] - td["observation"][:, 3:]) / cfg.dt
    expected = (d - torch.tensor([[0.0, 0.0, 1.0]])) / torch.tensor([[2.0, 1.0, 4.0]])
    torch.testing.assert_close(acc, expected, atol=1e-4, rtol=1e-4)


def test_action_saturated_and_prev_action():
    env = DisturbedPlatformEnv(2, seed=1)
    td = env.reset()
    td["action"] = torch.tensor([[5.0, -5.0, 1.0], [0.0, 0.0, -3.0]])
    out = env.step(td)["next"]
    torch.testing.assert_close(out["prev_action"], torch.tensor([[2.0, -2.0, 1.0], [0.0, 0.0, -2.0]]))


def test_bad_actions_refused():
    env = DisturbedPlatformEnv(2, seed=0)
    td = env.reset()
    td["action"] = torch.full((2, 3), float("nan"))
    with pytest.raises(ValueError, match="NaN"):
        env.step(td)
    td = env.reset()
    td.set("action", torch.zeros(2, 3))
    env2 = DisturbedPlatformEnv(2, seed=0)
    bad = TensorDict(action=torch.zeros(2, 4), batch_size=[2])
    with pytest.raises(ValueError, match=r"shape \(2, 3\)"):
        env2._step(bad)


@pytest.mark.parametrize("kwargs,field", [
    (dict(dt=-0.1), "dt"), (dict(action_bound=0.0), "action_bound"), (dict(mass=-1.0), "mass"),
    (dict(initial_position=(1.0, -1.0)), "initial_position"), (dict(max_steps=0), "max_steps"),
])
def test_invalid_platform_config(kwargs, field):
    with pytest.raises(ValueError, match=field):
        PlatformConfig(**kwargs)


@pytest.mark.parametrize("kwargs,field", [
    (dict(period=(0.0, 2.0)), "period"), (dict(amplitude=(3.0, 2.0)), "amplitude"),
    (dict(num_sinusoids=0), "num_sinusoids"), (dict(num_sinusoids=(3, 2)), "num_sinusoids"),
])
def test_invalid_disturbance(kwargs, field):
    with pytest.raises(ValueError, match=field):
        SinusoidalDisturbance(**kwargs)


def test_default_disturbance_ranges_and_formula():
    s = SinusoidalDisturbance()
    p = s.sample(5000, torch.Generator().manual_seed(0))
    assert p["amplitude"].min() >= 2.6 and p["amplitude"].max() <= 3.0
    assert p["period"].min() >= 2.0 and p["period"].max() <= 4.0
    t = torch.full((5000,), 0.7)
    expected = p["amplitude"][..., 0] * torch.sin(math.pi / p["period"][..., 0] * 0.7 + p["phase"][..., 0])
    torch.testing.assert_close(s.value(p, t), expected)


def test_sum_of_sinusoids_random_count():
    s = SinusoidalDisturbance(num_sinusoids=(1, 3))
    p = s.sample(2000, torch.Generator().manual_seed(0))
    active = (p["amplitude"] > 0).sum(-1)
    assert set(active.unique().tolist()) == {1, 2, 3}
    env = DisturbedPlatformEnv(4, PlatformConfig(disturbance=s), seed=0)
    check_env_specs(env)


def test_seeding_and_partial_reset():
    a, b = DisturbedPlatformEnv(4, seed=7), DisturbedPlatformEnv(4, seed=7)
    torch.testing.assert_close(a.reset()["observation"], b.reset()["observation"])
    torch.testing.assert_close(a.disturbance_params["phase"], b.disturbance_params["phase"])
    c = DisturbedPlatformEnv(4, seed=8)
    assert not torch.allclose(c.reset()["observation"], a.reset()["observation"])
    env = DisturbedPlatformEnv(3, seed=0)
    td = env.rollout(5)
    before = env.disturbance_params.clone()
    last = td[:, -1]["next"].exclude("reward").clone()
    last["_reset"] = torch.tensor([[True], [False], [False]])
    reset = env.reset(last)
    assert reset["step_count"].squeeze(-1).tolist() == [0, 5, 5]
    assert not torch.equal(env.disturbance_params["phase"][0], before["phase"][0])
    torch.testing.assert_close(env.disturbance_params["phase"][1:], before["phase"][1:])
    torch.testing.assert_close(reset["observation"][1:], td["next", "observation"][1:, -1])
    # the untouched rows keep stepping from where they were
    reset["action"] = torch.zeros(3, 3)
    assert env.step(reset)["next", "step_count"].squeeze(-1).tolist() == [1, 6, 6]


def test_gymnasium_same_trajectory_as_torchrl():
    actions = torch.rand(200, 3, generator=torch.Generator().manual_seed(1)) * 5 - 2.5
    tenv = DisturbedPlatformEnv(1, seed=11)
    td = tenv.reset()
    states, rewards = [], []
    for a in actions:
        td["action"] = a.view(1, 3)
        td = tenv.step(td)
        states.append(td["next", "observation"][0].clone())
        rewards.append(td["next", "reward"].item())
        td = td["next"].clone()
    # In newtons, as the TorchRL env; normalized (the default), a / bound: bound 2 keeps it bit-exact.
    for kwargs, scale in (({"normalize_action": False}, 1.0), ({}, 0.5)):
        genv = gym.make("torchrl_a2/DisturbedPlatform-v0", **kwargs)
        obs, info = genv.reset(seed=11)
        for k, a in enumerate(actions):
            obs, r, term, trunc, info = genv.step(a.numpy() * scale)
            np.testing.assert_array_equal(obs["observation"], states[k].numpy())  # one step function: bit-identical
            assert r == pytest.approx(rewards[k], abs=1e-5)
            assert obs in genv.observation_space
        assert trunc and not term
        with pytest.raises(ValueError, match="shape"):
            genv.step(np.zeros(4, dtype=np.float32))
        with pytest.raises(RuntimeError, match="episode ended.*call reset"):
            genv.unwrapped.step(np.zeros(3, dtype=np.float32))


def test_gymnasium_options_and_wrapper():
    genv = gym.make("torchrl_a2/DisturbedPlatform-v0")
    params = {"amplitude": np.full((3, 1), 2.8), "period": np.full((3, 1), 3.0), "phase": np.zeros((3, 1))}
    obs, info = genv.reset(seed=0, options={"initial_state": np.zeros(6), "disturbance_params": params})
    assert np.allclose(obs["observation"], 0) and np.allclose(info["disturbance"], 0)
    wrapped = GymWrapper(genv.unwrapped)
    td = wrapped.rollout(3)
    assert td["observation"].shape == (3, 6) and td["prev_action"].shape == (3, 3)
    with pytest.raises(ValueError, match="initial_position range"):
        genv.reset(options={"initial_state": np.full(6, 5.0)})
    with pytest.raises(ValueError, match="amplitudes sum to more"):
        genv.reset(options={"disturbance_params": {**params, "amplitude": np.full((3, 1), 9.0)}})
    with pytest.raises(ValueError, match="unknown reset option.*'initial_sate'"):
        genv.reset(options={"initial_sate": np.zeros(6)})


def test_disturbance_value_over_a_time_grid_matches_pointwise():
    s = SinusoidalDisturbance(num_sinusoids=(1, 3))
    p = s.sample(5, torch.Generator().manual_seed(0))
    t = torch.rand(5, 7) * 10
    grid = s.value(p, t)
    assert grid.shape == (5, 7, 3)
    for k in range(7):
        torch.testing.assert_close(grid[:, k], s.value(p, t[:, k]))


@pytest.mark.parametrize("size", [3, [3], (3,), torch.Size([3])])
def test_batch_size_as_torchrl_envs_take_it(size):
    env = DisturbedPlatformEnv(size, seed=0)
    assert env.batch_size == torch.Size([3]) and env.rollout(2).shape == (3, 2)


@pytest.mark.parametrize("size, match", [(0, "positive int"), ([2, 2], "one-dimensional"), (True, "positive int"),
                                         ("4", "positive int"), ([0], "positive int")])
def test_bad_batch_size_refused(size, match):
    with pytest.raises(ValueError, match=match):
        DisturbedPlatformEnv(size)
