"""Files the package reads are validated before use: each crafted file of the hardening issue is
refused with the package's own error, naming the file, the field and what was expected."""
import json
import re
import time

import pytest
import torch

from torchrl_a2.analysis import (KeyMooreMachine, MooreMachine, ReducedMooreMachine, RecordsWriter, compact_records,
                                 load_machine, load_records, minimize, synthetic_machine_data)
from torchrl_a2.core.checkpoint import CheckpointError, load_checkpoint
from torchrl_a2.errors import A2Error, ArtifactError, MachineFileError, RecordsError, SweepConfigError


@pytest.fixture(scope="module")
def machines():
    synth = synthetic_machine_data(n_states=5, n_actions=3, n_episodes=12, n_steps=15, seed=1)
    mmn = MooreMachine.from_rollouts(synth.data)
    reduced = minimize(mmn)
    return synth, mmn, reduced, KeyMooreMachine.from_machine(reduced, threshold=0.5)


def _refused(d, match, cls=MachineFileError):
    with pytest.raises(cls, match=match) as info:
        load_machine(json.dumps(d))
    assert isinstance(info.value, ArtifactError) and isinstance(info.value, ValueError)
    return str(info.value)


def test_the_error_types_are_artifact_errors():
    for cls in (MachineFileError, RecordsError, SweepConfigError, CheckpointError):
        assert issubclass(cls, ArtifactError) and issubclass(cls, A2Error) and issubclass(cls, ValueError)


def test_moore_machine_fields_are_typed_and_in_range(machines):
    _, mmn, _, _ = machines
    d = mmn.to_dict()
    _refused({**d, "state_count": "many"}, r"field 'state_count': expected a list of integers, got str")
    for key in ("has_initial", "transition_state", "episode_offsets"):
        _refused({k: v for k, v in d.items() if k != key}, rf"missing field '{key}'")
    _refused({**d, "transition_next": [10 ** 30] + d["transition_next"][1:]},
             r"field 'transition_next': expected a list of integers within int64, found 10000")
    _refused({**d, "transition_state": [-1] + d["transition_state"][1:]}, r"'transition_state': entries must be >= 0")
    _refused({**d, "transition_next": [mmn.n_states] + d["transition_next"][1:]},
             rf"'transition_next': entries must be < {mmn.n_states}")
    with pytest.raises(MachineFileError, match=rf"'state_count': expected {mmn.n_states} entries, found 10000000"):
        MooreMachine.from_dict({**d, "state_count": [1] * 10 ** 7})
    _refused({**d, "state_action": [mmn.n_actions] * mmn.n_states}, r"'state_action': entries must be <")
    _refused({**d, "episode_offsets": [0, 5, 3] + d["episode_offsets"][3:]}, r"'episode_offsets': expected increasing")
    _refused({**d, "hidden_codes": {"width": 3, "codes": ["+-x"]}}, r"'hidden_codes'.codes")
    _refused({**d, "has_initial": 1}, r"'has_initial': expected true or false")
    _refused({**d, "state_mean_action": [[float("inf")]] * mmn.n_states}, r"state_mean_action")
    _refused({**d, "version": 2}, r"'version': expected 1")


def test_a_loaded_machine_names_its_file(machines, tmp_path):
    _, mmn, _, _ = machines
    path = tmp_path / "mmn.json"
    path.write_text(json.dumps({**mmn.to_dict(), "transition_state": [-5] * mmn.n_transitions}))
    for load in (load_machine, MooreMachine.from_json):
        with pytest.raises(MachineFileError, match=rf"machine file {re.escape(str(path))}: field 'transition_state'"):
            load(path)
    path.write_text("{not json")
    with pytest.raises(MachineFileError, match="mmn.json is not valid JSON"):
        load_machine(path)
    with pytest.raises(MachineFileError, match="is not a machine file"):
        load_machine(json.dumps([1, 2]))


def test_reduced_machine_shape_must_match_the_lists_before_allocation(machines):
    _, _, reduced, _ = machines
    d = reduced.to_dict()
    g, x = d["transition_shape"]
    t = time.perf_counter()
    msg = _refused({**d, "transition_shape": [1e6, 1e6]}, r"field 'transition_shape': expected \[")
    assert time.perf_counter() - t < 1 and f"[{g}, {x}]" in msg  # refused, not allocated (7.28 TiB)
    _refused({**d, "transition_shape": [g + 1, x]}, r"'transition_shape'")  # fits in memory: refused too
    row = d["transitions"][0]
    _refused({**d, "transitions": [[row[0], row[1], -3, row[3]]] + d["transitions"][1:]},
             r"'transitions': entries must be >= 0")
    _refused({**d, "transitions": [[row[0], row[1], 10 ** 6, row[3]]] + d["transitions"][1:]},
             rf"'transitions': a successor is 1000000, expected < {g}")
    _refused({**d, "transitions": d["transitions"] + [row]}, r"pair is listed twice")
    _refused({k: v for k, v in d.items() if k != "transitions"}, r"missing field 'transitions'")
    _refused({**d, "state_group": [g] * len(d["state_group"])}, rf"'state_group': entries must be < {g}")
    _refused({**d, "lower_bound": g + 1}, r"'lower_bound': expected an integer in \[0, ")
    _refused({**d, "recorded_observations": {"offsets": [0] * (g + 1), "observations": [0]}},
             r"recorded_observations.offsets")


def test_key_machine_indices_are_in_range(machines):
    _, _, _, kmmn = machines
    d = kmmn.to_dict()
    _refused({k: v for k, v in d.items() if k != "attention"}, r"missing field 'attention'")
    keys = [dict(k) for k in d["key_states"]]
    keys[0]["state"] = 10 ** 9
    _refused({**d, "key_states": keys}, r"'key_states\[0\].state': expected a state in \[0, ")
    visits = [list(v) for v in d["episode_key_visits"]]
    visits[0][0] = kmmn.n_key_states
    _refused({**d, "episode_key_visits": visits}, r"'episode_key_visits\[0\]': entries must be <")
    trans = [dict(t) for t in d["observed_transitions"]]
    trans[0]["target"] = -1
    _refused({**d, "observed_transitions": trans}, r"observed_transitions\[0\]")
    _refused({**d, "threshold": 2}, r"'threshold': expected a number in \(0, 1\]")
    _refused({**d, "attention": [len(d["episodes"]) + 1] * len(d["attention"])}, r"'attention': entries must be <")
    for bad in ([], [1], "6", 6.0):  # found by the fuzz test: a list here was compared with a numpy int
        keys = [dict(k) for k in d["key_states"]]
        keys[-1]["attention"] = bad
        _refused({**d, "key_states": keys}, r"'key_states\[\d+\].attention': expected")
        keys = [dict(k) for k in d["key_states"]]
        keys[-1]["index"] = bad
        _refused({**d, "key_states": keys}, r"'key_states\[\d+\].index': expected")


def _records(tmp_path, n_episodes=12):
    data = compact_records(synthetic_machine_data(n_states=4, n_actions=3, n_episodes=n_episodes, n_steps=6,
                                                  seed=2).data)
    writer = RecordsWriter(tmp_path / "r", episodes=n_episodes)
    writer.write(data)
    writer.close()
    meta_path = tmp_path / "r" / "meta.json"
    meta_path.chmod(0o644)
    return tmp_path / "r", meta_path, json.loads(meta_path.read_text())


def test_records_meta_must_describe_the_files_and_the_writers_dtypes(tmp_path):
    path, meta_path, meta = _records(tmp_path)
    assert load_records(path).batch_size[0] == 12
    smaller = json.loads(json.dumps(meta))
    smaller["shape"] = [8]
    for entry in smaller.values():
        if isinstance(entry, dict):
            entry["shape"][0] = 8
    meta_path.write_text(json.dumps(smaller))
    with pytest.raises(RecordsError, match=r"\.memmap holds \d+ bytes, more than the \d+ of its meta.json shape \[8, "):
        load_records(path)
    relabelled = json.loads(json.dumps(meta))
    relabelled["action"]["dtype"] = "torch.int32"  # same size as float32
    meta_path.write_text(json.dumps(relabelled))
    with pytest.raises(RecordsError, match=r"entry 'action' has dtype 'torch.int32', the records writer writes "
                                           r"torch.float32"):
        load_records(path)
    meta_path.write_text(json.dumps([meta]))
    with pytest.raises(RecordsError, match=r"meta.json does not describe a TensorDict of records"):
        load_records(path)
    wrong = json.loads(json.dumps(meta))
    wrong["initial_hidden_code"]["shape"] = [12, 3]
    meta_path.write_text(json.dumps(wrong))
    with pytest.raises(RecordsError, match=r"entry 'initial_hidden_code' has shape \[12, 3\], expected"):
        load_records(path)


def test_records_refuse_an_unknown_key_and_a_mask_of_other_bytes(tmp_path):
    path, meta_path, meta = _records(tmp_path)
    meta_path.write_text(json.dumps({**meta, "secret": dict(meta["action"])}))
    with pytest.raises(RecordsError, match="entry 'secret' is not a key the records writer writes"):
        load_records(path)
    meta_path.write_text(json.dumps(meta))
    mask = path / "mask.memmap"
    mask.chmod(0o644)
    mask.write_bytes(b"\x07" * mask.stat().st_size)
    with pytest.raises(RecordsError, match="mask holds only 0 and 1"):
        load_records(path)


def _sweep_file(tmp_path, sweep):
    path = tmp_path / "sweep.json"
    path.write_text(json.dumps(sweep))
    return path


def test_sweep_files_are_checked_before_they_are_expanded(tmp_path):
    from torchrl_a2.pipeline.sweep import MAX_SWEEP_CONFIGURATIONS, load_sweep

    cases = [({"grid": {"../../x": [1]}}, r"grid option '../../x' is not a dotted option name"),
             ({"grid": {"bogus": [1, 2]}}, r"grid option 'bogus': unknown run config option 'bogus'"),
             ({"grid": {"net.bogus": [1]}}, r"the base config has no option 'bogus' in 'net'"),
             ({"base": [1, 2], "grid": {"seed": [0]}}, r"sweep 'base' must be an object"),
             ({"grid": {"extract.seed": list(range(1000)), "seed": list(range(1000))}},
              rf"1000000 configurations, more than the {MAX_SWEEP_CONFIGURATIONS}"),
             ({"name": 3, "grid": {"seed": [0]}}, r"sweep 'name' must be a string")]
    for sweep, match in cases:
        path = _sweep_file(tmp_path, sweep)
        t = time.perf_counter()
        with pytest.raises(SweepConfigError, match=rf"sweep file {re.escape(str(path))}: .*{match}"):
            load_sweep(path)
        assert time.perf_counter() - t < 5
    path.write_text("[")
    with pytest.raises(SweepConfigError, match="is not valid JSON"):
        load_sweep(path)
    assert load_sweep(_sweep_file(tmp_path, {"grid": {"extract.seed": [1, 2]}}))["grid"]


def test_a_checkpoint_with_one_infinite_weight_is_refused_naming_the_parameter(tmp_path):
    from torchrl_a2.core.artifacts import load_torch, save_torch
    from torchrl_a2.modules import load_dobnet
    from torchrl_a2.core.pretrained import pretrained_path

    payload = load_torch(pretrained_path("dobnet"))
    name = next(k for k, v in payload["state_dict"].items() if v.is_floating_point())
    payload["state_dict"][name] = payload["state_dict"][name].clone()
    payload["state_dict"][name].view(-1)[0] = float("inf")
    path = save_torch(tmp_path / "dobnet.pt", payload)
    for load in (load_checkpoint, load_dobnet):
        with pytest.raises(CheckpointError, match=rf"dobnet.pt: weight 'state_dict.{name}' holds 1 non-finite"):
            load(path)


def test_a_checkpoint_of_the_wrong_structure_is_refused(tmp_path):
    from torchrl_a2.core.artifacts import save_torch
    from torchrl_a2.modules import load_dobnet

    cases = [({"format": "torchrl_a2", "kind": "dobnet", "config": [1], "state_dict": {}}, "'config' must be a dict"),
             ({"format": "torchrl_a2", "kind": "dobnet", "config": {}, "state_dict": {}},
              "a 'dobnet' checkpoint needs 'config.net'"),
             ({"format": "torchrl_a2", "kind": "dobnet", "config": {"net": {}}, "state_dict": {"w": 1}},
              "'state_dict' must map parameter names to tensors"),
             ({"format": "torchrl_a2", "kind": 3}, "'kind' must be a string")]
    for payload, match in cases:
        path = save_torch(tmp_path / "x.pt", payload)
        with pytest.raises(CheckpointError, match=match):
            load_checkpoint(path)
        if isinstance(payload["kind"], str):
            with pytest.raises(CheckpointError, match=match):
                load_dobnet(path)


# --- values inside a checkpoint's config: checked, never allocated before they are ---------------
def _saved_with(tmp_path, name, kind, payload, section, key, value):
    """A copy of ``payload`` with ``payload[section...][key] = value``, saved as ``name``."""
    from torchrl_a2.core.artifacts import save_torch
    payload = {**payload, section[0]: json.loads(json.dumps(payload[section[0]], default=list))
               if section[0] == "config" else dict(payload[section[0]])}
    node = payload
    for part in section:
        node = node[part]
    node[key] = value
    return save_torch(tmp_path / name, payload)


@pytest.fixture(scope="module")
def module_checkpoints(tmp_path_factory):
    from torchrl_a2.core.artifacts import load_torch
    from torchrl_a2.controllers.hybrid import HybridController
    from torchrl_a2.explain.fitted_hybrid import save_hybrid
    from torchrl_a2.modules import DOBNet, DOBNetConfig, action_quantizer, hidden_quantizer, save_dobnet, save_quantizer
    from torchrl_a2.modules import BalancedTernaryQuantizer
    from torchrl_a2.core.pretrained import pretrained_path
    from torchrl_a2.modules.quantized import QuantizedDOBNet, save_quantized

    root = tmp_path_factory.mktemp("modules")
    net = DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,), critic_cells=(8,), aux_horizons=(0,)))
    save_dobnet(root / "dobnet.pt", net)
    save_quantizer(root / "qbn.pt", action_quantizer(3, 2, seed=0))
    save_quantized(root / "quantized_dobnet.pt", QuantizedDOBNet(
        net, BalancedTernaryQuantizer.fit(torch.randn(64, 6), 8, "observation"), action_quantizer(3, 2, seed=0),
        hidden_quantizer(8, 6, (16,), (16,), seed=0)))
    save_hybrid(root / "hybrid_controller.pt", HybridController(torch.zeros(3, 5), torch.zeros(3, 3, 4, 3),
                                                                torch.zeros(3, 3, 3)))
    payloads = {p.stem: load_torch(p) for p in root.glob("*.pt")}
    payloads["axis_moore_net"] = load_torch(pretrained_path("axis_machine"))
    return payloads


def _loader(kind):
    from torchrl_a2.explain.fitted_hybrid import load_hybrid
    from torchrl_a2.modules import load_axis_machine, load_dobnet, load_quantizer
    from torchrl_a2.modules.quantized import load_quantized
    return {"dobnet": load_dobnet, "qbn": load_quantizer, "quantized_dobnet": load_quantized,
            "axis_moore_net": load_axis_machine, "hybrid_controller": load_hybrid}[kind]


@pytest.mark.parametrize("kind, section, key, value, match", [
    ("dobnet", ("config", "net"), "hidden_size", -3, r"field 'config.net.hidden_size' must be a positive int, got "
                                                     r"the int -3"),
    ("dobnet", ("config", "net"), "head_cells", [8, "x"], r"field 'config.net.head_cells' must be a list of "
                                                          r"non-negative ints"),
    ("dobnet", ("config", "net"), "action_bound", float("nan"), r"'config.net.action_bound' must be a finite number"),
    ("dobnet", ("config", "net"), "head_cells", [0], r"weights do not match field 'config.net': weight 'state_dict"
                                                      r"\.head\.module\.mlp\.0\.weight' has shape \[8, 8\] in the "
                                                      r"file, but the config makes it \[0, 8\]"),
    # A size of a trillion: refused from its shape, without allocating it (built on the meta device first).
    ("dobnet", ("config", "net"), "hidden_size", 10 ** 12, r"field 'config.net' does not describe a module|weights "
                                                          r"do not match field 'config.net'"),
    ("dobnet", ("config", "net"), "critic_cells", [10 ** 6], r"the weights do not match field 'config.net': weight "
                                                            r"'state_dict.critic_net.0.weight' has shape \[8, "),
    ("dobnet", ("config",), "max_steps", 0, r"field 'config.max_steps' must be a positive int, got 0"),
    ("quantized_dobnet", ("config", "net"), "hidden_size", -1, r"'config.net.hidden_size' must be a positive int"),
    ("quantized_dobnet", ("config", "hidden"), "code_width", 10 ** 7, r"weights do not match field 'config.hidden'"),
    ("quantized_dobnet", ("config", "observation"), "digits", [-2], r"field 'config.observation' does not describe"),
    ("quantized_dobnet", ("config", "action"), "encoder_cells", 5, r"field 'config.action' does not describe"),
    ("qbn", ("config",), "in_features", 10 ** 9, r"weights do not match field 'config': weight 'state_dict.encoder"),
    ("qbn", ("config",), "code_width", "two", r"field 'config' does not describe a module"),
    ("axis_moore_net", ("config", "net"), "state_units", 0, r"'config.net.state_units' must be a positive int"),
    ("axis_moore_net", ("config", "net"), "cells", [10 ** 8, 128], r"weights do not match field 'config.net'"),
    ("axis_moore_net", ("config", "observation"), "in_features", 10 ** 9,
     r"field 'config.net' does not describe a module: observation_quantizer must be a Quantizer of one axis's"),
    ("hybrid_controller", ("config",), "bound", -2.0, r"field 'config.bound' must be a finite number > 0, got -2.0"),
    ("hybrid_controller", ("config",), "dt", "x", r"field 'config.dt' must be a finite number > 0, got 'x'"),
    ("hybrid_controller", ("state",), "mass", torch.zeros(7), r"field 'state' does not describe a hybrid controller"),
    ("hybrid_controller", ("state",), "law", torch.zeros(2, 5), r"field 'state' does not describe .*law must have "
                                                               r"shape \[3, 5\]"),
    ("hybrid_controller", ("state",), "gravity", torch.zeros(4), r"'state.gravity' must hold 3 numbers"),
    ("hybrid_controller", ("state",), "mass", "heavy", r"field 'state.mass' must be a number or a tensor"),
])
def test_a_bad_value_inside_a_checkpoints_config_is_refused_naming_file_and_field(module_checkpoints, tmp_path, kind,
                                                                                  section, key, value, match):
    """Values that make the module builders raise ValueError, TypeError, KeyError or RuntimeError
    (or allocate terabytes) come out as a CheckpointError naming the file and the field."""
    path = _saved_with(tmp_path, f"{kind}.pt", kind, module_checkpoints[kind], section, key, value)
    t = time.perf_counter()
    with pytest.raises(CheckpointError, match=match) as info:
        _loader(kind)(path)
    assert str(path) in str(info.value) and time.perf_counter() - t < 10


def test_a_valid_checkpoint_still_loads_after_the_checks(module_checkpoints, tmp_path):
    from torchrl_a2.core.artifacts import save_torch
    for kind, payload in module_checkpoints.items():
        loaded = _loader(kind)(save_torch(tmp_path / f"{kind}.pt", payload))
        module = loaded[0] if isinstance(loaded, tuple) else loaded
        assert all(t.device.type == "cpu" for t in module.state_dict().values()), kind


def test_recorded_codes_that_are_not_ternary_are_a_records_error(tmp_path):
    """A record whose codes were overwritten loads (its dtypes and sizes are right), and the machine
    built from it refuses the codes with the package's RecordsError, not a bare ValueError."""
    import numpy as np
    path, _, meta = _records(tmp_path)
    hidden = path / "hidden_code.memmap"
    hidden.chmod(0o644)
    raw = np.fromfile(hidden, dtype=np.int8)
    raw[3] = 7
    raw.tofile(hidden)
    assert meta["hidden_code"]["dtype"] == "torch.int8"
    data = load_records(path)
    with pytest.raises(RecordsError, match=r"`hidden_code` must hold ternary codes in \{-1, 0, 1\}, found 7"):
        MooreMachine.from_rollouts(data)
