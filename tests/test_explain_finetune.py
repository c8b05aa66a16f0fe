"""A machine network finetuned on the task (PPO after imitation): it learns from the reward, keeps the
weights that return most, is deterministic, and leaves the global generator alone."""
import pytest
import torch

from torchrl_a2.envs.memory import MooreTaskEnv, MooreTaskOracle
from torchrl_a2.explain import ExplainConfig, ExplainInputError, ImitationConfig, TaskFinetuneConfig, explain
from torchrl_a2.explain.finetune import ChoiceDistribution, finetune_on_task
from torchrl_a2.modules import BalancedTernaryQuantizer
from torchrl_a2.modules.moore_net import ActionLevels, MooreMachineNet, MooreMachineNetConfig
from torchrl_a2.pipeline.cli import override_explain_config

#: "Say the symbol you see" over 3 symbols: memoryless, so one step's reward is all PPO needs.
REPEAT = ([[0, 1, 2]] * 3, [0, 1, 2])


def _env(seed=0):
    return MooreTaskEnv(*REPEAT, batch_size=16, steps=10, seed=seed)


def _net(seed=0):
    oq = BalancedTernaryQuantizer.fit(torch.eye(3).repeat(8, 1), code_width=3, role="observation")
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return MooreMachineNet(oq, ActionLevels("one_hot", n=3), MooreMachineNetConfig(3, (16,), (16,)))


FAST = TaskFinetuneConfig(iterations=12, lr=3e-3, critic_warmup=1, validate_every=3, validation_episodes=32,
                          gamma=0.0)


@pytest.mark.slow  # 5-7 s of PPO, twice: the quick subset stays under 90 s
def test_finetuning_raises_the_return_of_a_poor_machine_and_keeps_the_best_weights():
    net = _net()
    rng = torch.get_rng_state()
    history = finetune_on_task(net, _env(), "observation", "action", FAST, seed=0, max_steps=10, progress=False)
    assert torch.equal(torch.get_rng_state(), rng)  # the global generator is left as it was
    before, kept = history[0], history[-1]
    assert before["iteration"] == 0 and [h["iteration"] for h in history[1:-1]] == [3, 6, 9, 12]
    # a random 3-way answer is right a third of the time (about 3.3 of 10); finetuned it is right far more often
    assert before["validation_return"] < 6 < kept["validation_return"]
    best = max(history[1:-1], key=lambda h: h["validation_return"])
    assert kept["kept_weights_of_iteration"] == best["iteration"]
    assert kept["validation_return"] == best["validation_return"]
    again = _net()
    finetune_on_task(again, _env(), "observation", "action", FAST, seed=0, max_steps=10, progress=False)
    assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), again.state_dict().values()))


def test_weights_that_never_beat_the_imitated_ones_are_not_kept():
    net = _net()
    start = {k: v.clone() for k, v in net.state_dict().items()}
    # an actor rate too small to change a choice: nothing returns more than the start
    cfg = TaskFinetuneConfig(iterations=2, lr=1e-12, critic_warmup=0, validate_every=1, validation_episodes=16)
    history = finetune_on_task(net, _env(), "observation", "action", cfg, seed=0, max_steps=10, progress=False)
    assert history[-1]["kept_weights_of_iteration"] == 0
    assert history[-1]["validation_return"] == history[0]["validation_return"]
    assert all(torch.equal(start[k], v) for k, v in net.state_dict().items())
    assert finetune_on_task(net, _env(), "observation", "action", TaskFinetuneConfig(), progress=False) == []


@pytest.mark.parametrize("actions, action", [
    (ActionLevels.box([-2.0, 0.0], [2.0, 1.0], levels=3), torch.tensor([[2.0, 0.5], [-2.0, 0.0]])),
    (ActionLevels("one_hot", n=3), torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])),
    (ActionLevels("categorical", n=3), torch.tensor([2, 0])),
])
def test_a_choice_distribution_samples_env_actions_and_reads_them_back(actions, action):
    logits = torch.randn(2, actions.entries, actions.n_choices, generator=torch.Generator().manual_seed(0))
    d = ChoiceDistribution(logits, actions)
    index = actions.index_of(action)
    expected = torch.log_softmax(logits, -1).gather(-1, index.unsqueeze(-1)).squeeze(-1).sum(-1)
    assert torch.allclose(d.log_prob(action), expected)
    assert torch.equal(d.mode, actions.value(logits.argmax(-1)))
    sample = d.sample()
    assert sample.shape == action.shape and torch.isfinite(d.log_prob(sample)).all()


def test_a_bad_finetuning_config_is_refused_naming_the_field():
    with pytest.raises(ExplainInputError, match="finetune.lr must be > 0"):
        TaskFinetuneConfig(lr=0.0)
    with pytest.raises(ExplainInputError, match="finetune.iterations must be an int >= 0"):
        TaskFinetuneConfig(iterations=-1)
    with pytest.raises(ExplainInputError, match="finetune.gamma and lmbda must be in"):
        TaskFinetuneConfig(gamma=1.5)
    with pytest.raises(ExplainInputError, match="finetune.lr must be a finite number, got '1e-3'"):
        TaskFinetuneConfig(lr="1e-3")
    with pytest.raises(ExplainInputError, match="finetune.reward_scale must be a finite number"):
        TaskFinetuneConfig(reward_scale=float("inf"))
    with pytest.raises(ExplainInputError, match=r"critic_warmup \(5\) must be below iterations \(3\)"):
        TaskFinetuneConfig(iterations=3)
    config = override_explain_config(ExplainConfig(), ["finetune.iterations=9", "finetune.lr=2e-5"])
    assert config.finetune == TaskFinetuneConfig(iterations=9, lr=2e-5)
    with pytest.raises(ExplainInputError, match=r"finetune.minibatches \(4\) is more than the 3 steps"):
        finetune_on_task(_net(), MooreTaskEnv(*REPEAT, batch_size=1, steps=3, seed=0), "observation", "action",
                         TaskFinetuneConfig(iterations=1, critic_warmup=0, window=3), max_steps=3, progress=False)


def test_explain_finetunes_the_imitating_machine_and_says_so():
    oracle = MooreTaskOracle(*REPEAT)
    config = ExplainConfig(episodes=16, fidelity_episodes=16, key_episodes=8, max_steps=10, observation_digits=3,
                           restarts=1, net=MooreMachineNetConfig(3, (16,), (16,)),
                           imitation=ImitationConfig(rounds=2, episodes_per_round=16, updates_per_round=2,
                                                     batch_episodes=16, anneal_rounds=1),
                           finetune=TaskFinetuneConfig(iterations=2, critic_warmup=1, validate_every=1,
                                                           validation_episodes=16))
    ex = explain(oracle, _env(), config, progress=False)
    tuned = [h for h in ex.summary["imitation"] if h.get("finetune")]
    assert tuned[0]["iteration"] == 0 and "kept_weights_of_iteration" in tuned[-1]
    assert "finetuned on the env's reward (PPO)" in ex.summary["route_note"]
    assert ex.summary["config"]["finetune"]["iterations"] == 2


def test_episodes_ending_inside_a_window_restart_the_state_and_batches_differ_after_a_validation():
    """Episodes of 7 steps in windows of 10 (an episode ends mid-window, GAE bootstraps with gamma 0.9):
    the carried state is zero wherever an episode starts, and each batch after a validation has
    episodes of its own (the validation reseeds the shared env)."""
    from torchrl_a2.explain.finetune import _PPORecipe

    net, env = _net(), MooreTaskEnv(*REPEAT, batch_size=4, steps=7, seed=0)
    cfg = TaskFinetuneConfig(iterations=3, window=10, critic_warmup=1, validate_every=1, validation_episodes=4,
                             gamma=0.9)
    from torchrl_a2.explain.fidelity import episode_returns, run_episodes

    def validate() -> float:  # as finetune_on_task's: fixed-seed episodes on the same env
        return float(episode_returns(run_episodes(net.policy(), env, 4, 99, 10)[0]).double().mean())
    recipe = _PPORecipe(net, env, "observation", "action", cfg, seed=3, window=10, validate=validate)
    try:
        batches = []
        for i in range(3):
            batch = recipe.collect(i)
            assert torch.isfinite(batch["advantage"]).all()
            state = batch["moore_net", "state"][batch["is_init"].squeeze(-1)]
            assert len(state) >= 4 and bool((state == 0).all())  # every row starts twice in 10 steps
            batches.append(batch["observation"])
            assert 0 <= recipe.evaluate()["validation_return"] <= 7
    finally:
        recipe.close()
    assert not torch.equal(batches[1], batches[2]) and not torch.equal(batches[0], batches[1])
