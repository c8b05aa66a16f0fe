"""Step two data (rollout samples in TorchRL storage) and supervised QBN training."""
import itertools

import pytest
import torch
from torchrl.data import ReplayBuffer

from torchrl_a2.envs import PlatformConfig
from torchrl_a2.modules.graph import insert_quantizers
from torchrl_a2.modules import DOBNet, DOBNetConfig, action_quantizer, hidden_quantizer, observation_quantizer
from torchrl_a2.training.qbn import (collect_rollout_data, load_rollout_data, recursive_loss, refine_codebook,
                                    train_quantizer)

torch.set_num_threads(1)
CONFIG = PlatformConfig(max_steps=20)


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,), aux_horizons=()))


@pytest.fixture(scope="module")
def data(net):
    return collect_rollout_data(net.policy, episodes=3, seed=0, platform=CONFIG, batch_size=2)


def test_collect_shapes_and_seeds(net, data):
    assert isinstance(data, ReplayBuffer) and len(data) == 60
    td = data[:]
    assert td["observation"].shape == (60, 6) and td["action"].shape == (60, 3) and td["hidden"].shape == (60, 8)
    assert td["episode"].unique().tolist() == [0, 1, 2] and td["step"].max().item() == 19
    assert td["action"].abs().max() <= 2.0
    again = collect_rollout_data(net.policy, episodes=3, seed=0, platform=CONFIG, batch_size=2)[:]
    other = collect_rollout_data(net.policy, episodes=3, seed=1, platform=CONFIG, batch_size=2)[:]
    assert torch.equal(again["observation"], td["observation"]) and torch.equal(again["hidden"], td["hidden"])
    assert not torch.equal(other["observation"], td["observation"])
    # The actor's deterministic action is the policy's action (action_mean).
    actor = collect_rollout_data(net.actor, episodes=3, seed=0, platform=CONFIG, batch_size=2, keys=["action"])[:]
    assert torch.allclose(actor["action"], td["action"]) and "hidden" not in actor.keys()


def test_collect_memmap_and_extra_keys(net, tmp_path):
    quantized = insert_quantizers(net.policy, action=action_quantizer(seed=0))
    rb = collect_rollout_data(quantized, episodes=2, seed=0, platform=CONFIG, path=tmp_path / "data",
                              keys={"action": "action", "code": "action_code", "hidden": ("next", "recurrent_state")})
    loaded = load_rollout_data(tmp_path / "data")[:]
    assert torch.equal(loaded["code"], rb[:]["code"]) and loaded["code"].shape == (40, 4)
    assert loaded["hidden"].shape == (40, 8)
    with pytest.raises(ValueError, match="unknown sample names"):
        collect_rollout_data(net.policy, episodes=1, seed=0, platform=CONFIG, keys=["observations"])
    with pytest.raises(ValueError, match="'nope'"):
        collect_rollout_data(net.policy, episodes=1, seed=0, platform=CONFIG, keys={"x": "nope"})
    with pytest.raises(ValueError, match="no rollout dataset"):
        load_rollout_data(tmp_path / "missing")


def _mse(qbn, x):
    with torch.no_grad():
        return (qbn(x)[0] - x).pow(2).mean().item()


def test_train_decreases_loss_and_is_deterministic(data):
    x = data[:]["action"]
    before = _mse(action_quantizer(seed=0), x)
    mse = train_quantizer(action_quantizer(seed=0), data, "action", steps=150, lr=3e-3, batch_size=32, seed=0,
                          progress=False)
    assert mse < 0.5 * before
    again = train_quantizer(action_quantizer(seed=0), data, "action", steps=150, lr=3e-3, batch_size=32, seed=0,
                            progress=False)
    assert mse == again


@pytest.mark.slow
def test_refine_codebook_finds_every_cluster():
    # 27 tight clusters on a grid: the k-means optimum uses every code at the noise's MSE (0.0025).
    g = torch.Generator().manual_seed(0)
    centres = torch.tensor(list(itertools.product([-1.5, 0.0, 1.5], repeat=3)))
    x = centres[torch.randint(27, (2000,), generator=g)] + 0.05 * torch.randn(2000, 3, generator=g)
    aq = action_quantizer(3, 3, encoder_cells=(32, 32), decoder_cells=(32, 32), seed=0)
    straight_through = train_quantizer(aq, x, "action", steps=300, lr=3e-3, batch_size=128, progress=False)
    refined = refine_codebook(aq, x, "action", rounds=4, steps=200, lr=3e-3, batch_size=128, progress=False)
    assert refined < 0.01 and refined < straight_through / 5
    assert aq.encode(x).unique(dim=0).shape[0] == 27
    assert refined == pytest.approx(_mse(aq, x))
    # Same seed, same quantizer.
    again = action_quantizer(3, 3, encoder_cells=(32, 32), decoder_cells=(32, 32), seed=0)
    train_quantizer(again, x, "action", steps=300, lr=3e-3, batch_size=128, progress=False)
    assert refine_codebook(again, x, "action", rounds=4, steps=200, lr=3e-3, batch_size=128, progress=False) == refined


def test_refine_codebook_refuses_wide_codes_and_bad_data(data):
    with pytest.raises(ValueError, match="3\\*\\*64 codes of the hidden quantizer"):
        refine_codebook(hidden_quantizer(8, 64, seed=0), data, "hidden", progress=False)
    with pytest.raises(ValueError, match="in_features=3 but 'observation' has width 6"):
        refine_codebook(action_quantizer(seed=0), data, "observation", progress=False)
    with pytest.raises(ValueError, match="rounds and steps must be positive"):
        refine_codebook(action_quantizer(seed=0), data, "action", rounds=0, progress=False)


def test_recursive_loss_and_options(data):
    hq = hidden_quantizer(8, 6, (16,), (16,), seed=0)
    h = data[:]["hidden"]
    before = recursive_loss(hq, h).item()
    mse = train_quantizer(hq, data, "hidden", epochs=20, lr=3e-3, batch_size=16, loss="recursive", eta=10.0,
                          progress=False)
    assert recursive_loss(hq, h).item() < before and mse == pytest.approx(_mse(hq, h), rel=1e-5)
    sgd = train_quantizer(hidden_quantizer(8, 6, (16,), (16,), seed=0), h, "hidden", steps=5, lr=1e-4,
                          optimizer="sgd", progress=False)
    assert sgd > 0
    with pytest.raises(ValueError, match="in_features=3.*'hidden'"):
        train_quantizer(action_quantizer(), data, "hidden", steps=1, progress=False)
    with pytest.raises(ValueError, match="loss"):
        train_quantizer(hq, data, "hidden", steps=1, loss="l1", progress=False)
    with pytest.raises(ValueError, match="'nope'"):
        train_quantizer(hq, data, "nope", steps=1, progress=False)


def test_train_logs(data, tmp_path):
    from torchrl.record.loggers import CSVLogger

    logger = CSVLogger(exp_name="qbn", log_dir=str(tmp_path))
    train_quantizer(action_quantizer(seed=0), data, "action", steps=3, progress=False, logger=logger)
    assert any(tmp_path.rglob("*final_mse*"))


def test_standardized_training_reads_raw_values_and_continues(data):
    # Features on very different scales: standardized training must still return a QBN on raw values.
    x = data[:]["observation"] * torch.tensor([100.0, 1.0, 1.0, 0.01, 1.0, 1.0])
    oq = observation_quantizer(6, 16, (32,), (32,), seed=0)
    mse = train_quantizer(oq, x, "observation", steps=300, lr=3e-3, lr_min=1e-4, standardize=True, progress=False)
    assert mse == pytest.approx(_mse(oq, x), rel=1e-5)
    raw = observation_quantizer(6, 16, (32,), (32,), seed=0)
    train_quantizer(raw, x, "observation", steps=300, lr=3e-3, lr_min=1e-4, progress=False)
    relative = lambda q: ((q(x)[0] - x).pow(2).mean(0) / x.var(0)).detach()  # noqa: E731
    # Trained on raw values the 0.01-scaled feature is ignored; standardized, it is reconstructed.
    assert relative(raw)[3] > 1.0 and relative(oq)[3] < 0.25 * relative(raw)[3]
    # A second call continues from the folded QBN (it is unfolded first), it does not start over.
    again = train_quantizer(oq, x, "observation", steps=1, lr=1e-6, standardize=True, progress=False)
    assert again == pytest.approx(mse, rel=0.05)
    # Bounded outputs (HQ) keep raw targets; the recursive loss works in the same units.
    hq = hidden_quantizer(8, 6, (16,), (16,), seed=0)
    h = data[:]["hidden"]
    before = _mse(hq, h)
    assert train_quantizer(hq, h, "hidden", steps=200, lr=3e-3, loss="recursive", standardize=True,
                           progress=False) < before


def test_fold_standardization_checks_shapes():
    qbn = observation_quantizer(6, 4, seed=0)
    with pytest.raises(ValueError, match=r"shape \(6,\)"):
        qbn.fold_standardization(torch.zeros(5), torch.ones(5))
    with pytest.raises(ValueError, match="std > 0"):
        qbn.fold_standardization(torch.zeros(6), torch.zeros(6))
