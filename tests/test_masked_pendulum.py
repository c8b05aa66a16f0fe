"""The continuous-action task: Pendulum-v1 with the angular velocity hidden, a GRU ``TanhNormal`` actor
trained by TorchRL's PPO (``benchmarks/train_recurrent_ppo.py --task masked_pendulum``), shipped as
``masked_pendulum_gru`` and explained as a Moore machine over levels of the torque.

Tiny budgets only: the full-size explanation is ``benchmarks/explain_policies.py --task masked_pendulum``.
"""
from __future__ import annotations

import math

import pytest
import torch
from torchrl.envs import ExplorationType, StepCounter, TransformedEnv, set_exploration_type
from torchrl.envs.utils import check_env_specs

from torchrl_a2.core.pretrained import pretrained_path, pretrained_payload
from torchrl_a2.envs.masked import masked_pendulum_env
from torchrl_a2.explain import ExplainConfig, ImitationConfig, explain
from torchrl_a2.explain.envs import policy_env
from torchrl_a2.modules.moore_net import MooreMachineNetConfig
from torchrl_a2.modules.recurrent_policies import episode_returns, load_recurrent_policy, with_recurrent_transforms

HELD_OUT_SEED = 777  # not a training, validation (5000) or test (10000) seed of the PPO script
EPISODES = 8


@pytest.fixture(autouse=True)
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # small nets: one thread is much faster on a small machine
    yield
    torch.set_num_threads(before)


def test_masked_pendulum_env_hides_the_velocity():
    env = masked_pendulum_env(num_envs=2, seed=0)
    check_env_specs(env)
    td = env.reset()
    assert td["observation"].shape == (2, 2)
    assert torch.allclose(td["observation"].pow(2).sum(-1), torch.ones(2), atol=1e-5)  # cos² + sin²: no velocity
    assert env.action_spec.space.low[0].item() == -2.0 and env.action_spec.space.high[0].item() == 2.0


def test_shipped_asset_is_a_small_weights_only_continuous_policy():
    path = pretrained_path("masked_pendulum_gru")
    assert path.stat().st_size < 100_000
    payload = torch.load(path, weights_only=True)
    assert payload["kind"] == "recurrent_policy" and payload["config"]["task"] == "masked_pendulum"
    assert payload["config"]["net"]["action_bounds"] == [[-2.0], [2.0]]
    assert payload["metrics"]["test"]["episodes"] >= 100


def test_deterministic_action_is_the_squashed_mean_in_bounds():
    policy, make_env = load_recurrent_policy("masked_pendulum_gru")
    env = with_recurrent_transforms(make_env(num_envs=4, seed=HELD_OUT_SEED), policy)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        td = env.rollout(20, policy, break_when_any_done=False)
    assert torch.allclose(td["action"], 2.0 * torch.tanh(td["loc"]), atol=1e-5)
    assert bool((td["action"].abs() <= 2.0).all())


def _random_returns(make_env) -> torch.Tensor:
    """Returns of uniformly random torques on the same episodes (the env's own random actions)."""
    torch.manual_seed(0)
    td = make_env(num_envs=EPISODES, seed=HELD_OUT_SEED).rollout(200, break_when_any_done=False)
    return td["next", "reward"].squeeze(-1).sum(-1)


def test_shipped_policy_beats_random_torques():
    policy, make_env = load_recurrent_policy("masked_pendulum_gru")
    returns = episode_returns(policy, with_recurrent_transforms(make_env(EPISODES, seed=HELD_OUT_SEED), policy), 200)
    random = _random_returns(make_env)
    # measured on the 100 test episodes of the PPO script: random -1194.5, the policy -173.8 (a swing-up)
    assert returns.mean().item() > random.mean().item() + 500
    assert returns.mean().item() > pretrained_payload("masked_pendulum_gru")["metrics"]["test"]["return_mean"] - 300


def _tiny_explanation():
    policy, make_env = load_recurrent_policy("masked_pendulum_gru")
    config = ExplainConfig(
        episodes=EPISODES, fidelity_episodes=EPISODES, key_episodes=4, max_steps=60, observation_digits=4,
        net=MooreMachineNetConfig(3, (16,), (16,)), restarts=1,
        imitation=ImitationConfig(rounds=1, episodes_per_round=EPISODES, updates_per_round=20,
                                  batch_episodes=EPISODES, anneal_rounds=0))
    env = TransformedEnv(make_env(num_envs=EPISODES, seed=0), StepCounter(60))  # 60-step episodes: a tiny budget
    return explain(policy, env, config, progress=False), make_env


@pytest.mark.slow  # 3-5 s: the quick subset stays near 90 s
def test_tiny_explanation_of_continuous_actions():
    ex, make_env = _tiny_explanation()
    f = ex.fidelity
    assert f["episodes"] == EPISODES and f["steps"] > 0
    assert 0.0 <= f["agreement_ci95"][0] <= f["agreement"] <= f["agreement_ci95"][1] <= 1.0
    assert 0.0 <= f["fallback"] <= 1.0
    for key in ("machine_return", "policy_return", "return_ratio"):
        assert math.isfinite(f[key]), key
    assert f["machine_return"] < 0 and f["policy_return"] < 0  # Pendulum's rewards are never positive
    assert ex.summary["config"]["action_levels"] == 9 and ex.reduced.n_states >= 1
    # the machine acts alone in the env: its torques are levels of the box [-2, 2]
    machine = ex.machine_policy()
    env = policy_env(make_env(num_envs=4, seed=HELD_OUT_SEED), machine)
    with torch.no_grad():
        td = env.rollout(60, machine, break_when_any_done=False)
    action = td["action"]
    levels = torch.linspace(-2.0, 2.0, 9)
    assert action.shape == (4, 60, 1) and bool((action.abs() <= 2.0).all())
    assert bool(((action - levels).abs().min(-1).values < 1e-5).all())
    assert torch.isfinite(td["next", "reward"]).all()


@pytest.mark.slow  # 3-5 s of PPO: the quick subset stays near 90 s
def test_a_machine_finetuned_on_pendulum_keeps_the_best_validated_weights_reproducibly():
    """PPO over the torque levels (a Box action) in the gym env itself: its validations run whole
    200-step episodes on the env the collector steps (which gymnasium's vector env then holds
    at their ends), the kept weights are the validated best, and the run is the same for the same seed."""
    from torchrl_a2.explain import TaskFinetuneConfig, finetune_on_task
    from torchrl_a2.explain.envs import read_env
    from torchrl_a2.modules import BalancedTernaryQuantizer
    from torchrl_a2.modules.moore_net import MooreMachineNet

    _, make_env = load_recurrent_policy("masked_pendulum_gru")
    env = make_env(num_envs=2, seed=0)
    actions = read_env(env, None, 3).actions
    oq = BalancedTernaryQuantizer.fit(torch.randn(64, 2).clamp(-1, 1), code_width=4, role="observation")
    cfg = TaskFinetuneConfig(iterations=4, window=20, lr=1e-3, critic_warmup=1, validate_every=2,
                             validation_episodes=2, gamma=0.9, reward_scale=0.1)
    states = []
    for _ in range(2):
        with torch.random.fork_rng():
            torch.manual_seed(0)
            net = MooreMachineNet(oq, actions, MooreMachineNetConfig(3, (16,), (16,)))
        history = finetune_on_task(net, env, "observation", "action", cfg, seed=5, max_steps=200, progress=False)
        states.append(net.state_dict())
    assert [h.get("iteration") for h in history[:-1]] == [0, 2, 4]
    kept = history[-1]
    assert kept["validation_return"] == max(h["validation_return"] for h in history[:-1]) < 0
    assert all(torch.equal(a, b) for a, b in zip(states[0].values(), states[1].values()))
