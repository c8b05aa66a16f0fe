"""Building at scale (issue 30): the chunked, streamed build and the chunked incompatibility stage give
exactly what the in-memory ones give."""
import numpy as np
import pytest
import torch

import torchrl_a2.analysis.moore as moore
from torchrl_a2.analysis import MooreMachine, synthetic_machine_data
from torchrl_a2.analysis.minimize import incompatibility as inc
from torchrl_a2.analysis.recording import RecordsWriter, compact_records


def _data():
    return synthetic_machine_data(n_states=10, n_actions=6, n_episodes=40, n_steps=30, seed=4,
                                  hidden_codes_per_state=15, observation_codes_per_symbol=25).data


def _in_memory(data, on_conflict="raise"):
    """The machine built from the whole data at once (the path of flat layouts)."""
    original = moore._episode_chunks
    moore._episode_chunks = lambda d: None
    try:
        return MooreMachine.from_rollouts(data, on_conflict=on_conflict)
    finally:
        moore._episode_chunks = original


def _same(a, b):
    assert a == b
    assert (a.state_mean_action is None) == (b.state_mean_action is None)
    if a.state_mean_action is not None:  # bit for bit, not only close
        assert np.array_equal(a.state_mean_action, b.state_mean_action, equal_nan=True)


def test_streamed_build_from_memmaps_is_the_in_memory_machine(tmp_path, monkeypatch):
    data = _data()
    monkeypatch.setattr(moore, "CHUNK_STEPS", 70)  # 2 episodes a chunk: 20 chunks
    path = tmp_path / "records"
    writer = RecordsWriter(path, episodes=40)
    compact = compact_records(data)
    writer.write(compact[:17]), writer.write(compact[17:])
    records = writer.close()
    reference = _in_memory(data)
    _same(MooreMachine.from_rollouts(data), reference)
    _same(MooreMachine.from_rollouts(records), reference)


def test_streamed_build_keeps_masks_initial_actions_and_conflicts(monkeypatch):
    data = _data()
    g = torch.Generator().manual_seed(1)
    lengths = torch.randint(1, 31, (40,), generator=g)
    data["mask"] = torch.arange(30)[None] < lengths[:, None]
    data["initial_action_code"] = torch.zeros(40, 30, 4)
    ac = data["action_code"].clone()
    ac[::5, 3, 0] = -ac[::5, 3, 0] + (ac[::5, 3, 0] == 0).to(ac.dtype)  # some states emit two actions
    data["action_code"] = ac
    monkeypatch.setattr(moore, "CHUNK_STEPS", 50)
    reference = _in_memory(data, "majority")
    assert reference.conflicts
    _same(MooreMachine.from_rollouts(data, on_conflict="majority"), reference)
    with pytest.raises(ValueError, match="contradicts itself"):
        MooreMachine.from_rollouts(data)


def test_a_bad_chunk_is_refused_as_the_whole_data_is(monkeypatch):
    data = _data()
    mask = torch.ones(40, 30, dtype=torch.bool)
    mask[33] = False  # an empty episode in a late chunk
    data["mask"] = mask
    monkeypatch.setattr(moore, "CHUNK_STEPS", 60)
    with pytest.raises(ValueError) as streamed:
        MooreMachine.from_rollouts(data)
    with pytest.raises(ValueError) as whole:
        _in_memory(data)
    assert str(streamed.value) == str(whole.value) and "[33]" in str(whole.value)


def test_a_hash_collision_falls_back_to_the_exact_build(monkeypatch):
    data = _data()
    reference = _in_memory(data)
    monkeypatch.setattr(moore, "CHUNK_STEPS", 100)
    monkeypatch.setattr(moore, "hash_keys", lambda k: (np.arange(len(k)) % 3).astype(np.uint64))
    _same(MooreMachine.from_rollouts(data), reference)


@pytest.mark.parametrize("max_group", [64, None, 2])
@pytest.mark.parametrize("packed", [True, False])
def test_chunked_incompatibility_is_the_reference(monkeypatch, max_group, packed):
    machine = MooreMachine.from_rollouts(synthetic_machine_data(n_states=20, n_actions=12, n_episodes=60,
                                                                n_steps=60, seed=2).data)
    c = inc._shared_observation_constraints(machine, max_group)
    ip, iq = inc._incompatible_from_constraints(machine, c)
    monkeypatch.setattr(inc, "PAIR_CHUNK", 500)
    if not packed:
        monkeypatch.setattr(inc, "PACK_LIMIT", 0)
    a, b, n = inc._incompatible_streamed(machine, max_group)
    assert len(ip) > 0 and n == len(c.p)
    assert np.array_equal(a, ip) and np.array_equal(b, iq)
