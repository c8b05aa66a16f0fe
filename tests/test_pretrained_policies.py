"""The memory tasks and the shipped PPO-trained GRU policies (no training here: the assets are loaded).

Held-out episodes use seed 20_000: the training run used seeds 0 (training), 5_000 (validation) and
10_000 (its own test), see ``benchmarks/train_recurrent_ppo.py``.
"""
import pytest
import torch
from torchrl.data import Bounded
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.envs.utils import check_env_specs

from torchrl_a2.envs.masked import CARTPOLE_VISIBLE, SelectObservationEntries, masked_cartpole_env
from torchrl_a2.envs.memory import ModularCountEnv, minimal_moore_states
from torchrl_a2.modules.recurrent_policies import episode_returns, load_recurrent_policy, with_recurrent_transforms
from torchrl_a2.core.pretrained import RECURRENT_PRETRAINED, load_pretrained, pretrained_path, pretrained_payload

HELD_OUT_SEED = 20_000
# Measured on the shipped masked-CartPole policy: mean return of 20 episodes of seed 20_000 (500 is the cap).
MASKED_CARTPOLE_MEASURED = 500.0  # 20/20 episodes at the 500 cap (also 500/500 episodes of seed 30_000)
MASKED_CARTPOLE_MARGIN = 50.0


@pytest.mark.parametrize("n_symbols,modulus", [(2, 2), (3, 4)])
def test_modular_count_env_specs(n_symbols, modulus):
    env = ModularCountEnv(batch_size=3, n_symbols=n_symbols, modulus=modulus, steps=6, seed=0)
    check_env_specs(env)
    assert env.observation_spec["observation"].shape == (3, n_symbols)
    assert env.action_spec.shape == (3, modulus)


def test_modular_count_env_is_deterministic_given_its_seed():
    def observations(seed):
        env = ModularCountEnv(batch_size=4, steps=20, seed=seed)
        return env.rollout(45, break_when_any_done=False)["observation"]  # crosses two auto-resets

    assert torch.equal(observations(3), observations(3))
    assert not torch.equal(observations(3), observations(4))
    state = torch.random.get_rng_state()  # the env draws from its own generator, never the global one
    env = ModularCountEnv(batch_size=4, seed=3)
    env.reset()
    env.step(env.reset().set("action", torch.nn.functional.one_hot(torch.zeros(4, dtype=torch.long), 2)))
    assert torch.equal(torch.random.get_rng_state(), state)


def test_modular_count_env_time_limit_and_partial_reset():
    env = ModularCountEnv(batch_size=2, steps=3, seed=0)
    td = env.rollout(3, break_when_any_done=False)
    assert td["next", "truncated"].squeeze(-1).tolist() == [[False, False, True]] * 2
    assert not td["next", "terminated"].any()
    env.reset()
    reset = env.reset(env.full_done_spec.zero().update({"_reset": torch.tensor([[True], [False]])}))
    assert reset["observation"].shape == (2, 2) and not reset["done"].any()


def test_minimal_moore_states():
    assert minimal_moore_states(2, 2) == 2
    assert minimal_moore_states(4, 3) == 3
    assert minimal_moore_states(1, 7) == 1


def test_select_observation_entries_spec():
    env = masked_cartpole_env(num_envs=2, seed=0)
    check_env_specs(env)
    spec = env.observation_spec["observation"]
    assert isinstance(spec, Bounded) and spec.shape == (2, len(CARTPOLE_VISIBLE))
    assert torch.allclose(spec.space.high[0], torch.tensor([4.8, 0.41887903]))  # x and theta bounds kept
    plain = SelectObservationEntries([2, 0]).transform_observation_spec(
        Bounded(torch.tensor([-1.0, -2.0, -3.0]), torch.tensor([1.0, 2.0, 3.0]), shape=(3,)))
    assert plain.space.low.tolist() == [-3.0, -1.0]
    with pytest.raises(ValueError, match="out of range"):
        SelectObservationEntries([5]).transform_observation_spec(Bounded(-1.0, 1.0, shape=(3,)))


@pytest.mark.parametrize("name", RECURRENT_PRETRAINED)
def test_assets_are_small_weights_only_files(name):
    path = pretrained_path(name)
    assert path.stat().st_size < 100_000
    payload = torch.load(path, weights_only=True)
    assert payload["kind"] == "recurrent_policy" and payload["config"]["task"] in ("parity", "masked_cartpole", "masked_pendulum")
    assert payload["metrics"]["test"]["episodes"] >= 100


def test_parity_policy_is_correct_on_held_out_episodes():
    policy, make_env = load_recurrent_policy("parity_gru")
    env = with_recurrent_transforms(make_env(num_envs=50, seed=HELD_OUT_SEED), policy)
    returns = episode_returns(policy, env, max_steps=20)
    assert returns.sum().item() / (50 * 20) >= 0.99
    assert type(load_pretrained("parity_gru")) is type(policy)


def test_deterministic_exploration_picks_the_mode():
    policy = load_pretrained("parity_gru")
    env = with_recurrent_transforms(ModularCountEnv(batch_size=8, seed=HELD_OUT_SEED), policy)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        td = env.rollout(5, policy, break_when_any_done=False)
    assert torch.equal(td["action"].argmax(-1), td["logits"].argmax(-1))


def test_masked_cartpole_policy_return_on_held_out_episodes():
    policy, make_env = load_recurrent_policy("masked_cartpole_gru")
    env = with_recurrent_transforms(make_env(num_envs=20, seed=HELD_OUT_SEED), policy)
    returns = episode_returns(policy, env, max_steps=500)
    print(f"masked CartPole: mean return {returns.mean().item():.1f} on 20 episodes (seed {HELD_OUT_SEED})")
    assert returns.mean().item() >= MASKED_CARTPOLE_MEASURED - MASKED_CARTPOLE_MARGIN
    assert pretrained_payload("masked_cartpole_gru")["config"]["net"]["hidden_size"] == 32
