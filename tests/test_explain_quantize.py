"""The ``quantize`` route: the policy itself with OQ and HQ inserted, finetuned, as its own finite
machine (completed by querying it, minimized exactly), checked against the unquantized policy."""
import pytest
import torch
from tensordict.nn import TensorDictModule

from torchrl_a2.envs.memory import ModularCountEnv
from torchrl_a2.errors import ArtifactError
from torchrl_a2.explain import ExplainConfig, ExplainInputError, Explanation, QuantizeConfig, explain
from torchrl_a2.explain.envs import policy_env, rollout_episodes
from torchrl_a2.modules.recurrent_policies import load_recurrent_policy

from test_explain_inputs import gru_policy, lstm_policy


def config(**kw) -> ExplainConfig:
    base = dict(route="quantize", episodes=32, fidelity_episodes=32, key_episodes=4, max_steps=30, observation_digits=2,
                seed=0, quantize=QuantizeConfig(hidden_digits=4, rounds=1, episodes_per_round=16, updates_per_round=5,
                                                batch_windows=16, window=8))
    base.update(kw)
    return ExplainConfig(**base)


@pytest.fixture(scope="module")
def parity():
    policy, make_env = load_recurrent_policy("parity_gru")
    env = make_env(num_envs=16, seed=0)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    return policy, env, explain(policy, env, config(), progress=False), before


def test_parity_policy_quantized_is_the_minimal_two_state_machine(parity):
    policy, env, ex, _ = parity
    s = ex.summary
    assert s["route"] == "quantize" and "inserted" in s["route_note"]
    assert s["completion"]["complete"] and s["sizes"]["proven_minimal"] and s["sizes"]["verified"]
    assert ex.reduced.n_states == 2  # parity of the symbols seen: the minimal Moore machine has 2 states
    f = ex.fidelity
    assert f["agreement"] == 1.0 and f["fallback"] == 0.0 and f["machine_return"] == f["policy_return"]


def test_the_users_policy_is_left_as_it_was(parity):
    policy, _, ex, before = parity
    assert all(torch.equal(before[k], v) for k, v in policy.state_dict().items())
    assert ex.source.core is not policy and ex.summary["timing"]["finetune_s"] > 0


def test_saved_quantize_explanation_runs_its_machine_without_the_policy(parity, tmp_path):
    policy, env, ex, _ = parity
    ex.save(tmp_path / "q")
    back = Explanation.load(tmp_path / "q")
    assert back.summary["route"] == "quantize" and back.reduced.n_states == ex.reduced.n_states
    runs = []
    for e in (ex, back):
        machine = e.machine_policy()
        runs.append(rollout_episodes(policy_env(env, machine), machine, 16, 123, 30)["action"])
    assert torch.equal(runs[0], runs[1])
    with pytest.raises(ArtifactError, match="not the policy's layers"):
        back.source.record(env, 16, 0, 30)


def test_same_seed_same_machine(parity):
    policy, env, a, _ = parity
    b = explain(policy, env, config(), progress=False)
    assert a.reduced == b.reduced and a.key == b.key
    assert a.summary["imitation"] == b.summary["imitation"] and a.fidelity == b.fidelity


@pytest.mark.slow  # about 10 s: Pendulum's episodes are 200 steps
def test_continuous_actions_are_rounded_to_their_levels():
    policy, make_env = load_recurrent_policy("masked_pendulum_gru")
    env = make_env(num_envs=4, seed=0)
    quick = QuantizeConfig(hidden_digits=4, rounds=1, episodes_per_round=4, updates_per_round=2, batch_windows=8,
                           window=8)
    ex = explain(policy, env, config(episodes=4, fidelity_episodes=4, key_episodes=2, max_steps=200, action_levels=3,
                                     observation_digits=4, quantize=quick), progress=False)
    assert ex.summary["completion"]["finite_codes"] and ex.summary["sizes"]["verified"]
    actions = ex.records[1]["action"][ex.records[1]["valid"]]
    assert set(actions.unique().tolist()) <= {-2.0, 0.0, 2.0}
    assert 0.0 <= ex.fidelity["agreement"] <= 1.0 and ex.fidelity["fallback"] <= 1.0


@pytest.mark.slow  # 3-5 s: the quick subset stays near 90 s
def test_an_lstm_is_quantized_with_its_cell_state():
    env = ModularCountEnv(4, seed=0)
    ex = explain(lstm_policy(), env, config(episodes=8, fidelity_episodes=8, key_episodes=2), progress=False)
    assert ex.source.hq.in_features == 2 * 8  # h and c of 8 units, coded together
    assert ex.summary["completion"]["complete"] and ex.summary["sizes"]["verified"]
    assert ex.fidelity["fallback"] == 0.0  # complete: every recorded code is answered from every state


class _Skip(torch.nn.Module):
    """A head reading the RNN's output and the observation itself (a skip connection)."""

    def __init__(self):
        super().__init__()
        self.linear = torch.nn.Linear(8 + 2, 2)

    def forward(self, features, observation):
        logits = self.linear(torch.cat([features, observation], -1))
        return torch.nn.functional.one_hot(logits.argmax(-1), 2).float()


def test_what_the_route_cannot_quantize_is_refused_by_name():
    from tensordict.nn import TensorDictSequential
    from torchrl.modules import GRUModule

    env = ModularCountEnv(4, seed=0)
    gru = GRUModule(input_size=2, hidden_size=8, in_keys=["observation", "h"], out_keys=["features", ("next", "h")])
    skip = TensorDictSequential(gru, TensorDictModule(_Skip(), ["features", "observation"], ["action"]))
    with pytest.raises(ExplainInputError, match=r"after the RNN \(TensorDictModule\) reads the observation"):
        explain(skip, env, config(), progress=False)
    memoryless = TensorDictModule(torch.nn.Linear(2, 2), ["observation"], ["action"])
    with pytest.raises(ExplainInputError, match="exactly one torchrl GRUModule or LSTMModule.*route='machine_net'"):
        explain(memoryless, env, config(), progress=False)
    with pytest.raises(ExplainInputError, match="machine_net= is the machine_net route's"):
        explain(gru_policy(), env, config(), machine_net=object(), progress=False)
    with pytest.raises(ExplainInputError, match="quantize.hidden_digits must be a positive int"):
        QuantizeConfig(hidden_digits=0)
    with pytest.raises(ExplainInputError, match="route must be one of"):
        ExplainConfig(route="qbn")


def test_the_command_line_takes_the_route_and_its_settings(capsys):
    import json

    from torchrl_a2.pipeline.cli import main

    assert main(["explain", "--policy", "parity_gru", "--out", "unused", "--route", "quantize", "--print-config",
                 "--set", "quantize.hidden_digits=5"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["route"] == "quantize" and printed["quantize"]["hidden_digits"] == 5
    assert main(["explain", "--policy", "parity_gru", "--out", "unused", "--print-config",
                 "--set", "quantize.hidden_digits=0"]) == 2
    assert "quantize.hidden_digits must be a positive int" in capsys.readouterr().err
