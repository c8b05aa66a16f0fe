import pytest
import torch

from torchrl_a2.core.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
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


# ---------------------------------------------------------------------- the registry of kinds (issue 28)
def test_every_registered_loader_resolves():
    import importlib

    from torchrl_a2.core.checkpoint import LOADERS

    for kind, entry in LOADERS.items():
        module, _, name = entry.partition(":")
        assert callable(getattr(importlib.import_module(module), name)), kind


@pytest.mark.parametrize("name, cls", [("dobnet", "DOBNet"), ("quantized", "QuantizedDOBNet"),
                                       ("coarse", "QuantizedDOBNet"), ("axis_machine", "AxisMooreNet"),
                                       ("parity_gru", "ProbabilisticActor")])
def test_load_returns_the_module_of_a_shipped_kind(name, cls):
    from torchrl_a2.core.checkpoint import load, load_with_payload
    from torchrl_a2.core.pretrained import load_pretrained, pretrained_path, pretrained_payload

    module, payload = load_with_payload(pretrained_path(name))
    assert type(module).__name__ == cls and type(load(pretrained_path(name))).__name__ == cls
    assert payload["kind"] == pretrained_payload(name)["kind"]
    for a, b in zip(module.state_dict().values(), load_pretrained(name).state_dict().values()):
        assert torch.equal(a, b)


def test_load_returns_the_module_of_each_written_kind(tmp_path):
    from torchrl_a2.core.checkpoint import checkpoint_kind, load
    from torchrl_a2.controllers.hybrid import HybridController
    from torchrl_a2.explain.fitted_hybrid import save_hybrid
    from torchrl_a2.modules import BalancedTernaryQuantizer, action_quantizer, save_quantizer
    from torchrl_a2.modules.moore_net import (ActionLevels, MooreMachineNet, MooreMachineNetConfig,
                                              save_moore_machine_net)

    save_quantizer(tmp_path / "qbn.pt", action_quantizer(3, 2, seed=0))
    save_hybrid(tmp_path / "hybrid.pt",
                HybridController(torch.zeros(3, 5), torch.zeros(3, 3, 4, 3), torch.zeros(3, 3, 3)))
    oq = BalancedTernaryQuantizer.fit(torch.randn(50, 3), code_width=6, role="observation")
    save_moore_machine_net(tmp_path / "net.pt", MooreMachineNet(oq, ActionLevels("one_hot", n=2),
                                                               MooreMachineNetConfig(4, (8,), (8,))))
    for file, kind, cls in (("qbn.pt", "qbn", "QBN"), ("hybrid.pt", "hybrid_controller", "HybridController"),
                            ("net.pt", "moore_machine_net", "MooreMachineNet")):
        assert checkpoint_kind(tmp_path / file) == kind
        assert type(load(tmp_path / file)).__name__ == cls


def test_load_refuses_an_unknown_kind_naming_the_file_and_the_kinds(tmp_path):
    from torchrl_a2.core.checkpoint import load
    from torchrl_a2.errors import A2Error

    save_checkpoint(tmp_path / "state.pt", "distill_state", {}, {})
    with pytest.raises(CheckpointError, match=r"state\.pt holds a 'distill_state' checkpoint, which no loader "
                                              r"reads; known kinds: \[.*'dobnet'") as info:
        load(tmp_path / "state.pt")
    assert isinstance(info.value, A2Error)


class _Runs:
    """Unpickling it would create ``path``: a file that runs code when loaded unsafely."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_load_runs_no_code_from_the_file(tmp_path):
    from torchrl_a2.core.checkpoint import load

    marker = tmp_path / "ran"
    torch.save({"format": "torchrl_a2", "kind": "dobnet", "config": {}, "x": _Runs(marker)}, tmp_path / "evil.pt")
    with pytest.raises(CheckpointError, match="evil.pt"):
        load(tmp_path / "evil.pt")
    assert not marker.exists()


def test_cli_refuses_a_checkpoint_that_is_no_platform_policy(tmp_path):
    from torchrl_a2.pipeline.cli import resolve_policy
    from torchrl_a2.modules import action_quantizer, save_quantizer

    save_quantizer(tmp_path / "qbn.pt", action_quantizer(3, 2, seed=0))
    with pytest.raises(CheckpointError, match="holds a 'qbn' checkpoint, not a policy"):
        resolve_policy(str(tmp_path / "qbn.pt"))
