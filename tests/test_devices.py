"""Devices: ``device=`` on evaluation, extraction, the machine policy and the CLI; records on disk.

CPU results must not change; tests that need CUDA skip without it.
"""
import json

import pytest
import torch

from torchrl_a2.analysis import MooreMachine, RecordsWriter, compact_records, load_records, minimize
from torchrl_a2.core.artifacts import ArtifactError
from torchrl_a2.core.devices import module_device, on_device, resolve_device
from torchrl_a2.evaluation import evaluate
from torchrl_a2.explain.extraction import distinct_codes, distinct_step_codes, record_quantized_codes
from torchrl_a2.modules import DOBNet, DOBNetConfig, action_quantizer, hidden_quantizer
from torchrl_a2.modules.quantization import BalancedTernaryQuantizer
from torchrl_a2.modules.quantized import QuantizedDOBNet

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


def _tiny_qnet(seed=0):
    torch.manual_seed(seed)
    net = DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,), critic_cells=(8,), aux_horizons=(0,)))
    oq = BalancedTernaryQuantizer.fit(torch.randn(256, 6, generator=torch.Generator().manual_seed(seed)), 8, "observation")
    return QuantizedDOBNet(net, oq, action_quantizer(3, 2, seed=seed), hidden_quantizer(8, 6, (16,), (16,), seed=seed))


def test_resolve_device_names_the_problem():
    assert resolve_device(None) == torch.device("cpu") == resolve_device("cpu") == resolve_device(torch.device("cpu"))
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match="device must be 'cpu', 'auto'"):
        resolve_device("tpu")
    with pytest.raises(ValueError, match="device must be"):
        resolve_device("meta")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            resolve_device("cuda")
    with pytest.raises(ValueError, match="CUDA"):
        resolve_device("cuda:99")


def test_on_device_never_moves_the_callers_module():
    net = torch.nn.Linear(2, 2)
    assert on_device(net, torch.device("cpu")) is net and module_device(net) == torch.device("cpu")
    assert on_device(lambda x: x, torch.device("cpu")) is not None  # no tensors: returned as is


@pytest.mark.slow  # 3-5 s: the quick subset stays near 90 s
def test_evaluate_on_cpu_is_unchanged_bit_for_bit():
    policy = _tiny_qnet().policy
    default = evaluate(policy, episodes=6, seed=3, return_trajectories=True)
    cpu = evaluate(policy, episodes=6, seed=3, return_trajectories=True, device="cpu")
    assert torch.equal(default.reward, cpu.reward) and torch.equal(default.regulation_error, cpu.regulation_error)
    assert torch.equal(default.rollout["action"], cpu.rollout["action"])
    with pytest.raises(ValueError, match="device must be"):
        evaluate(policy, episodes=2, device="gpu0")


def test_records_stream_to_disk_and_build_the_same_machine(tmp_path):
    qnet = _tiny_qnet()
    memory = record_quantized_codes(qnet, 12, seed=5)
    disk = record_quantized_codes(qnet, 12, seed=5, path=tmp_path / "records")
    assert disk.batch_size == torch.Size([12]) and disk["hidden_code"].dtype == torch.int8
    assert isinstance(disk["hidden_code"], type(load_records(tmp_path / "records")["hidden_code"]))
    assert torch.equal(disk["hidden_code"].float(), memory["hidden_code"])
    assert torch.equal(disk["initial_hidden_code"].float(), memory["initial_hidden_code"][:, 0])
    assert torch.equal(disk["action"], memory["action"])
    a, b = MooreMachine.from_rollouts(memory, on_conflict="majority"), MooreMachine.from_rollouts(disk, on_conflict="majority")
    assert a == b
    assert minimize(b).verify(disk).ok
    derived = distinct_step_codes(b, disk)
    for key in ("observation_code", "hidden_code", "action_code"):
        expected = torch.unique(memory[key].flatten(0, 1), dim=0).shape[0]
        assert distinct_codes(disk, key) == expected == derived[key], key
    assert not (tmp_path / ".records.partial").exists()


def test_records_writer_chunks_and_refusals(tmp_path):
    from torchrl_a2.analysis import synthetic_machine_data
    data = compact_records(synthetic_machine_data(n_states=4, n_actions=3, n_episodes=9, n_steps=6, seed=1).data)
    writer = RecordsWriter(tmp_path / "r", episodes=9)
    for start in range(0, 9, 4):
        writer.write(data[start:start + 4])
    records = writer.close()
    assert all(torch.equal(records[k], data[k]) for k in data.keys())
    with pytest.raises(ValueError, match="more than the 2 announced"):
        short = RecordsWriter(tmp_path / "s", episodes=2)
        short.write(data[:3])
    incomplete = RecordsWriter(tmp_path / "t", episodes=5)
    incomplete.write(data[:2])
    with pytest.raises(ValueError, match="2 of 5 episodes written"):
        incomplete.close()
    assert not (tmp_path / "t").exists()


def test_load_records_refuses_damaged_or_foreign_folders(tmp_path):
    from torchrl_a2.analysis import synthetic_machine_data
    data = compact_records(synthetic_machine_data(n_states=4, n_actions=3, n_episodes=4, n_steps=6, seed=1).data)
    writer = RecordsWriter(tmp_path / "r", episodes=4)
    writer.write(data)
    writer.close()
    with pytest.raises(ArtifactError, match="no records"):
        load_records(tmp_path / "missing")
    (tmp_path / "r" / "payload.pkl").write_bytes(b"\x80\x04")
    with pytest.raises(ArtifactError, match="payload.pkl is not part of the records"):
        load_records(tmp_path / "r")
    (tmp_path / "r" / "payload.pkl").unlink()
    meta = json.loads((tmp_path / "r" / "meta.json").read_text())
    meta["hidden_code"]["dtype"] = "torch.nonsense"
    (tmp_path / "r" / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ArtifactError, match="unknown dtype"):
        load_records(tmp_path / "r")


def test_machine_policy_and_extraction_take_a_device(tmp_path):
    from torchrl_a2.analysis import MachinePolicy
    qnet = _tiny_qnet()
    reduced = minimize(MooreMachine.from_rollouts(record_quantized_codes(qnet, 8, seed=1), on_conflict="majority"))
    a = evaluate(MachinePolicy.from_quantized(reduced, qnet), episodes=4, seed=2)
    b = evaluate(MachinePolicy.from_quantized(reduced, qnet, device="cpu"), episodes=4, seed=2, device="cpu")
    assert torch.equal(a.reward, b.reward)


def test_checkpoints_written_on_the_cpu_are_unchanged():
    from torchrl_a2.core.checkpoint import _on_cpu
    state = torch.nn.Linear(2, 2).state_dict()
    assert _on_cpu(state) is state  # nothing rebuilt: the file is byte for byte what it was
    payload = {"a": [torch.zeros(1), {"b": torch.ones(2)}], "c": 3}
    assert _on_cpu(payload) is payload


def test_cli_device_option_exits_2_on_a_bad_value(capsys):
    from torchrl_a2.pipeline.cli import main
    assert main(["evaluate", "--policy", "pd", "--episodes", "2", "--device", "tpu"]) == 2
    assert "device must be" in capsys.readouterr().err
    assert main(["evaluate", "--policy", "pd", "--episodes", "2", "--device", "cpu", "--json", "-"]) == 0


# --- on a GPU (skipped here: no CUDA on the CI machine) -------------------------------------------
@needs_cuda
def test_evaluate_on_cuda_matches_the_cpu():
    policy = _tiny_qnet().policy
    cpu = evaluate(policy, episodes=8, seed=0)
    gpu = evaluate(policy, episodes=8, seed=0, device="cuda")
    assert gpu.reward.device.type == "cpu" and module_device(policy).type == "cpu"  # the caller's module stays put
    torch.testing.assert_close(gpu.regulation_error, cpu.regulation_error, rtol=1e-3, atol=1e-3)


@needs_cuda
def test_extraction_and_machine_policy_on_cuda(tmp_path):
    from torchrl_a2.analysis import MachinePolicy
    qnet = _tiny_qnet().to("cuda")
    records = record_quantized_codes(qnet, 8, seed=1, device="cuda", path=tmp_path / "records")
    reduced = minimize(MooreMachine.from_rollouts(records, on_conflict="majority"))
    policy = MachinePolicy.from_quantized(reduced, qnet, device="cuda")
    res = evaluate(policy, episodes=4, seed=2, device="cuda")
    assert torch.isfinite(res.regulation_error).all()


@needs_cuda
def test_a_checkpoint_written_on_cuda_loads_on_the_cpu(tmp_path):
    from torchrl_a2.modules.quantized import load_quantized, save_quantized
    qnet = _tiny_qnet().to("cuda")
    save_quantized(tmp_path / "q.pt", qnet)
    payload = torch.load(tmp_path / "q.pt", map_location="meta", weights_only=True)
    assert all(t.device.type == "meta" for t in payload["state_dict"].values())
    raw = torch.load(tmp_path / "q.pt", weights_only=True)  # no map_location: saved on the CPU
    assert all(t.device.type == "cpu" for t in raw["state_dict"].values())
    loaded, _ = load_quantized(tmp_path / "q.pt", device="cuda")
    assert module_device(loaded).type == "cuda"
