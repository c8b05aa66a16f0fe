import pytest
import torch

from torchrl_a2.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from torchrl_a2.modules import DOBNet, DOBNetConfig, load_dobnet, save_dobnet


def test_round_trip_and_mismatch(tmp_path):
    net = DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,), critic_cells=(8,)))
    path = tmp_path / "net.pt"
    save_dobnet(path, net, recipe={"x": 1})
    loaded, payload = load_dobnet(path)
    for a, b in zip(net.parameters(), loaded.parameters()):
        assert torch.equal(a, b)
    assert payload["recipe"] == {"x": 1}
    with pytest.raises(CheckpointError, match="hidden_size: expected 16, checkpoint has 8"):
        load_dobnet(path, expect_config=DOBNetConfig(hidden_size=16, head_cells=(8,), critic_cells=(8,)))


def test_missing_corrupt_and_wrong_kind(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(bad)
    other = tmp_path / "other.pt"
    save_checkpoint(other, "quantizer", {}, {})
    with pytest.raises(CheckpointError, match="expected 'dobnet'"):
        load_dobnet(other)


def test_weights_of_other_architecture_refused(tmp_path):
    net = DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,), critic_cells=(8,)))
    path = tmp_path / "net.pt"
    save_dobnet(path, net)
    payload = torch.load(path, weights_only=True)
    payload["config"]["net"]["hidden_size"] = 12
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="do not match"):
        load_dobnet(path)


def test_atomic_write_keeps_previous_on_failure(tmp_path, monkeypatch):
    path = tmp_path / "ck.pt"
    save_checkpoint(path, "demo", {"a": 1}, {"v": 1})

    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", boom)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, "demo", {"a": 1}, {"v": 2})
    monkeypatch.undo()
    assert load_checkpoint(path)["v"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["ck.pt"]
