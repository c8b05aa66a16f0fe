"""Progress bars of long steps: they count what was done and change no result."""
import torch

from torchrl_a2.analysis import MooreMachine, minimize, synthetic_machine_data
from torchrl_a2.controllers import SaturatedPD
from torchrl_a2.core.progress import StepProgress
from torchrl_a2.envs import DisturbedPlatformEnv, PlatformConfig
from torchrl_a2.evaluation import evaluate


def test_evaluate_with_progress_counts_every_step_and_changes_nothing(capsys):
    config = PlatformConfig(max_steps=30)
    quiet = evaluate(SaturatedPD(), config, episodes=12, seed=3, batch_size=5)
    shown = evaluate(SaturatedPD(), config, episodes=12, seed=3, batch_size=5, progress=True)
    torch.testing.assert_close(quiet.regulation_error, shown.regulation_error)
    err = capsys.readouterr().err
    assert "evaluate" in err and "360/360" in err and "step/s" in err  # 12 episodes x 30 steps, with a rate


def test_step_progress_counts_a_batched_rollout():
    env = DisturbedPlatformEnv(4, PlatformConfig(max_steps=10), seed=0)
    bar = StepProgress(40, "demo", enabled=False)
    env.rollout(10, SaturatedPD(), break_when_any_done=False, callback=bar)
    assert bar.done == 36  # TorchRL skips the callback on the last step ...
    bar.finish_rollout(40)
    assert bar.done == 40  # ... which the rollout's end tops up


def test_minimize_with_progress_gives_the_same_machine(capsys):
    synth = synthetic_machine_data(n_states=6, n_actions=3, n_episodes=20, n_steps=30, seed=1)
    machine = MooreMachine.from_rollouts(synth.data)
    a, b = minimize(machine), minimize(machine, progress=True)
    assert (a.n_states, a.lower_bound) == (b.n_states, b.lower_bound) == (6, 6)
    assert "minimize" in capsys.readouterr().err


def test_explain_shows_each_long_step_with_a_rate_and_changes_nothing(capsys):
    from tensordict.nn import TensorDictModule, TensorDictSequential
    from torchrl.modules import GRUModule

    from torchrl_a2.envs.memory import ModularCountEnv
    from torchrl_a2.explain import ExplainConfig, ImitationConfig, explain
    from torchrl_a2.modules.moore_net import MooreMachineNetConfig

    torch.manual_seed(0)
    gru = GRUModule(input_size=2, hidden_size=8, in_keys=["observation", "h"], out_keys=["features", ("next", "h")])
    pick = TensorDictModule(lambda z: torch.nn.functional.one_hot(z.argmax(-1), 2).float(), ["logits"], ["action"])
    policy = TensorDictSequential(gru, TensorDictModule(torch.nn.Linear(8, 2), ["features"], ["logits"]), pick)
    config = ExplainConfig(episodes=4, fidelity_episodes=4, key_episodes=2, max_steps=20, observation_digits=2,
                           seed=0, restarts=1, net=MooreMachineNetConfig(2, (8,), (8,)),
                           imitation=ImitationConfig(rounds=1, anneal_rounds=0, episodes_per_round=4,
                                                     updates_per_round=1, batch_episodes=4))
    quiet = explain(policy, ModularCountEnv(4, seed=0), config, progress=False)
    assert capsys.readouterr().err == ""
    shown = explain(policy, ModularCountEnv(4, seed=0), config, progress=True)
    err = capsys.readouterr().err
    for part in ("imitate", "record", "complete", "fidelity"):
        assert part in err, part
    assert "step/s" in err
    assert shown.fidelity["agreement"] == quiet.fidelity["agreement"]
    assert shown.reduced.n_states == quiet.reduced.n_states
