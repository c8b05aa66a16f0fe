"""MooreMachine from recorded codes: indexing, transitions, episodes, conflicts, bad input, JSON."""
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_a2.analysis import MooreMachine, synthetic_machine_data
from torchrl_a2.analysis._codes import CodeIndex, pack_codes, unique_rows


def onehot_codes(labels, width):
    """Distinct ternary codes per label: label k -> +1 at position k (0: all zeros... avoided)."""
    labels = np.asarray(labels)
    out = np.zeros(labels.shape + (width,), dtype=np.float32)
    np.put_along_axis(out, labels[..., None] % width, 1.0, axis=-1)
    out[labels >= width] *= -1  # a second set of codes for labels >= width
    return torch.from_numpy(out)


def rollouts(states, observations, actions, width=8, initial=None, mask=None):
    """TensorDict [E, T] from label arrays (hidden/observation/action labels)."""
    states, observations, actions = map(np.asarray, (states, observations, actions))
    fields = {
        "hidden_code": onehot_codes(states, width),
        "observation_code": onehot_codes(observations, width),
        "action_code": onehot_codes(actions, width),
    }
    e, t = states.shape
    if initial is not None:
        fields["initial_hidden_code"] = onehot_codes(np.asarray(initial), width)[:, None].expand(e, t, width)
    if mask is not None:
        fields["mask"] = torch.as_tensor(mask)
    return TensorDict(fields, batch_size=[e, t])


def test_codes_pack_unique_lookup():
    codes = np.array([[1, 0, -1], [0, 0, 0], [1, 0, -1], [-1, 1, 1]], dtype=np.int8)
    uniq, inverse = unique_rows(codes)
    assert uniq.tolist() == [[1, 0, -1], [0, 0, 0], [-1, 1, 1]]  # numbered by first appearance
    assert inverse.tolist() == [0, 1, 0, 2]
    assert len({tuple(k) for k in pack_codes(codes).tolist()}) == 3
    index = CodeIndex(uniq)
    assert index.lookup(np.array([[-1, 1, 1], [1, 1, 1]])).tolist() == [2, -1]
    big = np.repeat(codes, 100, axis=0)  # the sort-based path (> 256 rows)
    assert (index.lookup(big) == np.repeat(inverse, 100)).all()
    assert index.nearest(np.array([1, 1, -1])) == 0


def test_build_transitions_actions_episodes():
    # Episode 0: states 0 1 2, episode 1: states 0 2 1; observations name the successor.
    states = [[0, 1, 2], [0, 2, 1]]
    observations = [[5, 1, 2], [5, 2, 1]]
    actions = [[0, 1, 2], [0, 2, 1]]
    mmn = MooreMachine.from_rollouts(rollouts(states, observations, actions, initial=[7, 7]))
    assert mmn.has_initial and mmn.n_states == 4 and mmn.n_observations == 3 and mmn.n_actions == 3
    # The initial state is state 0 (first appearance) and has no recorded action.
    assert mmn.state_action[0] == -1 and mmn.initial_states.tolist() == [0]
    assert mmn.n_transitions == 5  # (init, o5) -> h0 (twice, one pair), and 4 later ones
    init = 0
    h = {lab: i for i, lab in enumerate([0, 1, 2], start=1)}
    o = CodeIndex(mmn.observation_codes).lookup(onehot_codes(np.array([5, 1, 2]), 8).numpy().astype(np.int8))
    assert mmn.successor(init, o[0]) == h[0]
    assert mmn.successor(h[0], o[1]) == h[1] and mmn.successor(h[1], o[2]) == h[2]
    assert mmn.successor(h[0], o[2]) == h[2] and mmn.successor(h[2], o[1]) == h[1]
    assert mmn.successor(h[1], o[1]) == -1
    counts = dict(zip(zip(mmn.transition_state.tolist(), mmn.transition_observation.tolist()),
                      mmn.transition_count.tolist()))
    assert counts[(init, o[0])] == 2
    assert mmn.episode_states(0).tolist() == [init, h[0], h[1], h[2]]
    assert mmn.episode_observations(1).tolist() == [o[0], o[2], o[1]]
    assert mmn.state_count.tolist() == [2, 2, 2, 2]


def test_without_initial_and_masked_episodes():
    states = [[0, 1, 2, 1], [0, 2, 9, 9]]
    mask = [[True, True, True, True], [True, True, False, False]]
    mmn = MooreMachine.from_rollouts(rollouts(states, states, states, mask=mask))
    assert not mmn.has_initial
    assert mmn.n_states == 3  # label 9 only appears in padding
    assert mmn.n_transitions == 4  # 0->1, 1->2, 2->1 in episode 0; 0->2 in episode 1
    assert [len(mmn.episode_states(e)) for e in range(2)] == [4, 2]
    assert [len(mmn.episode_observations(e)) for e in range(2)] == [3, 1]
    assert (mmn.state_action >= 0).all()


def test_flat_and_episode_major_layouts_match():
    synth = synthetic_machine_data(n_states=5, n_actions=3, n_symbols=3, n_episodes=4, n_steps=6,
                                   hidden_codes_per_state=4, observation_codes_per_symbol=4, seed=2)
    reference = MooreMachine.from_rollouts(synth.data)
    flat = synth.data.reshape(-1).clone()
    flat["episode"] = torch.arange(4).repeat_interleave(6)
    assert MooreMachine.from_rollouts(flat) == reference
    collector = synth.data.reshape(-1).clone()
    collector["collector", "traj_ids"] = torch.arange(4).repeat_interleave(6) + 10
    assert MooreMachine.from_rollouts(collector) == reference
    per_episode = TensorDict({k: synth.data[k] for k in ("hidden_code", "observation_code", "action_code", "action")},
                             batch_size=[4])
    per_episode["initial_hidden_code"] = synth.data["initial_hidden_code"][:, 0]
    assert MooreMachine.from_rollouts(per_episode) == reference


def test_conflicts_are_reported_not_overwritten():
    # State 1 emits action 1 twice and action 3 once; (1, o=2) goes to 2 twice and to 3 once.
    states = [[1, 2], [1, 2], [1, 3]]
    observations = [[0, 2], [0, 2], [0, 2]]
    actions = [[1, 2], [1, 2], [3, 3]]
    data = rollouts(states, observations, actions)
    from torchrl_a2.errors import A2Error, RecordedConflictError

    with pytest.raises(RecordedConflictError, match="contradicts itself in 2 place") as refused:
        MooreMachine.from_rollouts(data)
    # a package error (the fuzzed loaders may raise only those) and still a ValueError
    assert isinstance(refused.value, A2Error) and isinstance(refused.value, ValueError)
    mmn = MooreMachine.from_rollouts(data, on_conflict="majority")
    kinds = sorted(c.kind for c in mmn.conflicts)
    assert kinds == ["action", "transition"]
    action_conflict = next(c for c in mmn.conflicts if c.kind == "action")
    assert action_conflict.counts == (2, 1)
    s1 = mmn.episode_states(0)[0]
    assert mmn.action_codes[mmn.state_action[s1]].tolist() == onehot_codes(np.array([1]), 8).numpy()[0].tolist()
    assert "conflicts kept by majority" in mmn.summary()
    with pytest.raises(ValueError, match="on_conflict"):
        MooreMachine.from_rollouts(data, on_conflict="last")


def test_bad_inputs_are_refused_with_clear_messages():
    good = rollouts([[0, 1]], [[0, 1]], [[0, 1]])
    with pytest.raises(ValueError, match="empty data"):
        MooreMachine.from_rollouts(good[:0])
    with pytest.raises(ValueError, match="missing key.*hidden_code"):
        MooreMachine.from_rollouts(good.exclude("hidden_code"))
    bad_width = good.clone()
    bad_width["initial_hidden_code"] = torch.zeros(1, 2, 5)
    with pytest.raises(ValueError, match="inconsistent code widths"):
        MooreMachine.from_rollouts(bad_width)
    no_steps = rollouts([[0, 1], [1, 0]], [[0, 1], [1, 0]], [[0, 1], [1, 0]],
                        mask=[[True, True], [False, False]])
    with pytest.raises(ValueError, match=r"episode\(s\) \[1\] have no valid steps"):
        MooreMachine.from_rollouts(no_steps)
    gaps = rollouts([[0, 1, 0]], [[0, 1, 0]], [[0, 1, 0]], mask=[[True, False, True]])
    with pytest.raises(ValueError, match="prefix"):
        MooreMachine.from_rollouts(gaps)
    not_ternary = good.clone()
    not_ternary["action_code"] = not_ternary["action_code"] * 0.5
    with pytest.raises(ValueError, match="`action_code` must hold ternary codes"):
        MooreMachine.from_rollouts(not_ternary)
    with pytest.raises(ValueError, match="batch shape"):
        MooreMachine.from_rollouts(good.unsqueeze(0))
    with pytest.raises(ValueError, match="episode id key"):
        MooreMachine.from_rollouts(good.reshape(-1))
    with pytest.raises(TypeError, match="TensorDict"):
        MooreMachine.from_rollouts({"hidden_code": torch.zeros(1, 2, 3)})


def test_json_round_trip(tmp_path):
    synth = synthetic_machine_data(n_states=6, n_actions=4, n_symbols=3, n_episodes=5, n_steps=10, seed=0)
    mmn = MooreMachine.from_rollouts(synth.data)
    assert mmn.state_mean_action is not None
    again = MooreMachine.from_json(mmn.to_json())
    assert again == mmn
    path = tmp_path / "mmn.json"
    mmn.to_json(path)
    assert MooreMachine.from_json(path) == mmn
    with pytest.raises(ValueError, match="expected JSON of a MooreMachine"):
        MooreMachine.from_json('{"type": "KeyMooreMachine"}')


def test_initial_action_code_gives_the_initial_state_an_action():
    data = rollouts([[0, 1], [1, 0]], [[0, 1], [1, 0]], [[0, 1], [1, 0]], initial=[7, 7])
    data["initial_action_code"] = onehot_codes(np.array([3, 3]), 8)[:, None].expand(2, 2, 8)
    mmn = MooreMachine.from_rollouts(data)
    init = mmn.initial_states[0]
    assert mmn.state_action[init] >= 0 and mmn.n_actions == 3
    assert mmn.action_codes[mmn.state_action[init]].tolist() == onehot_codes(np.array([3]), 8).numpy()[0].tolist()


def test_docstring_examples_run():
    import doctest

    import importlib

    for name in ("_codes", "moore", "reduced", "minimize", "synthetic", "recording"):
        module = importlib.import_module(f"torchrl_a2.analysis.{name}")
        assert doctest.testmod(module).failed == 0, name


def test_every_machine_offers_the_same_read_only_interface():
    from torchrl_a2.analysis import KeyMooreMachine, MachineGraph, analyse_cycles, load_machine, minimize, save_machine
    from torchrl_a2.analysis import synthetic_machine_data
    from torchrl_a2.analysis.diagrams import to_networkx
    synth = synthetic_machine_data(n_states=6, n_actions=4, n_symbols=4, n_episodes=30, n_steps=30,
                                   hidden_codes_per_state=5, observation_codes_per_symbol=5, seed=0)
    raw = MooreMachine.from_rollouts(synth.data)
    reduced = minimize(raw)
    key = KeyMooreMachine.from_machine(reduced, threshold=0.85)
    for m in (raw, reduced, key):
        assert isinstance(m, MachineGraph)
        edges = m.edges()
        assert len(edges.source) == len(edges.target) == len(edges.count) > 0
        assert ((edges.source >= 0) & (edges.source < m.n_states) & (edges.target < m.n_states)).all()
        acts = m.state_actions
        assert len(acts) == m.n_states and acts.max() < len(m.action_codes)
        assert set(m.initial_states.tolist()) <= set(range(m.n_states)) and len(m.initial_states)
        paths = m.state_sequences()
        assert len(paths) == m.n_episodes and all(p[0] in m.initial_states for p in paths)
        graph = to_networkx(m)
        assert graph.number_of_nodes() == m.n_states
    # The key machine's paths are its key-state visits; cycles read them through the interface.
    assert [list(p) for p in key.state_sequences()] == key.key_sequences(collapse=False)
    assert analyse_cycles(key).n_episodes == key.n_episodes
    # One I/O module reads every machine file back as the machine it was.
    import tempfile
    for m in (raw, reduced, key):
        path = f"{tempfile.mkdtemp()}/m.json"
        save_machine(m, path)
        back = load_machine(path)
        assert type(back) is type(m) and back.to_dict() == m.to_dict()


@pytest.mark.slow  # 3-5 s: the quick subset stays near 90 s
def test_grouping_does_not_overflow_with_millions_of_states_and_observations():
    """(state, observation, successor) keys of 8M-row machines: their product overflows int64."""
    import numpy as np
    from torchrl_a2.analysis.moore import _group_conflicts
    from torchrl_a2.analysis.minimize.merging import closed_partition_is_valid
    n = 8_000_001
    src = np.array([n - 1, n - 1, 5, n - 2], dtype=np.int64)
    obs = np.array([n - 3, n - 3, 7, n - 3], dtype=np.int64)
    dst = np.array([n - 4, n - 5, n - 1, n - 4], dtype=np.int64)
    s, o, v, count, conflicts = _group_conflicts(src, obs, dst, n)
    got = sorted(zip(s.tolist(), o.tolist(), count.tolist()))
    assert got == [(5, 7, 1), (n - 2, n - 3, 1), (n - 1, n - 3, 2)]
    assert len(conflicts) == 1 and sorted(conflicts[0][1]) == [n - 5, n - 4]
    # A machine with millions of raw states: two transitions on one observation.
    t_src, t_obs, t_dst = np.array([5, n - 2]), np.array([n - 3, n - 3]), np.array([n - 1, n - 4])
    mmn = MooreMachine(hidden_codes=np.zeros((n, 1), np.int8), observation_codes=np.zeros((n, 1), np.int8),
                       action_codes=np.zeros((1, 1), np.int8), state_action=np.full(n, -1), state_count=np.ones(n),
                       transition_state=t_src, transition_observation=t_obs, transition_next=t_dst,
                       transition_count=np.ones(2), episode_state_index=np.zeros(0), episode_observation_index=np.zeros(0),
                       episode_offsets=np.zeros(1))
    assert closed_partition_is_valid(mmn, np.arange(n))
    merged = np.arange(n)
    merged[n - 2] = 5  # one block reads n-3 and goes to two blocks: not closed
    assert not closed_partition_is_valid(mmn, merged)
    merged[n - 4] = n - 1  # ... unless the two successors share a block too
    assert closed_partition_is_valid(mmn, merged)


@pytest.mark.parametrize("collide", [False, True])
def test_wide_codes_unique_and_lookup_through_hashes_stay_exact(monkeypatch, collide):
    """Wide codes are uniqued and looked up through a 64-bit hash a row; a hash collision (forced
    here) falls back to the full keys, with the same results."""
    import numpy as np
    import torchrl_a2.analysis._codes as codes
    rng = np.random.default_rng(0)
    a = rng.integers(-1, 2, size=(3000, 70)).astype(np.int8)
    a[1000:2000] = a[:1000]
    keys = codes.pack_codes(a)
    first, inverse = codes.unique_inverse(keys)  # the full-key path, as reference
    rank = np.empty(len(first), np.int64)
    by_first = np.argsort(first, kind="stable")
    rank[by_first] = np.arange(len(first))
    if collide:
        monkeypatch.setattr(codes, "hash_keys", lambda k: np.zeros(len(k), np.uint64) + (np.arange(len(k)) % 7).astype(np.uint64))
    uniq, inv = codes.unique_rows(a)
    assert np.array_equal(uniq, a[first[by_first]]) and np.array_equal(inv, rank[inverse])
    index = codes.CodeIndex(uniq)
    query = np.concatenate([a[:500], rng.integers(-1, 2, size=(300, 70)).astype(np.int8)])
    found = index.lookup(query)
    assert np.array_equal(uniq[found[:500]], a[:500]) and (found[500:] == -1).all()


def test_machines_are_built_from_their_tables_or_the_same_keywords():
    """Each machine's constructor takes its tables (a frozen dataclass) or their fields as keywords
    (issue 28): both build the same machine, and a wrong keyword names the machine's constructor."""
    from torchrl_a2.analysis import KeyMooreMachine, ReducedMooreMachine, minimize
    from torchrl_a2.analysis.keymachine import KeyTables
    from torchrl_a2.analysis.moore import MooreTables
    from torchrl_a2.analysis.reduced import ReducedTables

    data = synthetic_machine_data(n_states=6, n_actions=4, n_episodes=10, n_steps=20, seed=0).data
    mmn = MooreMachine.from_rollouts(data)
    reduced = minimize(mmn)
    kmmn = KeyMooreMachine.from_machine(reduced, threshold=0.5, structural=True)
    for machine, tables_type in ((mmn, MooreTables), (reduced, ReducedTables), (kmmn, KeyTables)):
        tables = machine.tables
        assert isinstance(tables, tables_type) and type(machine)(tables) == machine
        with pytest.raises(AttributeError):  # frozen
            tables.attention = None
    keywords = {f: getattr(mmn, f) for f in MooreMachine._ARRAYS}
    assert MooreMachine(**keywords, has_initial=True, state_mean_action=mmn.state_mean_action) == mmn
    assert MooreMachine(**keywords).state_action.dtype == np.int64
    with pytest.raises(TypeError, match=r"MooreMachine.__init__\(\) got an unexpected keyword argument 'hidden'"):
        MooreMachine(**keywords, hidden=1)
    with pytest.raises(TypeError, match=r"ReducedMooreMachine.__init__\(\) missing 1 required keyword-only "
                                        r"argument: 'has_initial'"):
        ReducedMooreMachine(**{f: getattr(reduced, f) for f in ReducedMooreMachine._ARRAYS}, lower_bound=1,
                            observation_lower_bound=1)
    with pytest.raises(TypeError, match="not both"):
        MooreMachine(mmn.tables, has_initial=False)
    with pytest.raises(ValueError, match=r"threshold must be in \(0, 1\]"):
        KeyMooreMachine([], attention=[1], initial_states=[0], episodes=[0], threshold=0, episode_key_visits=[[0]],
                        episode_key_steps=[[0]], observed_transitions=[])
