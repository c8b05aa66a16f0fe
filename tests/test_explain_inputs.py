"""explain() takes what users have (TorchRL recurrent and memoryless policies, plain, transformed and
batched envs, one-hot and categorical actions) and refuses bad input by name, writing nothing half-done.

Every explanation here runs a tiny config (one DAgger round of one update) unless the test checks the
machine itself: these tests check that the input is taken, not how well it is explained.
"""
import json
import os
from pathlib import Path

import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import Binary, Bounded, Categorical, Composite, MultiOneHot, Unbounded
from torchrl.envs import CatFrames, Compose, GymEnv, ObservationNorm, SerialEnv, StepCounter, TransformedEnv
from torchrl.modules import GRUModule, LSTMModule

from torchrl_a2.envs.memory import ModularCountEnv
from torchrl_a2.errors import ArtifactError
from torchrl_a2.explain import ExplainConfig, ExplainInputError, Explanation, ImitationConfig, explain
from torchrl_a2.modules.moore_net import MooreMachineNetConfig

ROOT = Path(__file__).resolve().parents[1]


def tiny(**kw) -> ExplainConfig:
    base = dict(episodes=4, fidelity_episodes=4, key_episodes=2, max_steps=20, observation_digits=2, seed=0,
                restarts=1, net=MooreMachineNetConfig(2, (8,), (8,)),
                imitation=ImitationConfig(rounds=1, anneal_rounds=0, episodes_per_round=4, updates_per_round=1,
                                          batch_episodes=4))
    base.update(kw)
    return ExplainConfig(**base)


def _head(n_actions: int, kind: str, lean: bool = False):
    torch.manual_seed(0)
    linear = torch.nn.Linear(8, n_actions)
    if lean:  # mostly the first action: CartPole's pole falls within about 10 steps, a short test
        with torch.no_grad():
            linear.bias[0] += 2.0
    linear = TensorDictModule(linear, ["features"], ["logits"])
    if kind == "one_hot":
        pick = TensorDictModule(lambda z: torch.nn.functional.one_hot(z.argmax(-1), n_actions).float(), ["logits"],
                                ["action"])
    else:
        pick = TensorDictModule(lambda z: z.argmax(-1), ["logits"], ["action"])
    return linear, pick


def lstm_policy(n_obs=2, n_actions=2, kind="one_hot", lean=False):
    torch.manual_seed(0)
    lstm = LSTMModule(input_size=n_obs, hidden_size=8, in_keys=["observation", "h", "c"],
                      out_keys=["features", ("next", "h"), ("next", "c")])
    return TensorDictSequential(lstm, *_head(n_actions, kind, lean))


def gru_policy(n_obs=2, n_actions=2, kind="one_hot", lean=False):
    torch.manual_seed(0)
    gru = GRUModule(input_size=n_obs, hidden_size=8, in_keys=["observation", "h"], out_keys=["features", ("next", "h")])
    return TensorDictSequential(gru, *_head(n_actions, kind, lean))


def echo_policy():
    """Memoryless: answers the symbol it sees (right on ModularCountEnv's first step only)."""
    return TensorDictModule(lambda o: o.clone(), ["observation"], ["action"])


def cartpole(**kw):
    return GymEnv("CartPole-v1", **kw)


CARTPOLE_STEPS = 30  # past its episodes' ends under the leaning policies: CartPole needs no step cap


def cli_policy():  # module:factory for the command line
    return gru_policy()


def cli_env():
    return ModularCountEnv(4, seed=0)


# ------------------------------------------------------------------ what it takes


@pytest.mark.parametrize("make", [
    pytest.param(lambda: (lstm_policy(), ModularCountEnv(4, seed=0)), id="lstm-one-hot-batch-4"),
    pytest.param(lambda: (gru_policy(6), TransformedEnv(ModularCountEnv(4, seed=0), Compose(
        ObservationNorm(loc=0.5, scale=2.0, in_keys=["observation"]),
        CatFrames(N=3, dim=-1, in_keys=["observation"])))), id="observation-norm-and-catframes"),
    pytest.param(lambda: (gru_policy(), ModularCountEnv((2, 2), seed=0)), id="batch-2x2"),
    pytest.param(lambda: (gru_policy(4, lean=True), cartpole()), id="gymenv-one-hot-unbatched"),
    pytest.param(lambda: (gru_policy(4, lean=True), SerialEnv(2, cartpole)), id="serialenv-one-hot"),
    pytest.param(lambda: (lstm_policy(4, kind="categorical", lean=True),
                          SerialEnv(2, lambda: cartpole(categorical_action_encoding=True))), id="serialenv-categorical"),
])
def test_recurrent_policies_and_envs_users_have_are_explained(make):
    policy, env = make()
    steps = CARTPOLE_STEPS if "CartPole" in str(env) else 20
    ex = explain(policy, env, tiny(max_steps=steps), progress=False)
    batch = max(int(env.batch_size.numel()), 1)
    assert ex.summary["memoryless"] is False and ex.summary["sizes"]["verified"]
    assert ex.summary["recorded_episodes"] % batch == 0 and ex.fidelity["episodes"] % batch == 0
    assert 0.0 <= ex.fidelity["agreement"] <= 1.0 and ex.reduced.n_states >= 1
    rollout = ex.records[1]
    cell = getattr(policy[0], "lstm", None) or policy[0].gru
    assert rollout["observation"].shape[-1] == cell.input_size  # what the policy reads (CatFrames: 3 x 2)
    if batch == 1:  # a single env's rollout stops at its episode's end, not at max_steps
        assert rollout.shape[1] == int(rollout["valid"].sum(1).max()) < steps


def test_a_categorical_action_in_an_unbatched_env():
    """A scalar action in an env with no batch (``reshape(*batch, ...)`` with an empty batch once failed)."""
    ex = explain(lstm_policy(4, kind="categorical", lean=True), cartpole(categorical_action_encoding=True),
                 tiny(max_steps=CARTPOLE_STEPS), progress=False)
    assert ex.summary["sizes"]["verified"]


@pytest.mark.slow  # 3-5 s: the quick subset stays near 90 s
def test_a_memoryless_policy_is_explained_as_a_memoryless_machine_and_the_report_says_so(tmp_path):
    config = tiny(episodes=16, fidelity_episodes=16, key_episodes=8, seed=2, net=MooreMachineNetConfig(2, (16,), (8,)),
                  imitation=ImitationConfig(rounds=3, anneal_rounds=1, episodes_per_round=16, updates_per_round=40,
                                            batch_episodes=16))
    ex = explain(echo_policy(), ModularCountEnv(16, seed=2), config, progress=False)
    assert ex.summary["memoryless"] is True and ex.summary["actions_emitted"] == 2
    assert ex.reduced.n_states == 2 and ex.fidelity["agreement"] == 1.0 and not ex.summary["warnings"]
    assert repr(ex).startswith("Explanation(memoryless policy: 2 states")
    report = (ex.save(tmp_path / "ex") / "report.md").read_text()
    assert "**Memoryless policy.**" in report and "this machine: 2 states, 2 actions emitted" in report


def test_a_memoryless_policy_whose_machine_grew_a_memory_is_warned_of():
    from torchrl_a2.explain import _memoryless_warning

    assert _memoryless_warning(True, 5, 2) is None and _memoryless_warning(False, 2, 2) is None
    assert "no recurrent state, yet its machine has 5 states for 2 actions" in _memoryless_warning(False, 5, 2)


# ------------------------------------------------------------------ what it refuses


def _with_spec(observation=None, action=None, batch=4):
    env = ModularCountEnv(batch, seed=0)
    if observation is not None:
        env.observation_spec = Composite(**observation, shape=(batch,))
    if action is not None:
        env.action_spec = action
    return env


class NanAfter(torch.nn.Module):
    """Answers the symbol it sees, but NaN from step ``t`` on (reads StepCounter's ``step_count``)."""

    def __init__(self, t: int):
        super().__init__()
        self.t = t

    def forward(self, observation, step_count):
        return torch.where(step_count >= self.t, torch.full_like(observation, float("nan")), observation)


def _nan_after(t: int):
    return TensorDictModule(NanAfter(t), ["observation", "step_count"], ["action"])


def _env_with_steps():
    return TransformedEnv(ModularCountEnv(4, seed=0), StepCounter())


B = 4
BAD = [
    ("wrong-action-key", lambda: (TensorDictSequential(*_head(2, "one_hot")[:1]), ModularCountEnv(B), {}),
     r"the policy writes \['logits'\], not the env's action key 'action'"),
    ("wrong-action-shape", lambda: (gru_policy(kind="categorical"), ModularCountEnv(B), {}),
     r"the policy's 'action' has shape \[\] a step, the env's OneHot action spec \[2\]"),
    ("nested-dict-observation", lambda: (echo_policy(), _with_spec({"observation": Composite(
        pos=Bounded(0.0, 1.0, shape=(B, 2)), vel=Bounded(0.0, 1.0, shape=(B, 2)), shape=(B,))}), {}),
     r"observation 'observation' is a Dict \(Composite\) of \['pos', 'vel'\]: only one float vector"),
    ("dict-observation-without-observation-key", lambda: (echo_policy(), _with_spec(
        {"pos": Bounded(0.0, 1.0, shape=(B, 2)), "vel": Bounded(0.0, 1.0, shape=(B, 2))}), {}),
     r"no 'observation' entry \(it has \['pos', 'vel'\]\): pass observation_key=.*CatTensors"),
    ("image-observation", lambda: (echo_policy(), _with_spec(
        {"pixels": Bounded(0, 255, shape=(B, 3, 8, 8), dtype=torch.uint8)}), {"observation_key": "pixels"}),
     r"observation 'pixels' has shape \[3, 8, 8\] and dtype torch.uint8: only a float vector"),
    ("multi-one-hot-action", lambda: (echo_policy(), _with_spec(action=MultiOneHot([2, 2], shape=(B, 4))), {}),
     r"action 'action' has a spec MultiOneHot of shape \[4\]: several discrete choices a step cannot be quantized"),
    ("binary-action", lambda: (echo_policy(), _with_spec(action=Binary(3, shape=(B, 3))), {}),
     r"action 'action' has a spec Binary of shape \[3\]: several discrete choices"),
    ("unbounded-action", lambda: (echo_policy(), _with_spec(action=Unbounded(shape=(B, 2))), {}),
     r"action 'action' has a spec Unbounded\w* of shape \[2\]: supported are one-hot and categorical"),
    ("categorical-action-of-shape-1", lambda: (echo_policy(), _with_spec(action=Categorical(2, shape=(B, 1))), {}),
     r"action 'action' has a spec Categorical of shape \[1\]: supported are .*a categorical of shape \[\]\)"),
    ("one-choice-action", lambda: (echo_policy(), _with_spec(action=Categorical(1, shape=(B,))), {}),
     r"action 'action' has a spec Categorical of shape \[\] that cannot be quantized: .*n >= 2"),
    ("empty-box-action", lambda: (echo_policy(), _with_spec(action=Bounded(0.0, 0.0, shape=(B, 1))), {}),
     r"action 'action' has a spec Bounded\w* of shape \[1\] that cannot be quantized: .*low < high"),
    ("infinite-box-action", lambda: (echo_policy(), _with_spec(action=Bounded(-float("inf"), float("inf"),
                                                                              shape=(B, 1))), {}),
     r"action 'action' is a Box with infinite bounds"),
    ("nan-first-action", lambda: (_nan_after(0), _env_with_steps(), {}),
     r"the policy wrote NaN or infinite values under 'action' \(8 of 8 entries\)"),
    ("nan-later-action", lambda: (_nan_after(3), _env_with_steps(), {}),
     r"the policy wrote NaN or infinite values under 'action' \(\d+ of \d+ entries\)"),
    ("episodes-never-end", lambda: (echo_policy(), ModularCountEnv(B, steps=10 ** 6), {"max_steps": 5}),
     r"no episode ended within max_steps=5: an env whose episodes never end needs a step cap"),
]


@pytest.mark.parametrize("make, match", [pytest.param(m, s, id=i) for i, m, s in BAD])
def test_bad_input_is_refused_naming_the_key_shape_or_spec(make, match, tmp_path):
    policy, env, kw = make()
    with pytest.raises(ExplainInputError, match=match):
        explain(policy, env, tiny(**kw), progress=False)


# ------------------------------------------------------------------ nothing half-done


@pytest.fixture(scope="module")
def small():
    return explain(gru_policy(), ModularCountEnv(4, seed=0), tiny(), progress=False)


def _another_run(path: Path) -> Path:
    (path / "stages").mkdir(parents=True)
    (path / "stages" / "train.json").write_text("{}")
    return path


def _files(path: Path) -> dict:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def test_save_refuses_a_folder_holding_another_run_and_leaves_it_as_it_was(small, tmp_path):
    run = _another_run(tmp_path / "run")
    with pytest.raises(ArtifactError, match=r"holds no explanation \(no explanation.json; it holds \['stages'\]\)"):
        Explanation.check_directory(run)
    with pytest.raises(ArtifactError, match="holds no explanation"):
        small.save(run)
    assert _files(run) == {"stages/train.json": b"{}"}
    assert [p.name for p in tmp_path.iterdir()] == ["run"]  # no temporary folder left beside it
    (tmp_path / "file").write_text("x")
    with pytest.raises(ArtifactError, match="is an existing file, not a directory"):
        small.save(tmp_path / "file")
    (tmp_path / "empty").mkdir()
    assert (small.save(tmp_path / "empty") / "explanation.json").is_file()  # an empty folder is taken


@pytest.mark.parametrize("fail", ["while-writing", "on-the-final-rename"])
def test_a_failed_save_keeps_the_previous_explanation_whole(small, tmp_path, monkeypatch, fail):
    import torchrl_a2.explain.explanation as module

    out = small.save(tmp_path / "ex")
    before = _files(out)
    if fail == "while-writing":
        monkeypatch.setattr(module, "atomic_write_text", lambda *a, **k: (_ for _ in ()).throw(OSError("disk full")))
    else:
        real, calls = os.replace, []

        def replace(src, dst):
            calls.append(dst)
            if len(calls) == 2:  # the new folder into place, after the old one was moved aside
                raise OSError("disk full")
            return real(src, dst)
        monkeypatch.setattr(module.os, "replace", replace)
    with pytest.raises(OSError, match="disk full"):
        small.save(out)
    monkeypatch.undo()
    assert _files(out) == before
    assert [p.name for p in tmp_path.iterdir()] == ["ex"]
    assert Explanation.load(out).reduced == small.reduced


CLI_CONFIG = ["--episodes", "4", "--max-steps", "20", "--no-progress", "--set", "observation_digits=2",
              "--set", "fidelity_episodes=4", "--set", "key_episodes=2", "--set", "restarts=1",
              "--set", "net.state_units=2", "--set", "net.cells=[8]", "--set", "net.action_cells=[8]",
              "--set", "imitation.rounds=1", "--set", "imitation.anneal_rounds=0",
              "--set", "imitation.episodes_per_round=4", "--set", "imitation.updates_per_round=1",
              "--set", "imitation.batch_episodes=4"]


def test_cli_refuses_a_bad_input_or_an_out_holding_another_run_or_config(tmp_path, monkeypatch, capsys):
    from torchrl_a2.pipeline.cli import main

    monkeypatch.syspath_prepend(str(ROOT))
    args = ["explain", "--policy", "tests.test_explain_inputs:cli_policy", "--env", "tests.test_explain_inputs:cli_env",
            *CLI_CONFIG]
    assert main([*args, "--max-steps", "5", "--out", str(tmp_path / "never")]) == 2  # a bad input writes nothing
    assert "no episode ended within max_steps=5" in capsys.readouterr().err and not (tmp_path / "never").exists()
    run = _another_run(tmp_path / "run")
    assert main([*args, "--out", str(run)]) == 1
    assert "holds no explanation" in capsys.readouterr().err and _files(run) == {"stages/train.json": b"{}"}
    assert main([*args, "--out", str(tmp_path / "ex")]) == 0
    record = json.loads((tmp_path / "ex" / "explanation.json").read_text())
    assert main([*args, "--seed", "1", "--out", str(tmp_path / "ex")]) == 2
    err = capsys.readouterr().err
    assert "holds an explanation of another config (differs in [" in err and "'seed'" in err
    assert json.loads((tmp_path / "ex" / "explanation.json").read_text()) == record
