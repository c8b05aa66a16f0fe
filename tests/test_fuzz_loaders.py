"""Fuzzing every loader with malformed files: only the package's documented errors (A2Error) come out.

Mutated valid machine files (all three types: fields dropped, retyped, set out of range), random and
truncated bytes, torch files of wrong structures, damaged record folders and sweep files. A file the
loader accepts must then be usable (its summary, edges and JSON round trip work). A handful of
examples per loader runs in the fast set; ``-m slow`` runs a few hundred.
"""
import json
import shutil

import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from torchrl_a2.analysis import (KeyMooreMachine, MooreMachine, ReducedMooreMachine, RecordsWriter, compact_records,
                                 load_machine, load_records, minimize, synthetic_machine_data)
from torchrl_a2.errors import A2Error

FAST = settings(max_examples=10, deadline=None, suppress_health_check=list(HealthCheck), database=None)
SLOW = settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck), database=None)

_SYNTH = synthetic_machine_data(n_states=4, n_actions=3, n_episodes=6, n_steps=8, seed=0)
_MMN = MooreMachine.from_rollouts(_SYNTH.data)
_REDUCED = minimize(_MMN)
_KEY = KeyMooreMachine.from_machine(_REDUCED, threshold=0.5, structural=True)
MACHINES = {cls.__name__: m.to_dict() for cls, m in ((MooreMachine, _MMN), (ReducedMooreMachine, _REDUCED),
                                                     (KeyMooreMachine, _KEY))}
CLASSES = {"MooreMachine": MooreMachine, "ReducedMooreMachine": ReducedMooreMachine, "KeyMooreMachine": KeyMooreMachine}

# JSON values an attacker would try: huge and negative ints, floats, non-finite numbers, strings, nesting.
_SCALARS = st.one_of(st.none(), st.booleans(), st.integers(-3, 3), st.integers(-2 ** 70, 2 ** 70),
                     st.sampled_from([10 ** 30, -1, 2 ** 63, 10 ** 6, 1e6, float("inf"), float("nan")]),
                     st.floats(allow_nan=True), st.text(max_size=4))
JSON = st.recursive(_SCALARS, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner,
                                                                                          max_size=3), max_leaves=8)


def _paths(obj, prefix=(), depth=0):
    """Every path (keys and list indices, the first few of each list) into a JSON value."""
    out = [prefix] if prefix else []
    if depth >= 4:
        return out
    items = obj.items() if isinstance(obj, dict) else enumerate(obj[:3]) if isinstance(obj, list) else ()
    for k, v in items:
        out += _paths(v, prefix + (k,), depth + 1)
    return out


def _mutate(d, path, how, value):
    d = json.loads(json.dumps(d))
    node = d
    for k in path[:-1]:
        node = node[k]
    last = path[-1]
    if how == "drop" and isinstance(node, dict):
        del node[last]
    elif how == "drop":
        del node[last]
    elif how == "shift" and isinstance(node[last], int) and not isinstance(node[last], bool):
        node[last] = node[last] + value if isinstance(value, int) and not isinstance(value, bool) else -node[last] - 1
    else:
        node[last] = value
    return d


@st.composite
def mutated_machine(draw):
    kind = draw(st.sampled_from(sorted(MACHINES)))
    d = MACHINES[kind]
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(_paths(d)))
        d = _mutate(d, path, draw(st.sampled_from(["drop", "retype", "shift"])), draw(JSON))
    return kind, d


def _use(machine):
    """What a caller does next with a loaded machine: nothing may fail outside the package's errors."""
    machine.summary()
    machine.edges()
    assert type(machine).from_dict(json.loads(json.dumps(machine.to_dict()))) == machine
    if isinstance(machine, (MooreMachine, ReducedMooreMachine)) and machine.n_episodes:
        machine.episode_states(machine.n_episodes - 1)
    if isinstance(machine, KeyMooreMachine):
        machine.key_sequences(), machine.threshold_sweep([0.5, 1.0]), machine.relay_states


def _check_machine(kind, d):
    for load in (lambda: CLASSES[kind].from_dict(d), lambda: load_machine(json.dumps(d)),
                 lambda: CLASSES[kind].from_json(json.dumps(d))):
        try:
            machine = load()
        except A2Error:
            continue
        _use(machine)


@FAST
@given(mutated_machine())
def test_mutated_machine_files_raise_only_package_errors(case):
    _check_machine(*case)


@pytest.mark.slow
@SLOW
@given(mutated_machine())
def test_mutated_machine_files_raise_only_package_errors_many(case):
    _check_machine(*case)


@FAST
@given(st.binary(max_size=64) | st.text(max_size=64).map(str.encode), st.sampled_from(["{", "[", ""]))
def test_random_bytes_as_machine_files(tmp_path_factory, raw, head):
    path = tmp_path_factory.mktemp("m") / "machine.json"
    path.write_bytes(head.encode() + raw)
    for load in (load_machine, MooreMachine.from_json, ReducedMooreMachine.from_json, KeyMooreMachine.from_json):
        with pytest.raises(A2Error):
            load(path)


# ---------------------------------------------------------------------- checkpoints
def _tiny_checkpoints(root):
    from torchrl_a2.modules import (BalancedTernaryQuantizer, DOBNet, DOBNetConfig, action_quantizer, hidden_quantizer,
                                    save_dobnet, save_quantizer)
    from torchrl_a2.modules.quantized import QuantizedDOBNet, save_quantized

    torch.manual_seed(0)
    net = DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,), critic_cells=(8,), aux_horizons=(0,)))
    save_dobnet(root / "dobnet.pt", net)
    save_quantizer(root / "qbn.pt", action_quantizer(3, 2, seed=0))
    q = QuantizedDOBNet(net, BalancedTernaryQuantizer.fit(torch.randn(64, 6), 8, "observation"),
                        action_quantizer(3, 2, seed=0), hidden_quantizer(8, 6, (16,), (16,), seed=0))
    save_quantized(root / "quantized_dobnet.pt", q)
    from torchrl_a2.core.pretrained import pretrained_path
    shutil.copy(pretrained_path("axis_machine"), root / "axis_moore_net.pt")
    from torchrl_a2.controllers.hybrid import HybridController
    from torchrl_a2.explain.fitted_hybrid import save_hybrid
    save_hybrid(root / "hybrid_controller.pt", HybridController(torch.randn(3, 5), torch.randn(3, 3, 4, 3),
                                                                torch.randn(3, 3, 3)))


def _loaders():
    from torchrl_a2.core.checkpoint import load_checkpoint
    from torchrl_a2.explain.fitted_hybrid import load_hybrid
    from torchrl_a2.modules import load_axis_machine, load_dobnet, load_quantizer
    from torchrl_a2.modules.quantized import load_quantized

    return {"dobnet": load_dobnet, "qbn": load_quantizer, "quantized_dobnet": load_quantized,
            "axis_moore_net": load_axis_machine, "hybrid_controller": load_hybrid, "any": load_checkpoint}


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    from torchrl_a2.core.artifacts import load_torch

    root = tmp_path_factory.mktemp("ckpt")
    _tiny_checkpoints(root)
    return root, {p.stem: load_torch(p) for p in root.glob("*.pt")}


def _all_raise_package_errors(path, loaders):
    for load in loaders:
        try:
            load(path)
        except A2Error:
            pass


_TENSORS = st.sampled_from([torch.zeros(3), torch.full((2, 2), float("inf")), torch.tensor([float("nan")]),
                            torch.zeros(0), torch.ones(2, dtype=torch.int64), torch.zeros(3, 5)])
_PLAIN = st.recursive(_SCALARS | _TENSORS, lambda inner: st.lists(inner, max_size=3)
                      | st.dictionaries(st.sampled_from(["net", "state_dict", "config", "w", "law", "x"]), inner,
                                        max_size=3), max_leaves=6)


@st.composite
def wrong_payload(draw, payloads):
    """A payload of a valid checkpoint with entries dropped or replaced (or a payload made up)."""
    kind = draw(st.sampled_from(sorted(payloads) + ["hybrid_controller", "made up"]))
    if kind not in payloads:
        return kind, {"format": "torchrl_a2", "kind": kind if kind != "made up" else draw(_PLAIN),
                      **draw(st.dictionaries(st.sampled_from(["config", "state_dict", "state", "model"]), _PLAIN))}
    payload = dict(payloads[kind])
    payload["config"] = json.loads(json.dumps(payload["config"]))
    key = draw(st.sampled_from(sorted(payload)))
    if draw(st.booleans()):
        payload.pop(key)
    elif key == "config" and isinstance(payload["config"], dict) and payload["config"] and draw(st.booleans()):
        sub = draw(st.sampled_from(sorted(payload["config"])))
        payload["config"][sub] = draw(_PLAIN)
    else:
        payload[key] = draw(_PLAIN)
    return kind, payload


def _check_wrong_payload(checkpoints, case, tmp_path_factory):
    from torchrl_a2.core.artifacts import save_torch

    _, payloads = checkpoints
    kind, payload = case
    path = save_torch(tmp_path_factory.mktemp("w") / "x.pt", payload)
    loaders = _loaders()
    _all_raise_package_errors(path, [loaders["any"]] + ([loaders[kind]] if kind in loaders else []))


@FAST
@given(data=st.data())
def test_wrong_checkpoint_structures_raise_only_package_errors(checkpoints, tmp_path_factory, data):
    _check_wrong_payload(checkpoints, data.draw(wrong_payload(checkpoints[1])), tmp_path_factory)


@pytest.mark.slow
@SLOW
@given(data=st.data())
def test_wrong_checkpoint_structures_raise_only_package_errors_many(checkpoints, tmp_path_factory, data):
    _check_wrong_payload(checkpoints, data.draw(wrong_payload(checkpoints[1])), tmp_path_factory)


# Values an attacker would put inside a config section (``config.net``, a quantizer's config, a
# hybrid controller's constants): sizes of a trillion, negative and zero sizes, wrong types, lists of them.
_SIZES = st.sampled_from([0, -1, -3, 1, 2, 10 ** 6, 10 ** 9, 10 ** 12, 2 ** 63, 10 ** 30, 0.5, float("nan"),
                          float("inf"), True, None, "x", [], [0], [-1], [10 ** 9], [1, "a"], {}])


@st.composite
def mutated_config_value(draw, payloads):
    """A valid checkpoint whose config (or hybrid state) has one to three values inside it replaced,
    shifted or dropped: ``config.net.hidden_size``, ``config.net.head_cells[0]``, ``config.hidden.code_width``..."""
    kind = draw(st.sampled_from(sorted(payloads)))
    payload = dict(payloads[kind])
    top = "state" if kind == "hybrid_controller" and draw(st.booleans()) else "config"
    section = json.loads(json.dumps(payload[top], default=lambda t: t.tolist()))
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(section) if len(p) >= (2 if top == "config" and kind != "qbn" and
                                                          kind != "hybrid_controller" else 1)]
        if not paths:
            break
        how = draw(st.sampled_from(["retype", "retype", "shift", "drop"]))
        section = _mutate(section, draw(st.sampled_from(paths)), how, draw(_SIZES | JSON))
    if top == "state":  # the controller's tensors stay tensors where they are (rectangular) lists of numbers
        section = {k: _tensor(v) for k, v in section.items()}
    payload[top] = section
    return kind, payload


def _tensor(v):
    if not isinstance(v, list):
        return v
    try:
        return torch.tensor(v, dtype=torch.float32)
    except (ValueError, TypeError, RuntimeError, OverflowError):
        return v


def _check_config_value(case, tmp_path_factory):
    from torchrl_a2.core.artifacts import save_torch

    kind, payload = case
    path = save_torch(tmp_path_factory.mktemp("v") / f"{kind}.pt", payload)
    _all_raise_package_errors(path, [_loaders()["any"], _loaders()[kind]])


@FAST
@given(data=st.data())
def test_mutated_values_inside_checkpoint_configs_raise_only_package_errors(checkpoints, tmp_path_factory, data):
    """Values inside ``config.net`` (and the quantizers' sections, the controller's constants) that
    the module builders would choke on, or allocate terabytes for: only the package's errors."""
    _check_config_value(data.draw(mutated_config_value(checkpoints[1])), tmp_path_factory)


@pytest.mark.slow
@SLOW
@given(data=st.data())
def test_mutated_values_inside_checkpoint_configs_raise_only_package_errors_many(checkpoints, tmp_path_factory,
                                                                                   data):
    _check_config_value(data.draw(mutated_config_value(checkpoints[1])), tmp_path_factory)


@FAST
@given(st.binary(max_size=256), st.floats(0, 1), st.sampled_from(["dobnet", "qbn", "quantized_dobnet",
                                                                   "axis_moore_net"]))
@example(b"", 1.0, "qbn")  # the whole file but one byte
def test_random_and_truncated_checkpoint_bytes(checkpoints, tmp_path_factory, raw, cut, kind):
    root, _ = checkpoints
    loaders = _loaders()
    folder = tmp_path_factory.mktemp("b")
    good = (root / f"{kind}.pt").read_bytes()
    # at least one byte short: the whole file (cut 1.0, which hypothesis tries) is a good checkpoint
    truncated = good[:min(int(len(good) * cut), len(good) - 1)]
    for name, data in (("random.pt", raw), ("truncated.pt", truncated)):
        (folder / name).write_bytes(data)
        for load in (loaders["any"], loaders[kind], loaders["hybrid_controller"]):
            with pytest.raises(A2Error):
                load(folder / name)


# ---------------------------------------------------------------------- records
@pytest.fixture(scope="module")
def records(tmp_path_factory):
    root = tmp_path_factory.mktemp("records")
    data = compact_records(synthetic_machine_data(n_states=4, n_actions=3, n_episodes=5, n_steps=6, seed=1).data)
    writer = RecordsWriter(root / "r", episodes=5)
    writer.write(data)
    writer.close()
    return root / "r", json.loads((root / "r" / "meta.json").read_text())


@st.composite
def damaged_records(draw, meta):
    """A meta.json mutated like a machine file, and maybe a file cut, extended or overwritten."""
    for _ in range(draw(st.integers(1, 2))):
        meta = _mutate(meta, draw(st.sampled_from(_paths(meta))), draw(st.sampled_from(["drop", "retype", "shift"])),
                       draw(JSON | st.sampled_from(["torch.int32", "torch.float64", "torch.uint8", "torch.bool"])))
    files = sorted(k for k, v in meta.items() if isinstance(v, dict)) or ["mask"]
    damage = draw(st.sampled_from([None, "cut", "extend", "bytes"]))
    return meta, draw(st.sampled_from(files)), damage, draw(st.binary(min_size=1, max_size=8))


def _check_records(records, case, tmp_path_factory):
    src, _ = records
    meta, name, damage, raw = case
    path = tmp_path_factory.mktemp("d") / "r"
    shutil.copytree(src, path)
    for p in path.iterdir():
        p.chmod(0o644)
    (path / "meta.json").write_text(json.dumps(meta))
    file = path / f"{name}.memmap"
    if damage and file.exists():
        data = file.read_bytes()
        file.write_bytes({"cut": data[:len(data) // 2], "extend": data + raw,
                          "bytes": (raw * len(data))[:len(data)]}[damage])
    try:
        data = load_records(path)
    except A2Error:
        return
    try:
        MooreMachine.from_rollouts(data)
    except A2Error:  # codes that are not ternary: refused by the analysis (a RecordsError)
        pass


@FAST
@given(data=st.data())
def test_damaged_records_raise_only_package_errors(records, tmp_path_factory, data):
    _check_records(records, data.draw(damaged_records(records[1])), tmp_path_factory)


@pytest.mark.slow
@SLOW
@given(data=st.data())
def test_damaged_records_raise_only_package_errors_many(records, tmp_path_factory, data):
    _check_records(records, data.draw(damaged_records(records[1])), tmp_path_factory)


# ---------------------------------------------------------------------- sweeps
_SWEEP = {"name": "s", "base": {"extract": {"episodes": 6}}, "grid": {"extract.seed": [1, 2], "seed": [0]}}
_OPTIONS = st.sampled_from(["seed", "extract.seed", "../../x", "bogus", "net.hidden_size", "extract", "",
                            "a..b", "seed.x", "platform.max_steps", "evaluate.episodes"])


@st.composite
def mutated_sweep(draw):
    sweep = _mutate(_SWEEP, draw(st.sampled_from(_paths(_SWEEP))), draw(st.sampled_from(["drop", "retype", "shift"])),
                    draw(JSON))
    if draw(st.booleans()) and isinstance(sweep.get("grid"), dict):
        sweep["grid"][draw(_OPTIONS)] = draw(st.lists(JSON, max_size=3) | JSON)
    return sweep


def _check_sweep(tmp_path_factory, sweep):
    from torchrl_a2.pipeline.sweep import load_sweep

    path = tmp_path_factory.mktemp("s") / "sweep.json"
    path.write_text(json.dumps(sweep))
    try:
        load_sweep(path)
    except A2Error:
        pass


@FAST
@given(mutated_sweep())
def test_mutated_sweep_files_raise_only_package_errors(tmp_path_factory, sweep):
    _check_sweep(tmp_path_factory, sweep)


@pytest.mark.slow
@settings(max_examples=100, deadline=None, suppress_health_check=list(HealthCheck), database=None)
@given(mutated_sweep())
def test_mutated_sweep_files_raise_only_package_errors_many(tmp_path_factory, sweep):
    _check_sweep(tmp_path_factory, sweep)
