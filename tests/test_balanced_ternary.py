"""BalancedTernaryQuantizer: the fitted quantizer's codes, its exactness, checkpoints, insertion and bad input."""
import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_a2.envs import DisturbedPlatformEnv, PlatformConfig
from torchrl_a2.evaluation import make_policy_env
from torchrl_a2.modules.graph import insert_quantizers
from torchrl_a2.modules import QBN, BalancedTernaryQuantizer, DOBNet, DOBNetConfig, Quantizer
from torchrl_a2.training.qbn import fit_balanced_ternary, refine_codebook, train_quantizer

torch.set_num_threads(1)


def _data(n=2000, seed=0):
    g = torch.Generator().manual_seed(seed)
    mix = torch.linalg.qr(torch.randn(5, 5, generator=g))[0]  # correlated features: the axes must be found
    return (torch.randn(n, 5, generator=g) * torch.tensor([2.0, 1.0, 0.3, 0.05, 0.01])) @ mix.T + 0.5


def test_codes_are_ternary_and_the_error_is_the_grid_rounding():
    x = _data()
    q = BalancedTernaryQuantizer.fit(x, 20, "generic")
    recon, code = q(x)
    assert code.shape == (2000, 20) and set(code.unique().tolist()) <= {-1.0, 0.0, 1.0}
    assert sum(q.digits) == 20
    spread = ((x.double() - q.mean) @ q.axes).var(0)
    assert bool((spread[:-1] >= spread[1:]).all())  # kept axes come largest variance first
    # Along each kept axis the error is at most half a grid step; the dropped axes keep their spread.
    z_err = ((recon - x).double() @ q.axes).abs()
    half_step = (q.high - q.low) / q._steps / 2
    assert bool((z_err <= half_step + 1e-6).all())
    # Decoding a code and encoding it again gives the same code (the grid points are fixed points).
    assert torch.equal(q.encode(q.decode(code)), code)


def test_wider_codes_reconstruct_better_and_the_largest_axes_get_digits_first():
    x = _data()
    errors = [(q(x)[0] - x).pow(2).mean().item() for q in (BalancedTernaryQuantizer.fit(x, w) for w in (3, 6, 12, 24, 48))]
    assert all(a > b for a, b in zip(errors, errors[1:])), errors
    assert errors[-1] < 1e-7
    assert BalancedTernaryQuantizer.fit(x, 2).digits == (2,)


def test_save_and_load_quantizer_round_trip_both_kinds(tmp_path):
    from torchrl_a2.modules import action_quantizer, load_quantizer, save_quantizer
    for q in (BalancedTernaryQuantizer.fit(_data(), 9, "hidden"), action_quantizer(seed=0)):
        save_quantizer(tmp_path / "q.pt", q, train_mse=0.5)
        back, payload = load_quantizer(tmp_path / "q.pt")
        assert type(back) is type(q) and payload["train_mse"] == 0.5
        x = torch.randn(7, q.in_features)
        assert torch.equal(back(x)[0], q(x)[0])


def test_fit_is_deterministic_and_a_checkpoint_restores_the_same_codes():
    x = _data()
    a, b = BalancedTernaryQuantizer.fit(x, 16, "hidden"), BalancedTernaryQuantizer.fit(x.clone(), 16, "hidden")
    assert all(torch.equal(u, v) for u, v in zip(a.state_dict().values(), b.state_dict().values()))
    restored = Quantizer.from_config(a.to_config())
    assert isinstance(restored, BalancedTernaryQuantizer) and restored.role == "hidden"
    assert not isinstance(restored, QBN)  # siblings under Quantizer, not a QBN in disguise
    with pytest.raises(ValueError, match="no QBN's: use Quantizer.from_config"):
        QBN.from_config(a.to_config())
    restored.load_state_dict(a.state_dict())
    assert torch.equal(restored.encode(x), a.encode(x)) and torch.equal(restored(x)[0], a(x)[0])


def test_forward_is_the_decoded_code_and_the_gradient_passes_straight_through():
    q = BalancedTernaryQuantizer.fit(_data(), 10)
    x = _data(7, seed=1).requires_grad_()
    recon, code = q(x)
    assert torch.equal(recon, q.decode(code))  # what the next step gets depends on the code alone
    recon.sum().backward()
    assert torch.equal(x.grad, torch.ones_like(x))


def test_casting_the_module_keeps_the_codes():
    x = _data()
    q = BalancedTernaryQuantizer.fit(x, 16)
    code = q.encode(x)
    q.float()  # e.g. a parent module cast to float32: the grid is still used in float64
    assert torch.equal(q.encode(x), code) and q(x)[0].dtype == torch.float32


def test_values_beyond_the_range_clamp_to_the_extreme_codes():
    q = BalancedTernaryQuantizer.fit(torch.linspace(-1, 1, 101)[:, None], 3)
    assert q.encode(torch.tensor([[100.0]])).tolist() == [[1.0, 1.0, 1.0]]
    assert q.encode(torch.tensor([[-100.0]])).tolist() == [[-1.0, -1.0, -1.0]]


def test_inserted_into_a_dobnet_policy_observation_and_hidden():
    net = DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,), aux_horizons=()))
    oq = BalancedTernaryQuantizer.fit(torch.randn(500, 6), 30, "observation")
    hq = BalancedTernaryQuantizer.fit(torch.rand(500, 8) * 2 - 1, 40, "hidden")
    policy = insert_quantizers(net.policy, observation=oq, hidden=hq)
    env = make_policy_env(DisturbedPlatformEnv(2, PlatformConfig(max_steps=5), seed=0), policy)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(5, policy, break_when_any_done=False)
    assert td["observation_code"].shape == (2, 5, 30) and td["hidden_code"].shape == (2, 5, 40)
    assert set(td["hidden_code"].unique().tolist()) <= {-1.0, 0.0, 1.0}
    # The state the next step receives is the decoded code, not the GRU's own output.
    assert torch.allclose(td["next", "recurrent_state"].flatten(-2), hq.decode(td["hidden_code"]), atol=1e-6)


def test_bad_input_is_refused_with_what_is_wrong():
    x = _data()
    with pytest.raises(ValueError, match="at most 75"):
        BalancedTernaryQuantizer.fit(x, 76)
    with pytest.raises(ValueError, match="NaN"):
        BalancedTernaryQuantizer.fit(torch.full((4, 2), float("nan")), 2)
    with pytest.raises(ValueError, match=r"\[N >= 2, features\]"):
        BalancedTernaryQuantizer.fit(torch.zeros(5), 2)
    with pytest.raises(ValueError, match="code_width must be a positive int"):
        BalancedTernaryQuantizer.fit(x, 0)
    q = BalancedTernaryQuantizer.fit(x, 8, "observation")
    with pytest.raises(ValueError, match="observation quantizer expects inputs of width 5, got shape"):
        q.encode(torch.zeros(3, 4))
    with pytest.raises(ValueError, match="expects codes of width 8"):
        q.decode(torch.zeros(3, 7))
    with pytest.raises(ValueError, match="NaN or infinite inputs"):
        q.encode(torch.full((1, 5), float("nan")))
    with pytest.raises(ValueError, match="digits must list"):
        BalancedTernaryQuantizer(3, [16])
    with pytest.raises(ValueError, match="unknown quantizer kind 'pca'"):
        Quantizer.from_config({**q.to_config(), "kind": "pca"})
    wide = BalancedTernaryQuantizer.fit(x, 12)  # wider than refine_codebook lists: still named as fitted
    for train in (lambda: train_quantizer(q, x, "x", steps=1), lambda: refine_codebook(q, x, "x", rounds=1, steps=1),
                  lambda: refine_codebook(wide, x, "x", rounds=1, steps=1)):
        with pytest.raises(ValueError, match="fitted.*not trained"):
            train()
    with pytest.raises(ValueError, match="no 'observation' in the data"):
        from tensordict import TensorDict
        fit_balanced_ternary(TensorDict(action=torch.zeros(4, 3)), "observation", 4)
