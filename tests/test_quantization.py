"""Tanh*, ternary rounding, QBN autoencoders and their TensorDict wrappers."""
import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.modules import GRUModule, LSTMModule, set_recurrent_mode

from torchrl_a2.modules import (
    QBN,
    QuantizedRNNModule,
    QuantizerModule,
    TanhStar,
    action_quantizer,
    hidden_quantizer,
    observation_quantizer,
    tanh_star,
    ternary_round,
)
from torchrl_a2.modules.quantization import _Bound

torch.set_num_threads(1)


def test_tanh_star_values_and_shape():
    x = torch.linspace(-4, 4, 101)
    y = tanh_star(x)
    assert torch.allclose(y, 1.5 * torch.tanh(x) + 0.5 * torch.tanh(-3 * x))
    assert tanh_star(torch.tensor(0.0)).item() == 0.0
    assert torch.allclose(tanh_star(torch.tensor([30.0, -30.0])), torch.tensor([1.0, -1.0]))
    assert bool((y.diff() >= 0).all()) and bool(y.abs().max() < 1.0)
    # Flat at 0: the zero code has a basin (slope 1.5 - 1.5 = 0).
    x0 = torch.zeros(1, requires_grad=True)
    tanh_star(x0).backward()
    assert abs(x0.grad.item()) < 1e-6
    assert torch.equal(TanhStar()(x), y)


def test_ternary_round_codes_and_straight_through_gradient():
    x = torch.randn(1000, generator=torch.Generator().manual_seed(0)) * 2
    x.requires_grad_(True)
    y = ternary_round(torch.tanh(x))
    assert set(y.unique().tolist()) == {-1.0, 0.0, 1.0}
    assert not bool(torch.signbit(y[y == 0]).any())  # no negative zeros
    y.sum().backward()
    assert torch.allclose(x.grad, 1 - torch.tanh(x.detach()) ** 2, atol=1e-6)  # d tanh / dx, rounding is identity


def test_qbn_round_trip_codes_and_gradients():
    qbn = QBN(5, 7, encoder_cells=(16,), decoder_cells=(16,), seed=0)
    x = torch.randn(32, 5)
    recon, code = qbn(x)
    assert recon.shape == (32, 5) and code.shape == (32, 7)
    assert set(code.unique().tolist()) <= {-1.0, 0.0, 1.0}
    assert torch.equal(code, qbn.encode(x)) and torch.equal(recon, qbn.decode(code))
    (recon - x).pow(2).mean().backward()
    first = qbn.encoder[0].weight.grad
    assert first is not None and first.abs().sum() > 0  # the STE carries the gradient to the encoder


def test_qbn_seeded_and_rebuilt_from_config():
    a, b = action_quantizer(seed=3), action_quantizer(seed=3)
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))
    state = torch.get_rng_state()
    action_quantizer(seed=4)
    assert torch.equal(state, torch.get_rng_state())  # the global RNG is untouched
    c = QBN.from_config(a.to_config())
    c.load_state_dict(a.state_dict())
    x = torch.rand(8, 3)
    assert torch.equal(c(x)[0], a(x)[0]) and c.role == "action" and c.code_width == 4
    with pytest.raises(ValueError, match="unknown QBN config"):
        QBN.from_config({**a.to_config(), "extra": 1})


def _count(qbn, *types):
    return sum(isinstance(m, types) for m in qbn.modules())


def test_paper_shapes():
    aq, oq, hq = action_quantizer(), observation_quantizer(), hidden_quantizer(32)
    assert (aq.in_features, aq.code_width, oq.in_features, oq.code_width) == (3, 4, 6, 64)
    for q in (aq, oq):  # 5 linear, 4 tanh (one Tanh*), then at most an output bound
        assert _count(q, nn.Linear) == 5 and _count(q, nn.Tanh, TanhStar) == 4 and _count(q, TanhStar) == 1
    assert _count(hq, nn.Linear) == 6 and _count(hq, nn.Tanh, TanhStar, _Bound) == 6
    assert hq.in_features == 32 and hq.output_bound == 1.0
    x = torch.randn(64, 3) * 10
    assert aq(x)[0].abs().max() <= 2.0  # decoded actions stay in the actuator range
    assert hq(torch.randn(4, 32))[0].abs().max() < 1.0


def test_qbn_rejects_bad_arguments_and_widths():
    with pytest.raises(ValueError, match="code_width"):
        QBN(3, 0)
    with pytest.raises(ValueError, match="role"):
        QBN(3, 2, role="policy")
    with pytest.raises(ValueError, match="width 3"):
        action_quantizer()(torch.zeros(2, 4))


def test_quantizer_module_keys():
    aq = action_quantizer(seed=0)
    td = TensorDict(action_mean=torch.rand(4, 3) * 4 - 2, batch_size=[4])
    raw = td["action_mean"].clone()
    QuantizerModule(aq, "action_mean")(td)
    assert td["action_code"].shape == (4, 4)
    assert torch.equal(td["action_mean"], aq(raw)[0])
    out = QuantizerModule(observation_quantizer(code_width=8, seed=0), "observation", "observation_quantized")(
        TensorDict(observation=torch.randn(2, 6), batch_size=[2]))
    assert set(out.keys()) == {"observation", "observation_quantized", "observation_code"}
    with pytest.raises(ValueError, match="'action_mean'"):
        QuantizerModule(aq, "action_mean")(TensorDict(action_mean=torch.zeros(2, 5), batch_size=[2]))


def _seq_data(batch=3, steps=7, width=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    is_init = torch.zeros(batch, steps, 1, dtype=torch.bool)
    is_init[:, 0] = True
    is_init[1, 4] = True  # a mid-sequence reset
    return torch.randn(batch, steps, width, generator=g), is_init


@pytest.mark.parametrize("kind", ["gru", "lstm"])
def test_quantized_rnn_recurrent_mode_matches_steps(kind):
    torch.manual_seed(0)
    if kind == "gru":
        rnn = GRUModule(input_size=2, hidden_size=6, num_layers=2, in_keys=["x", "h", "is_init"],
                        out_keys=["y", ("next", "h")])
        hidden_keys = ["h"]
    else:
        rnn = LSTMModule(input_size=2, hidden_size=6, in_keys=["x", "h", "c", "is_init"],
                         out_keys=["y", ("next", "h"), ("next", "c")])
        hidden_keys = ["h", "c"]
    layers = 2 if kind == "gru" else 1
    qrnn = QuantizedRNNModule(rnn, hidden_quantizer(6 * layers, 5, (8,), (8,), seed=1))
    x, is_init = _seq_data()
    # Step by step (sequential mode), carrying ("next", h) to the next step by hand.
    td = TensorDict(x=x[:, 0], is_init=is_init[:, 0], batch_size=[3])
    steps = []
    for t in range(x.shape[1]):
        td = qrnn(td)
        steps.append(td.select("y", "hidden_code", *[("next", k) for k in hidden_keys]).clone())
        td = TensorDict({k: td["next", k] for k in hidden_keys}, batch_size=[3])
        if t + 1 < x.shape[1]:
            td.update({"x": x[:, t + 1], "is_init": is_init[:, t + 1]})
    seq = torch.stack(steps, 1)
    assert set(seq["hidden_code"].unique().tolist()) <= {-1.0, 0.0, 1.0}
    assert torch.equal(seq["y"], seq["next", "h"][..., -1, :])  # the heads read the quantized state
    with set_recurrent_mode(True):
        rec = qrnn(TensorDict(x=x, is_init=is_init, batch_size=[3, 7]))
    assert torch.allclose(rec["y"], seq["y"], atol=1e-6)
    assert torch.equal(rec["hidden_code"], seq["hidden_code"])
    if kind == "lstm":  # the cell state is not quantized
        assert torch.allclose(rec["next", "c"], seq["next", "c"], atol=1e-6)


def test_quantized_rnn_rejects_mismatched_width():
    gru = GRUModule(input_size=2, hidden_size=6, in_keys=["x", "recurrent_state", "is_init"],
                    out_keys=["y", ("next", "recurrent_state")])
    with pytest.raises(ValueError, match="recurrent_state"):
        QuantizedRNNModule(gru, hidden_quantizer(5, 4, (8,), (8,)))
