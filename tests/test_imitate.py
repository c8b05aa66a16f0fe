import copy
import importlib

import pytest
import torch

from torchrl_a2.envs import DisturbedPlatformEnv, PlatformConfig
from torchrl_a2.evaluation import make_policy_env
from torchrl_a2.modules import DOBNet, DOBNetConfig, action_quantizer, hidden_quantizer, observation_quantizer
from torchrl_a2.modules.quantized import QuantizedDOBNet
from torchrl_a2.training.imitate import ImitationConfig, imitate

loop_module = importlib.import_module("torchrl_a2.training.loop")  # where the schedule reads cosine_lr
TINY = DOBNetConfig(hidden_size=8, head_cells=(8,), critic_cells=(8,), aux_horizons=())
CONFIG = PlatformConfig(max_steps=20)
CFG = ImitationConfig(rounds=3, episodes_per_round=8, updates_per_round=10, batch_size=8, lr=3e-3,
                      eval_every=3, eval_episodes=4, checkpoint_every=1)


def _pair(seed=1):
    torch.manual_seed(seed + 1000)  # the teacher too: not whatever the tests before left in the generator
    teacher = DOBNet(TINY, max_steps=20)
    torch.manual_seed(seed)
    student = QuantizedDOBNet(DOBNet(TINY, max_steps=20), observation_quantizer(6, 8, (16,), (16,), seed=0),
                              action_quantizer(seed=0), hidden_quantizer(8, 8, (16,), (16,), seed=0))
    return teacher, student


def _gap(student, teacher):
    env = make_policy_env(DisturbedPlatformEnv(8, CONFIG, seed=123), student.policy)
    with torch.no_grad():
        td = env.rollout(20, student.policy, break_when_any_done=False)
        ours = student.act(student.observe_sequence(td["observation"], td["prev_action"]), quantize=False)
        theirs = teacher.act(teacher.observe_sequence(td["observation"], td["prev_action"])[0])
    return (ours - theirs).pow(2).mean().item()


def test_observe_sequence_matches_step_by_step():
    _, student = _pair()
    obs, prev = torch.randn(3, 5, 6), torch.randn(3, 5, 3)
    for q in (student, student.with_hidden(None)):
        state, actions = None, []
        for t in range(5):
            action, state = q.step(obs[:, t], prev[:, t], state)
            actions.append(action)
        torch.testing.assert_close(q.act(q.observe_sequence(obs, prev)), torch.stack(actions, 1))


def test_imitate_moves_the_student_to_the_teacher_and_keeps_quantizers(tmp_path):
    teacher, student = _pair()
    frozen = {k: v.clone() for k, v in student.state_dict().items() if not k.startswith("net.")}
    teacher_before = copy.deepcopy(teacher.state_dict())
    before = _gap(student, teacher)
    out = imitate(student, teacher, tmp_path, CFG, CONFIG, logger="csv", progress=False)
    assert _gap(student, teacher) < 0.5 * before
    assert {"eval_R", "eval_reward"} <= set(out) and list((tmp_path / "logs").rglob("*.csv"))
    for k, v in student.state_dict().items():
        if k in frozen:
            torch.testing.assert_close(v, frozen[k])
    for k, v in teacher.state_dict().items():
        torch.testing.assert_close(v, teacher_before[k])


@pytest.mark.slow  # 3-5 s: the quick subset stays near 90 s
def test_imitate_resumes_to_the_same_weights(tmp_path, monkeypatch):
    teacher, straight = _pair()
    imitate(straight, teacher, tmp_path / "a", CFG, CONFIG, logger=None, progress=False)
    _, resumed = _pair()
    original, calls = loop_module.cosine_lr, {"n": 0}

    def interrupt(step, *args):
        calls["n"] += 1
        if step == 2 * CFG.updates_per_round:  # first update of the third round
            raise KeyboardInterrupt
        return original(step, *args)

    monkeypatch.setattr(loop_module, "cosine_lr", interrupt)
    with pytest.raises(KeyboardInterrupt):
        imitate(resumed, teacher, tmp_path / "b", CFG, CONFIG, logger=None, progress=False)
    monkeypatch.setattr(loop_module, "cosine_lr", original)
    _, fresh = _pair()
    imitate(fresh, teacher, tmp_path / "b", CFG, CONFIG, logger=None, progress=False)
    for p, q in zip(straight.parameters(), fresh.parameters()):
        torch.testing.assert_close(p, q)


def test_imitation_config_refuses_bad_values():
    with pytest.raises(ValueError, match="rounds"):
        ImitationConfig(rounds=0)
    with pytest.raises(ValueError, match="hidden_weight"):
        ImitationConfig(hidden_weight=-1.0)
