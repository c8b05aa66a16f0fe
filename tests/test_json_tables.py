"""The machine JSON's fast paths: integer arrays written as their lists, tables read as arrays,
each giving exactly what plain ``json`` gives (issue 30: the reduced machine is millions of numbers)."""
import json

import numpy as np
import pytest

from torchrl_a2.analysis import MooreMachine, minimize, synthetic_machine_data
from torchrl_a2.analysis._json import dump_json, load_json
from torchrl_a2.analysis.io import load_machine
from torchrl_a2.analysis.reduced import ReducedMooreMachine
from torchrl_a2.errors import MachineFileError


def _plain(value) -> str:
    return json.dumps(value, separators=(",", ":"))


@pytest.mark.parametrize("arr", [np.zeros((0, 4), np.int64), np.arange(12).reshape(3, 4)[:, ::2],
                                 np.array([[-2 ** 63, 2 ** 63 - 1]]), np.arange(5, dtype=np.int32),
                                 np.array([7], dtype=np.uint8)])
def test_dump_json_writes_integer_arrays_as_their_lists(arr):
    d = {"a": arr, "nested": {"b": arr, "c": "x\u00e9"}, "f": [0.1, float("nan"), None]}
    plain = {"a": arr.tolist(), "nested": {"b": arr.tolist(), "c": "x\u00e9"}, "f": [0.1, float("nan"), None]}
    assert dump_json(d) == _plain(plain)


def test_dump_json_refuses_float_arrays():
    with pytest.raises(TypeError, match="integer arrays"):
        dump_json({"a": np.zeros(2)})


@pytest.mark.parametrize("text", [
    '{"t":[[1,2],[3,4]],"u":1}', '{ "t" : [[1,2],[3,4]] , "u" : 1 }\n', '{"t":[[1, 2],[3,4]]}',
    '{"t":[[1,2],[3]]}', '{"t":[[1,2,3],[4]]}', '{"t":[[1],[2,3]]}', '{"t":[[]]}', '{"t":[]}', '{"t":[[[1]]]}',
    '{"t":[[-1,0]]}', '{"t":[[99999999999999999999,1]]}', '{"t":[[1,2]],"t":[[3,4]]}', '{"a":{"t":[[1]]},"t":[[2]]}',
    '{"t":[[1.5,2]]}', '{"t":[[1e3,2]]}', '{}', '{"t":"[[1,2]]"}', '{"t":[[1,2]] ,"s":"]]"}',
])
def test_load_json_tables_read_what_json_reads(text):
    got = load_json(text, ("t",))
    assert {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in got.items()} == json.loads(text)


def test_load_json_tables_are_arrays_when_written_by_dump_json():
    got = load_json(dump_json({"t": np.arange(8).reshape(4, 2)}), ("t",))
    assert isinstance(got["t"], np.ndarray) and got["t"].dtype == np.int64 and got["t"].shape == (4, 2)


@pytest.mark.parametrize("text", ['{"t":[[01,2]]}', '{"t":[[1,2]]', '{"t":[[1,2]]} x', '{"t":[[1,2],]}',
                                  '{"t" [[1,2]]}', '{"t":[[1,2]],}', '{"t":[[1,,2]]}', '{"t":[[1,2]]}}'])
def test_load_json_tables_refuse_what_json_refuses(text):
    with pytest.raises(json.JSONDecodeError):
        json.loads(text)
    with pytest.raises(MachineFileError, match="not valid JSON"):
        load_json(text, ("t",))


def test_reduced_machine_round_trip_through_the_fast_paths(tmp_path):
    synth = synthetic_machine_data(n_states=6, n_actions=4, n_episodes=30, n_steps=30, seed=0)
    reduced = minimize(MooreMachine.from_rollouts(synth.data))
    path = tmp_path / "reduced.json"
    text = reduced.to_json(path)
    assert text == _plain(reduced.to_dict()) == path.read_text()
    slow = ReducedMooreMachine.from_dict(json.loads(text))
    for loaded in (ReducedMooreMachine.from_json(path), load_machine(path)):
        assert loaded == slow and loaded.stats == slow.stats
        assert all(getattr(loaded, k).dtype == getattr(slow, k).dtype for k in ReducedMooreMachine._ARRAYS)
