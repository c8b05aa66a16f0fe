"""explain(policy, env): one extraction path for any recurrent TorchRL policy, checked against it."""
import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.data import Composite, Unbounded

from torchrl_a2.envs.memory import ModularCountEnv, MooreTaskOracle, minimal_moore_states
from torchrl_a2.explain import (ExplainConfig, ExplainInputError, Explanation, ImitationConfig, complete_machine,
                                explain, minimize_complete)
from torchrl_a2.explain.envs import policy_env, rollout_episodes
from torchrl_a2.modules.moore_net import MooreMachineNetConfig


def CountTeacher(modulus: int) -> MooreTaskOracle:
    """A recurrent policy that is right on every step of the running sum mod ``modulus``."""
    env = ModularCountEnv(1, modulus=modulus)
    return MooreTaskOracle(env.transitions, env.outputs)


def small_config(**kw) -> ExplainConfig:
    # seed 2: a training that learns parity at its first try (about half of the seeds do; explain()
    # restarts from other initial weights, up to ExplainConfig.restarts, where one does not)
    base = dict(episodes=32, fidelity_episodes=32, key_episodes=16, max_steps=30, observation_digits=2, seed=2,
                restarts=1,
                net=MooreMachineNetConfig(4, (32,), (16,)),
                # 360 updates at lr 6e-3: as sure as 800 at 3e-3 for this seed, in under half the time
                imitation=ImitationConfig(rounds=6, episodes_per_round=32, updates_per_round=60, batch_episodes=32,
                                          anneal_rounds=3, lr=6e-3))
    base.update(kw)
    return ExplainConfig(**base)


@pytest.fixture(scope="module")
def parity():
    return explain(CountTeacher(2), ModularCountEnv(16, seed=2), small_config(), progress=False)


def test_parity_policy_gets_its_minimal_machine_and_the_machine_reproduces_it(parity):
    assert parity.reduced.n_states == minimal_moore_states(2, 2) == 2 and parity.reduced.proven_minimal
    f = parity.fidelity
    assert f["agreement"] == 1.0 and f["fallback"] == 0.0 and f["machine_return"] == f["policy_return"] == 20.0
    assert f["agreement_ci95"] == [1.0, 1.0] and f["episodes"] == 32 and f["steps"] == 32 * 20
    assert parity.summary["completion"]["complete"] and not parity.summary["warnings"]


def test_the_machine_alone_holds_on_episodes_twice_as_long_as_any_recorded(parity):
    env = ModularCountEnv(16, steps=40, seed=123)
    machine = parity.machine_policy()
    td = rollout_episodes(policy_env(env, machine), machine, 32, 123, 50)
    accuracy = float(td["next", "reward"][td["valid"]].mean())
    assert td["valid"].sum(1).tolist() == [40] * 32 and accuracy >= 0.99


@pytest.mark.slow
def test_count_mod_three_policy_gets_its_minimal_machine():
    # explain()'s defaults find it too (80 s; benchmarks/explain_automata.py checks more automata so)
    env = ModularCountEnv(16, n_symbols=2, modulus=3, seed=0)
    config = ExplainConfig(max_steps=40, episodes=64, fidelity_episodes=32, key_episodes=16,
                           imitation=ImitationConfig(rounds=6, updates_per_round=60, lr=6e-3, anneal_rounds=3))
    ex = explain(CountTeacher(3), env, config, progress=False)
    assert ex.fidelity["agreement"] >= 0.99, ex.fidelity
    assert ex.reduced.n_states == minimal_moore_states(2, 3) == 3 and ex.reduced.proven_minimal


@pytest.mark.slow
def test_same_seed_same_machine_and_the_global_generator_is_left_alone(parity):
    state = torch.random.get_rng_state()
    again = explain(CountTeacher(2), ModularCountEnv(16, seed=2), small_config(), progress=False)
    assert torch.equal(torch.random.get_rng_state(), state)
    assert again.reduced == parity.reduced and again.key == parity.key and again.fidelity == parity.fidelity
    for a, b in zip(again.source.net.state_dict().values(), parity.source.net.state_dict().values()):
        assert torch.equal(a, b)


def test_save_load_round_trip_rebuilds_the_machine_policy(parity, tmp_path):
    out = parity.save(tmp_path / "ex")
    for name in ("explanation.json", "source.pt", "report.md", "machine/reduced.json", "machine/kmmn.json",
                 "machine/kmmn.dot"):
        assert (out / name).is_file(), name
    back = Explanation.load(out)
    assert back.reduced == parity.reduced and back.key == parity.key and back.fidelity == parity.fidelity
    env = ModularCountEnv(8, seed=5)
    runs = [rollout_episodes(policy_env(env, m), m, 8, 5, 30)["action"] for m in
            (parity.machine_policy(), back.machine_policy())]
    assert torch.equal(runs[0], runs[1])
    assert "agreement" in (out / "report.md").read_text()
    parity.save(out)  # a second save replaces the first whole
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="holds no explanation"):
        parity.save(tmp_path / "other")
    assert (tmp_path / "other" / "notes.txt").read_text() == "mine"


def test_complete_machine_refuses_a_source_that_disagrees_with_its_recording(parity):
    from torchrl_a2.analysis import MooreMachine

    codes, _ = parity.source.record(ModularCountEnv(8, seed=9), 8, 9, 30)
    mmn = MooreMachine.from_rollouts(codes)

    class Liar(type(parity.source)):
        def query(self, states, codes):
            nxt, act = super().query(states, codes)
            return -nxt, act

    with pytest.raises(RuntimeError, match="disagrees with its own recording"):
        complete_machine(mmn, Liar(parity.source.net))
    completed, info = complete_machine(mmn, parity.source)
    assert info["complete"] and minimize_complete(completed).n_states == 2


class OtherKeyPolicy(TensorDictModuleBase):
    in_keys, out_keys = ["observation"], ["my_action"]

    def forward(self, td):
        td.set("my_action", td["observation"])
        return td


def nan_policy():
    return TensorDictModule(lambda o: torch.full_like(o, float("nan")), ["observation"], ["action"])


@pytest.mark.parametrize("make, match", [
    (lambda: (OtherKeyPolicy(), ModularCountEnv(4), {}), "not the env's action key 'action'"),
    (lambda: (nan_policy(), ModularCountEnv(4), {}), "NaN or infinite"),
    (lambda: (CountTeacher(2), ModularCountEnv(4, steps=10 ** 6), {"max_steps": 5}), "no episode ended"),
    (lambda: (CountTeacher(2), ModularCountEnv(4), {"observation_key": "pixels"}), "no observation entry 'pixels'"),
    (lambda: (CountTeacher(2), "CartPole-v1", {}), "TorchRL EnvBase"),
    (lambda: (CountTeacher(2), ModularCountEnv(4), {"episodes": 0}), "episodes must be a positive int"),
    (lambda: (CountTeacher(2), ModularCountEnv(4), {"route": "magic"}), "route must be one of"),
])
def test_bad_input_is_refused_naming_the_problem(make, match):
    def build():
        policy, env, kw = make()
        return policy, env, small_config(**{"imitation": ImitationConfig(rounds=1, anneal_rounds=0, episodes_per_round=4,
                                                                         updates_per_round=1), **kw})
    with pytest.raises(ExplainInputError, match=match):
        policy, env, config = build()
        explain(policy, env, config, progress=False)


def test_image_and_unsupported_action_specs_are_refused_by_key():
    from torchrl.data import Bounded

    from torchrl_a2.explain.envs import read_env

    env = ModularCountEnv(2)
    env.observation_spec = Composite(observation=Bounded(0.0, 1.0, shape=(2, 3, 8, 8)), shape=(2,))
    with pytest.raises(ExplainInputError, match="only a float vector observation"):
        read_env(env)
    env = ModularCountEnv(2)
    env.action_spec = Unbounded(shape=(2, 2))
    with pytest.raises(ExplainInputError, match="supported are one-hot and categorical"):
        read_env(env)


def test_explain_runs_where_flush_to_zero_is_set(parity, tmp_path, flush_to_zero):
    net = Explanation.load(parity.save(tmp_path / "ex")).source.net  # a saved machine network: explain() does the rest
    ex = explain(CountTeacher(2), ModularCountEnv(16, seed=2), small_config(), machine_net=net, progress=False)
    assert ex.fidelity["agreement"] == 1.0, ex.fidelity
    assert ex.reduced.n_states == 2


def test_nothing_is_left_half_written_when_a_save_fails(parity, tmp_path, monkeypatch):
    out = parity.save(tmp_path / "ex")
    before = sorted(p.name for p in out.rglob("*"))

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr("torchrl_a2.explain.explanation.atomic_write_json", broken)
    with pytest.raises(OSError):
        parity.save(out)
    assert sorted(p.name for p in out.rglob("*")) == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".ex.")]
    assert np.array_equal(Explanation.load(out).reduced.state_group, parity.reduced.state_group)


def test_episode_counts_round_up_to_the_env_batch(parity):
    ex = explain(CountTeacher(2), ModularCountEnv(16, seed=2), small_config(episodes=20, fidelity_episodes=20,
                 key_episodes=10), machine_net=parity.source.net, progress=False)
    assert ex.summary["recorded_episodes"] == 32 and ex.fidelity["episodes"] == 32
    assert ex.summary["config"]["episodes"] == 20  # as asked; the counts used are beside it
    assert ex.fidelity["agreement"] == 1.0


def test_an_exploding_step_is_skipped_and_the_weights_stay_finite(monkeypatch):
    """A non-finite loss (an exploding unroll) skips its optimizer step: without the guard, Adam turns
    every weight NaN and the imitation keeps them (found on masked CartPole with 12 state units)."""
    import torchrl_a2.explain.imitate as imitate_module
    from torchrl_a2.explain import train_machine_net

    real, calls = imitate_module._sequence_loss, []

    def exploding(*args, **kwargs):
        calls.append(1)
        loss = real(*args, **kwargs)
        return loss * float("inf") if len(calls) == 2 else loss
    monkeypatch.setattr(imitate_module, "_sequence_loss", exploding)
    config = small_config(imitation=ImitationConfig(rounds=2, episodes_per_round=16, updates_per_round=3,
                                                    batch_episodes=16, anneal_rounds=1))
    net, history = train_machine_net(CountTeacher(2), ModularCountEnv(16, seed=2), config, progress=False)
    assert len(calls) == 6 and all(bool(torch.isfinite(p).all()) for p in net.parameters())


@pytest.mark.slow  # 8-15 s of training: the not-slow subset stays under 90 s
def test_keep_return_keeps_the_round_and_the_restart_whose_own_closed_loop_returned_most():
    """``imitation.keep="return"``: within a training, among the rounds where the policy acted on at
    most 1% of the steps (``beta ** round <= 0.01``), the weights of the round whose fresh episodes
    returned most; across restarts, the net that alone returned most on common validation episodes."""
    from torchrl_a2.explain import _validation_return, read_env, train_machine_net

    imitation = ImitationConfig(rounds=10, episodes_per_round=16, updates_per_round=4, batch_episodes=16,
                                anneal_rounds=1, keep="return")
    config, env = small_config(imitation=imitation, restarts=2, fidelity_episodes=16), ModularCountEnv(16, seed=2)
    net, history = train_machine_net(CountTeacher(2), env, config, progress=False)
    validation = []
    for k in range(2):
        rounds = [h for h in history if h["restart"] == k and "round" in h]
        kept = next(h for h in history if h["restart"] == k and "kept_weights_of_round" in h)
        eligible = [h for h in rounds if h["round"] > 0 and 0.5 ** h["round"] <= 0.01]
        assert [h["round"] for h in eligible] == [7, 8, 9]
        best = max(reversed(eligible), key=lambda h: h["return_before"])  # the last of equal returns
        assert kept["return"] == best["return_before"] and kept["kept_weights_of_round"] == best["round"] - 1
        assert kept["agreement"] == best["agreement_before"]
        # parity pays 1 a right step: at most 30 a 30-step episode
        assert all(0 <= h["return_before"] <= 30 for h in rounds)
        validation += [h["validation_return"] for h in history if h["restart"] == k and "validation_return" in h]
    assert len(validation) == 2
    iface = read_env(env, None, config.action_levels)
    assert _validation_return(net, env, iface, config) == max(validation)


def test_keep_return_is_refused_where_no_round_is_the_nets_own_closed_loop():
    with pytest.raises(ExplainInputError, match="imitation.keep must be one of"):
        ImitationConfig(keep="loss")
    with pytest.raises(ExplainInputError, match=r"beta \*\* r <= 0.01\): none of 6 rounds with beta 0.5"):
        ImitationConfig(rounds=6, keep="return")  # round 7 is the first at 0.5 ** r <= 1%
    assert ImitationConfig(rounds=8, keep="return").keep == "return"
    assert ImitationConfig(rounds=3, beta=0.1, anneal_rounds=2, keep="return")  # 0.1 ** 2: 1% exactly
