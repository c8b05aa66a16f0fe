"""One quantized step: the TensorDict policy (rollouts, evaluation, extraction) and the tensor API
(distillation, imitation, backprop) run the same computation, for every combination of OQ, AQ, HQ."""
import itertools

import pytest
import torch

from torchrl_a2.envs import DisturbedPlatformEnv, PlatformConfig
from torchrl_a2.evaluation import make_policy_env
from torchrl_a2.modules import DOBNet, DOBNetConfig, action_quantizer, hidden_quantizer
from torchrl_a2.modules.quantization import BalancedTernaryQuantizer
from torchrl_a2.modules.quantized import QuantizedDOBNet
from torchrl_a2.training.quantize import closed_loop_hidden

PLATFORM = PlatformConfig(max_steps=20)
NET = DOBNetConfig(hidden_size=8, head_cells=(8,), critic_cells=(8,), aux_horizons=())


def _quantizers():
    gen = torch.Generator().manual_seed(0)
    return {"oq": BalancedTernaryQuantizer.fit(torch.randn(512, 6, generator=gen), 10, "observation"),
            "aq": action_quantizer(3, 3, seed=0),
            "hq": hidden_quantizer(8, 8, (16,), (16,), seed=0)}


COMBOS = list(itertools.product((False, True), repeat=3))


@pytest.mark.parametrize("use", COMBOS, ids=["".join(n for n, u in zip(("O", "A", "H"), c) if u) or "none"
                                               for c in COMBOS])
def test_policy_and_tensor_api_agree_on_the_same_episodes(use):
    torch.manual_seed(0)
    q = _quantizers()
    qnet = QuantizedDOBNet(DOBNet(NET, max_steps=20), *(q[k] if u else None for k, u in zip(("oq", "aq", "hq"), use)))
    env = make_policy_env(DisturbedPlatformEnv(6, PLATFORM, seed=5), qnet.policy)
    with torch.no_grad():
        td = env.rollout(20, qnet.policy, break_when_any_done=False)
        # The tensor API replayed on the rollout's own inputs: identical actions and states, step by step.
        state = None
        for t in range(20):
            action, state = qnet.step(td["observation"][:, t], td["prev_action"][:, t], state)
            assert torch.equal(action, td["action"][:, t]), t
            assert torch.equal(state, td["next", "recurrent_state"][:, t]), t
        # Over whole sequences (imitation): the same GRU features (fused nn.GRU without HQ: within rounding).
        features = qnet.observe_sequence(td["observation"], td["prev_action"])
        if use[2]:
            assert torch.equal(features, td["features"])
        else:
            torch.testing.assert_close(features, td["features"])
    for key in ("observation_code", "action_code", "hidden_code"):
        assert (key in td.keys()) == use[("observation_code", "action_code", "hidden_code").index(key)]


def test_closed_loop_hidden_records_the_state_before_hq():
    q = _quantizers()
    qnet = QuantizedDOBNet(DOBNet(NET, max_steps=20), q["oq"], q["aq"], q["hq"])
    states = closed_loop_hidden(qnet, 3, 7, PLATFORM)
    assert states.shape == (3 * 20, 8)
    env = make_policy_env(DisturbedPlatformEnv(3, PLATFORM, seed=7), qnet.policy)
    with torch.no_grad():
        td = env.rollout(20, qnet.policy, break_when_any_done=False)
    # HQ's reconstruction of the recorded raw states is what the rollout passed on.
    recon = q["hq"](states)[0].view(20, 3, 8).transpose(0, 1)
    torch.testing.assert_close(recon, td["next", "recurrent_state"][:, :, 0])
