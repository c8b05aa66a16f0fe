"""insert_quantizers / strip_quantizers on the DOB-net and on hand-built GRU and LSTM policies."""
import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import (
    ActorValueOperator,
    GRUModule,
    IndependentNormal,
    LSTMModule,
    ProbabilisticActor,
    ValueOperator,
    set_recurrent_mode,
)
from torchrl.objectives import A2CLoss
from torchrl.objectives.value import GAE

from torchrl_a2.envs import DisturbedPlatformEnv, PlatformConfig
from torchrl_a2.evaluation import make_policy_env
from torchrl_a2.modules.graph import find_quantizers, insert_quantizers, policy_keys, strip_quantizers
from torchrl_a2.modules import (
    DOBNet,
    DOBNetConfig,
    QuantizedRNNModule,
    QuantizerModule,
    action_quantizer,
    hidden_quantizer,
    observation_quantizer,
)

torch.set_num_threads(1)
H = 16
SHORT = PlatformConfig(max_steps=6)  # episodes end inside a rollout: mid-batch is_init resets


def _net(seed=0):
    torch.manual_seed(seed)
    return DOBNet(DOBNetConfig(hidden_size=H, head_cells=(16,), aux_horizons=()))


def _quantizers(seed=0):
    return dict(observation=observation_quantizer(code_width=8, encoder_cells=(16, 16), decoder_cells=(16,), seed=seed),
                action=action_quantizer(seed=seed + 1),
                hidden=hidden_quantizer(H, 8, (16, 16), (16, 16), seed=seed + 2))


def _rollout(policy, steps=14, batch=3, config=None, seed=0):
    env = make_policy_env(DisturbedPlatformEnv(batch, config, seed=seed), policy)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return env.rollout(steps, policy, break_when_any_done=False)


def _recompute(policy, td):
    """The policy over a whole [B, T] rollout in recurrent mode, as a loss does."""
    inputs = td.select(*policy.in_keys, strict=False).clone()
    with torch.no_grad(), set_recurrent_mode(True), set_exploration_type(ExplorationType.DETERMINISTIC):
        return policy(inputs)


def _param_ids(module):
    return {id(p) for p in module.parameters()}


def _gru_policy(hidden=8):
    """A user's recurrent policy: the GRU reads the observation directly, an MLP head writes the action."""
    torch.manual_seed(1)
    gru = GRUModule(input_size=6, hidden_size=hidden, in_keys=["observation", "rs", "is_init"],
                    out_keys=["embed", ("next", "rs")])
    head = TensorDictModule(nn.Sequential(nn.Linear(hidden, 3), nn.Tanh()), in_keys=["embed"], out_keys=["action"])
    return TensorDictSequential(gru, head)


def _lstm_actor(hidden=8):
    """A probabilistic LSTM policy whose head writes ``loc`` directly."""
    torch.manual_seed(2)
    lstm = LSTMModule(input_size=6, hidden_size=hidden, in_keys=["observation", "h", "c", "is_init"],
                      out_keys=["embed", ("next", "h"), ("next", "c")])
    loc = TensorDictModule(nn.Linear(hidden, 3), in_keys=["embed"], out_keys=["loc"])
    scale = TensorDictModule(lambda x: torch.ones_like(x) * 0.1, in_keys=["loc"], out_keys=["scale"])
    return ProbabilisticActor(TensorDictSequential(lstm, loc, scale), in_keys=["loc", "scale"],
                              distribution_class=IndependentNormal, return_log_prob=True)


# --- structure ---------------------------------------------------------------------------------
@pytest.mark.parametrize("view", ["policy", "actor"])
def test_insert_shares_parameters_and_keeps_the_original(view):
    net = _net()
    original = getattr(net, view)
    out_keys = list(original.out_keys)
    qs = _quantizers()
    quantized = insert_quantizers(original, **qs)
    assert quantized is not original and type(quantized) is type(original)
    assert list(original.out_keys) == out_keys  # the original graph is untouched
    assert _param_ids(original) <= _param_ids(quantized)
    ptrs = {p.data_ptr() for p in quantized.parameters()}
    assert all(p.data_ptr() in ptrs for p in net.observer.parameters())
    assert all(p.data_ptr() in ptrs for q in qs.values() for p in q.parameters())
    for key in ("observation_code", "action_code", "hidden_code", "observation_quantized"):
        assert key in quantized.out_keys
    assert set(find_quantizers(quantized)) == {"observation_code", "action_code", "hidden_code"}
    if view == "actor":
        assert quantized.module[-1] is original.module[-1]  # the distribution module is kept
        assert quantized.out_keys[-2:] == ["action", "action_log_prob"]


@pytest.mark.parametrize("view", ["policy", "actor"])
def test_rollout_writes_ternary_codes_of_the_right_width(view):
    quantized = insert_quantizers(getattr(_net(), view), **_quantizers())
    td = _rollout(quantized)
    for key, width in (("observation_code", 8), ("action_code", 4), ("hidden_code", 8)):
        assert td[key].shape == (3, 14, width)
        assert set(td[key].unique().tolist()) <= {-1.0, 0.0, 1.0}
    # The env input is kept raw; the policy reads the reconstruction.
    assert torch.equal(td["observation"][:, 1:], td["next", "observation"][:, :-1])
    assert torch.allclose(td["observation_quantized"], _quantizers()["observation"](td["observation"])[0])
    # The heads read the quantized state, and it is the state carried to the next step.
    assert torch.equal(td["features"], td["next", "recurrent_state"][..., -1, :])
    assert torch.equal(td["recurrent_state"][:, 1:], td["next", "recurrent_state"][:, :-1])
    assert td["action"].abs().max() <= 2.0


def test_action_quantizer_sits_on_the_deterministic_action():
    net = _net()
    aq = action_quantizer(seed=5)
    plain = _rollout(net.policy)
    for view in (net.policy, net.actor):
        quantized = insert_quantizers(view, action=aq)
        leaves = [m for m in quantized.modules() if isinstance(m, QuantizerModule)]
        assert [(m.in_keys, m.out_keys) for m in leaves] == [(["action_mean"], ["action_mean", "action_code"])]
        td = _rollout(quantized)  # no OQ / HQ: the recurrence is unchanged, the action is AQ(action_mean)
        assert torch.allclose(td["action"], aq(plain["action"])[0], atol=1e-6)
        assert torch.equal(td["action_code"], aq.encode(plain["action"]))


@pytest.mark.parametrize("view", ["policy", "actor"])
def test_strip_restores_the_original_outputs(view):
    net = _net()
    original = getattr(net, view)
    stripped = strip_quantizers(insert_quantizers(original, **_quantizers()))
    assert list(stripped.out_keys) == list(original.out_keys)
    assert [type(m) for m in stripped.modules()] == [type(m) for m in original.modules()]
    a, b = _rollout(original), _rollout(stripped)
    assert torch.equal(a["action"], b["action"])
    assert torch.equal(a["next", "recurrent_state"], b["next", "recurrent_state"])


# --- recurrent mode == sequential rollout ---------------------------------------------------------
@pytest.mark.parametrize("view", ["policy", "actor"])
def test_recurrent_mode_matches_the_rollout_dobnet(view):
    quantized = insert_quantizers(getattr(_net(), view), **_quantizers())
    td = _rollout(quantized, steps=14, config=SHORT)
    assert td["is_init"][:, 1:].any()  # resets inside the batch
    out = _recompute(quantized, td)
    assert torch.allclose(out["action"], td["action"], atol=1e-5)
    assert torch.equal(out["hidden_code"], td["hidden_code"])
    # A window starting mid-episode starts from the stored (quantized) state.
    late = _recompute(quantized, td[:, 3:])
    assert torch.allclose(late["action"], td["action"][:, 3:], atol=1e-5)


def test_recurrent_mode_matches_the_rollout_user_gru_and_lstm():
    gru_policy = insert_quantizers(_gru_policy(), observation=observation_quantizer(code_width=8, seed=0),
                                   action=action_quantizer(output_bound=1.0, seed=0),
                                   hidden=hidden_quantizer(8, 6, (8,), (8,), seed=0))
    lstm_actor = insert_quantizers(_lstm_actor(), observation=observation_quantizer(code_width=8, seed=0),
                                   action=action_quantizer(output_bound=None, seed=0),
                                   hidden=hidden_quantizer(8, 6, (8,), (8,), seed=0))
    for policy in (gru_policy, lstm_actor):
        assert sum(isinstance(m, QuantizedRNNModule) for m in policy.modules()) == 1
        td = _rollout(policy, steps=14, config=SHORT)
        assert td["observation_code"].shape[-1] == 8 and td["hidden_code"].shape[-1] == 6
        assert td["action_code"].shape[-1] == 4
        out = _recompute(policy, td)
        assert torch.allclose(out["action"], td["action"], atol=1e-5)
        assert torch.equal(out["hidden_code"], td["hidden_code"])
    # The LSTM actor's deterministic action is its loc: AQ sits after the loc head.
    aq_leaf = [m for m in lstm_actor.modules() if isinstance(m, QuantizerModule) and m.code_key == "action_code"]
    assert aq_leaf[0].in_keys == ["loc"] and aq_leaf[0].out_keys[0] == "loc"


# --- training through the quantized actor ------------------------------------------------------------
def test_a2c_loss_backward_through_all_quantizers():
    from torchrl.collectors import Collector

    net = _net()
    qs = _quantizers()
    actor, critic = insert_quantizers(net.actor, **qs, critic=net.critic)
    assert critic is not None
    env = make_policy_env(DisturbedPlatformEnv(2, seed=0), actor)
    collector = Collector(env, actor, frames_per_batch=20, total_frames=20)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    assert batch["action_code"].shape[-1] == 4
    with set_recurrent_mode(True):
        with torch.no_grad():
            GAE(gamma=0.99, lmbda=0.95, value_network=critic, deactivate_vmap=True)(batch)
        losses = A2CLoss(actor, critic, entropy_coeff=0.0, critic_coeff=1.0)(batch)
    total = sum(v for k, v in losses.items() if k.startswith("loss_"))
    total.backward()
    # Gradients cross every rounding (straight-through) down to the encoders and the GRU.
    for q in qs.values():
        assert q.encoder[0].weight.grad is not None and q.encoder[0].weight.grad.abs().sum() > 0
    assert net.observer.gru.weight_ih_l0.grad.abs().sum() > 0


def test_critic_rewiring():
    net = _net()
    qs = _quantizers()
    _, critic = insert_quantizers(net.actor, **qs, critic=net.critic)
    privileged = net.critic
    _, same = insert_quantizers(net.actor, **qs, critic=privileged)
    assert same is privileged  # shares nothing with the actor: returned unchanged
    # A critic sharing the actor's GRU sees the same quantized recurrence.
    shared = TensorDictSequential(net.input_module, net.observer,
                                  ValueOperator(nn.Linear(H, 1), in_keys=["features"]))
    _, rewired = insert_quantizers(net.actor, **qs, critic=shared)
    wrappers = [m for m in rewired.modules() if isinstance(m, QuantizedRNNModule)]
    assert len(wrappers) == 1 and wrappers[0].hq is qs["hidden"] and "observation_code" in rewired.out_keys
    # An ActorValueOperator: quantize its policy operator, rewire its value operator (shared GRU trunk).
    gru = GRUModule(input_size=6, hidden_size=8, in_keys=["observation", "rs", "is_init"],
                    out_keys=["z", ("next", "rs")])
    avo = ActorValueOperator(gru, TensorDictModule(nn.Linear(8, 3), in_keys=["z"], out_keys=["action"]),
                             ValueOperator(nn.Linear(8, 1), in_keys=["z"]))
    policy, value = insert_quantizers(avo.get_policy_operator(), observation=observation_quantizer(code_width=8),
                                      hidden=hidden_quantizer(8, 4, (8,), (8,)), critic=avo.get_value_operator())
    trunk = [m for m in policy.modules() if isinstance(m, QuantizedRNNModule)]
    assert trunk and any(m is trunk[0] for m in value.modules())
    td = _rollout(policy, steps=4)
    assert torch.allclose(value(td.exclude("z", "hidden_code", ("next", "rs")))["z"], td["z"], atol=1e-6)


# --- errors ------------------------------------------------------------------------------------------
def test_errors_name_the_keys():
    net = _net()
    with pytest.raises(ValueError, match="recurrent_state"):
        insert_quantizers(net.policy, hidden=hidden_quantizer(H + 1, 4, (8,), (8,)))
    with pytest.raises(ValueError, match="'nope'.*action_mean"):
        insert_quantizers(net.policy, action=action_quantizer(), action_key="nope")
    with pytest.raises(ValueError, match="'observation'.*width 6"):
        insert_quantizers(_gru_policy(), observation=observation_quantizer(in_features=5))
    with pytest.raises(ValueError, match="'action'.*sampled"):
        insert_quantizers(net.actor, action=action_quantizer(), action_key="action")
    no_rnn = TensorDictSequential(TensorDictModule(nn.Linear(6, 3), in_keys=["observation"], out_keys=["action"]))
    with pytest.raises(ValueError, match="no GRUModule or LSTMModule.*observation"):
        insert_quantizers(no_rnn, hidden=hidden_quantizer(8))
    with pytest.raises(ValueError, match="role 'action'"):
        insert_quantizers(net.policy, observation=action_quantizer())
    quantized = insert_quantizers(net.policy, action=action_quantizer())
    with pytest.raises(ValueError, match="already writes 'action_code'"):
        insert_quantizers(quantized, action=action_quantizer())
    trunk = TensorDictModule(nn.Linear(6, 4), in_keys=["observation"], out_keys=["z"])
    avo = ActorValueOperator(trunk, TensorDictModule(nn.Linear(4, 3), in_keys=["z"], out_keys=["action"]),
                             ValueOperator(nn.Linear(4, 1), in_keys=["z"]))
    with pytest.raises(ValueError, match="unsupported policy container"):
        insert_quantizers(avo, action=action_quantizer())
    # The DOB-net's input module declares its widths: a wrong OQ is refused at insertion.
    bad_oq = observation_quantizer(in_features=5, code_width=8)
    with pytest.raises(ValueError, match="in_features=5.*'observation' with width 6"):
        insert_quantizers(net.policy, observation=bad_oq)
    # Widths the structure cannot tell (a plain concatenation): checked by a dry run, or at the first
    # call, naming the key.
    cat = TensorDictModule(lambda o, p: torch.cat([o, p], -1), in_keys=["observation", "prev_action"],
                           out_keys=["observer_input"])
    opaque = TensorDictSequential(cat, *list(net.policy.module)[1:])
    example = make_policy_env(DisturbedPlatformEnv(2, seed=0), net.policy).reset()
    with pytest.raises(ValueError, match="'observation'"):
        insert_quantizers(opaque, observation=bad_oq, example_input=example)
    lazy = insert_quantizers(opaque, observation=bad_oq)
    with pytest.raises(ValueError, match="'observation'"):
        lazy(example)


def test_policy_keys_lists_reads_and_writes():
    keys = policy_keys(_net().policy)
    for key in ("observation", "prev_action", "recurrent_state", "features", "action_mean", "action"):
        assert key in keys


def test_hidden_key_picks_one_of_several_rnns():
    def gru(x, h, y):
        return GRUModule(input_size=6, hidden_size=4, in_keys=[x, h, "is_init"], out_keys=[y, ("next", h)])

    two = TensorDictSequential(gru("observation", "h1", "y1"), gru("observation", "h2", "y2"))
    with pytest.raises(ValueError, match=r"2 RNN modules.*\['h1', 'h2'\].*hidden_key"):
        insert_quantizers(two, hidden=hidden_quantizer(4, 3, (4,), (4,)))
    quantized = insert_quantizers(two, hidden=hidden_quantizer(4, 3, (4,), (4,)), hidden_key="h2")
    wrapped = [m for m in quantized.modules() if isinstance(m, QuantizedRNNModule)]
    assert len(wrapped) == 1 and wrapped[0].rnn.in_keys[1] == "h2"
    with pytest.raises(ValueError, match="with hidden key 'h3'"):
        insert_quantizers(two, hidden=hidden_quantizer(4, 3, (4,), (4,)), hidden_key="h3")
