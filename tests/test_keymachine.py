"""Key Moore machine: attention, key states, observed and structural transitions, JSON."""
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_a2.analysis._codes import CodeIndex
from torchrl_a2.analysis.keymachine import KeyMooreMachine, KeyState
from torchrl_a2.analysis.minimize import minimize
from torchrl_a2.analysis.moore import MooreMachine
from torchrl_a2.analysis.synthetic import synthetic_machine_data

torch.set_num_threads(1)

WIDTH = 3


def label_code(label: int) -> np.ndarray:
    """Ternary digits of ``label + 1``: a distinct, nonzero code per label."""
    v = label + 1
    return np.array([(v // 3 ** k) % 3 - 1 for k in range(WIDTH)], dtype=np.int8)


def machine_from_labels(episodes, initial=True):
    """A MooreMachine whose state sequences are the given label sequences.

    With ``initial`` the first label of each episode is the initial hidden state. The
    observation read on a transition is the successor's code, so the data is deterministic;
    each state emits its own code as action code, decoded as 2 * code.
    """
    steps = [e[1:] if initial else e for e in episodes]
    n_ep, n_t = len(episodes), max(len(s) for s in steps)
    hidden = np.zeros((n_ep, n_t, WIDTH), np.int8)
    mask = np.zeros((n_ep, n_t), bool)
    for i, s in enumerate(steps):
        hidden[i, :len(s)] = np.stack([label_code(v) for v in s])
        mask[i, :len(s)] = True
    fields = {"hidden_code": torch.from_numpy(hidden), "observation_code": torch.from_numpy(hidden.copy()),
              "action_code": torch.from_numpy(hidden.copy()), "action": 2.0 * torch.from_numpy(hidden).float(),
              "mask": torch.from_numpy(mask)}
    if initial:
        init = np.stack([label_code(e[0]) for e in episodes])
        fields["initial_hidden_code"] = torch.from_numpy(init)[:, None].expand(n_ep, n_t, WIDTH)
    machine = MooreMachine.from_rollouts(TensorDict(fields, batch_size=[n_ep, n_t]))
    index = CodeIndex(machine.hidden_codes)
    labels = sorted({v for e in episodes for v in e})
    state_of = {v: int(index.lookup(label_code(v)[None])[0]) for v in labels}
    return machine, state_of


# Labels: 0 initial, 1 A, 2 B, 3 C (attention 3 of 4), 4-7 relays. Episode 4 is not studied:
# it adds the chain 2 -> 6 -> 7 -> 0 to the machine's transition graph only.
EPISODES = [
    [0, 1, 4, 2, 1, 4, 2, 3],
    [0, 1, 5, 2, 1, 3],
    [0, 1, 2, 4, 1, 4, 1, 3],
    [0, 2, 1, 1, 2],
    [0, 2, 6, 7, 0],
]
STUDIED = [0, 1, 2, 3]


@pytest.fixture(scope="module")
def hand_built():
    return machine_from_labels(EPISODES)


def test_attention_and_key_states(hand_built):
    machine, state_of = hand_built
    kmmn = KeyMooreMachine.from_machine(machine, STUDIED, threshold=0.75)
    expected_attention = {0: 4, 1: 4, 2: 4, 3: 3, 4: 2, 5: 1, 6: 0, 7: 0}
    for label, att in expected_attention.items():
        assert kmmn.attention[state_of[label]] == att
    assert [k.state for k in kmmn.key_states] == [state_of[v] for v in (0, 1, 2, 3)]
    assert [k.index for k in kmmn.key_states] == [0, 1, 2, 3]
    assert [k.initial for k in kmmn.key_states] == [True, False, False, False]
    key_a = kmmn.key_states[1]
    assert key_a.attention == 4
    assert key_a.action_code == tuple(label_code(1).tolist())
    assert key_a.action == pytest.approx(tuple(2.0 * label_code(1)))
    assert sorted(kmmn.relay_states.tolist()) == sorted(state_of[v] for v in (4, 5))
    # At the paper's 85%, C (3 of 4 episodes) is a relay state.
    strict = KeyMooreMachine.from_machine(machine, STUDIED)
    assert [k.state for k in strict.key_states] == [state_of[v] for v in (0, 1, 2)]
    assert strict.threshold == 0.85


def test_threshold_sweep_is_monotone(hand_built):
    machine, _ = hand_built
    kmmn = KeyMooreMachine.from_machine(machine, STUDIED)
    sweep = kmmn.threshold_sweep([0.25, 0.5, 0.75, 0.85, 1.0])
    assert sweep == {0.25: 6, 0.5: 5, 0.75: 4, 0.85: 3, 1.0: 3}
    values = list(sweep.values())
    assert all(a >= b for a, b in zip(values, values[1:]))
    for t, n in sweep.items():
        assert KeyMooreMachine.from_machine(machine, STUDIED, threshold=t).n_key_states == n
    grid = kmmn.threshold_sweep(np.linspace(0.05, 1.0, 20))
    assert all(a >= b for a, b in zip(list(grid.values()), list(grid.values())[1:]))


def test_paper_threshold_counts_17_of_20():
    # 20 episodes; state 1 seen in 17 of them: key at the paper's 85%, not at 90%.
    episodes = [[0, 1, 2] if i < 17 else [0, 2, 2] for i in range(20)]
    machine, state_of = machine_from_labels(episodes)
    kmmn = KeyMooreMachine.from_machine(machine)
    assert kmmn.n_episodes == 20
    assert state_of[1] in kmmn.key_of_state
    assert state_of[1] not in KeyMooreMachine.from_machine(machine, threshold=0.9).key_of_state


def test_threshold_tolerates_rounding():
    # 0.56 * 100 is 56.00000000000001 in floating point: 56 of 100 episodes must still reach 56%.
    episodes = [[0, 1, 2] if i < 56 else [0, 2, 2] for i in range(100)]
    machine, state_of = machine_from_labels(episodes)
    kmmn = KeyMooreMachine.from_machine(machine, 100, threshold=0.56)
    assert state_of[1] in kmmn.key_of_state
    assert kmmn.threshold_sweep([0.56, 0.57]) == {0.56: 3, 0.57: 2}


def test_initial_states_are_always_key():
    # No recorded initial state: episodes start in their h_0, and one starts in a rare state 5.
    episodes = [[5, 1, 2, 1, 2], [1, 2, 1, 2], [1, 2, 1, 2], [1, 2, 1, 2]]
    machine, state_of = machine_from_labels(episodes, initial=False)
    kmmn = KeyMooreMachine.from_machine(machine, threshold=1.0)
    rare = kmmn.key_states[kmmn.key_of_state[state_of[5]]]
    assert rare.initial and rare.attention == 1
    assert {k.state for k in kmmn.key_states if k.initial} == {state_of[5], state_of[1]}
    assert all(k.initial for k in kmmn.key_states[:2])  # initial key states come first
    assert kmmn.threshold_sweep([1.0]) == {1.0: 3}


def test_observed_transitions_skip_relays(hand_built):
    machine, _ = hand_built
    kmmn = KeyMooreMachine.from_machine(machine, STUDIED, threshold=0.75)
    got = {(t.source, t.target): (t.count, t.n_episodes, t.min_relays) for t in kmmn.observed_transitions}
    assert got == {
        (0, 1): (3, 3, 0), (0, 2): (1, 1, 0), (1, 2): (5, 4, 0), (2, 1): (4, 4, 0),
        (1, 1): (2, 2, 0),  # a direct self-transition (episode 3) and 1 -> relay -> 1 (episode 2)
        (1, 3): (2, 2, 0), (2, 3): (1, 1, 0),
    }
    assert not kmmn.structural and kmmn.transitions == kmmn.observed_transitions
    # Relay-only passages: 1 -> r -> 2 in episode 0 twice and episode 1 once.
    only_relayed = KeyMooreMachine.from_machine(machine, [0, 1], threshold=0.75)
    t12 = [t for t in only_relayed.observed_transitions if (t.source, t.target) == (1, 2)][0]
    assert (t12.count, t12.min_relays) == (3, 1)


def test_structural_transitions_follow_relay_chains(hand_built):
    machine, _ = hand_built
    kmmn = KeyMooreMachine.from_machine(machine, STUDIED, threshold=0.75, structural=True)
    got = {(t.source, t.target): t for t in kmmn.structural_transitions}
    assert set(got) == {(0, 1), (0, 2), (1, 1), (1, 2), (1, 3), (2, 0), (2, 1), (2, 2), (2, 3)}
    # 2 -> 6 -> 7 -> 0 exists only in the unstudied episode 4: two relays, never observed.
    assert (got[(2, 0)].min_relays, got[(2, 0)].count) == (2, 0)
    # 2 -> 4 -> 2 (4 -> 2 recorded in episode 0), never observed between key visits.
    assert (got[(2, 2)].min_relays, got[(2, 2)].count) == (1, 0)
    observed = {(t.source, t.target): t.count for t in kmmn.observed_transitions}
    assert set(observed) <= set(got)
    assert all(got[p].count == c for p, c in observed.items())
    assert kmmn.transitions == kmmn.structural_transitions


def test_key_sequences_collapse_duplicates(hand_built):
    machine, _ = hand_built
    kmmn = KeyMooreMachine.from_machine(machine, STUDIED, threshold=0.75)
    assert kmmn.key_sequences() == [[0, 1, 2, 1, 2, 3], [0, 1, 2, 1, 3], [0, 1, 2, 1, 3], [0, 2, 1, 2]]
    assert kmmn.key_sequence(2, collapse=False) == [0, 1, 2, 1, 1, 3]
    assert kmmn.key_sequence(3, collapse=False) == [0, 2, 1, 1, 2]
    assert kmmn.key_steps(2).tolist() == [0, 1, 2, 4, 6, 7]
    with pytest.raises(ValueError, match="episode 4 is not among the studied"):
        kmmn.key_sequence(4)


def test_reduced_machine_uses_groups():
    synth = synthetic_machine_data(n_states=6, n_actions=4, n_symbols=4, n_episodes=30, n_steps=30,
                                   hidden_codes_per_state=5, observation_codes_per_symbol=5, seed=0)
    machine = MooreMachine.from_rollouts(synth.data)
    reduced = minimize(machine)
    kmmn = KeyMooreMachine.from_machine(reduced, structural=True)
    assert kmmn.n_episodes == 20 and kmmn.n_machine_states == reduced.n_states
    groups = [set(machine.episode_states(e).tolist()) for e in range(20)]
    groups = [{int(reduced.state_group[s]) for s in g} for g in groups]
    for group in range(reduced.n_states):
        assert kmmn.attention[group] == sum(group in g for g in groups)
    for k in kmmn.key_states:
        assert k.attention >= 17 or k.initial
        assert k.action_code == tuple(reduced.action_codes[reduced.group_action[k.state]].tolist())
        assert k.action == pytest.approx(tuple(reduced.group_mean_action[k.state]))
    assert kmmn.key_states[0].state == int(reduced.episode_states(0)[0]) and kmmn.key_states[0].initial
    raw = KeyMooreMachine.from_machine(machine, [3, 5, 7])
    assert raw.episodes == [3, 5, 7] and raw.machine_type == "MooreMachine"


def test_json_round_trip(hand_built, tmp_path):
    machine, _ = hand_built
    kmmn = KeyMooreMachine.from_machine(machine, STUDIED, threshold=0.75, structural=True)
    again = KeyMooreMachine.from_json(kmmn.to_json())
    assert again == kmmn
    assert again.key_states == kmmn.key_states and again.structural_transitions == kmmn.structural_transitions
    path = tmp_path / "kmmn.json"
    kmmn.to_json(path)
    assert KeyMooreMachine.from_json(path) == kmmn
    assert KeyMooreMachine.from_json(str(path)) == kmmn
    observed_only = KeyMooreMachine.from_machine(machine, STUDIED)
    assert observed_only != kmmn
    assert KeyMooreMachine.from_dict(observed_only.to_dict()) == observed_only
    with pytest.raises(ValueError, match="expected JSON of a KeyMooreMachine"):
        KeyMooreMachine.from_dict({"type": "MooreMachine"})


def test_key_state_table(hand_built):
    machine, _ = hand_built
    kmmn = KeyMooreMachine.from_machine(machine, STUDIED)
    table = kmmn.key_state_table()
    lines = table.splitlines()
    assert lines[0] == "| key | initial | attention | action code | action |"
    assert len(lines) == 2 + kmmn.n_key_states
    assert lines[3] == "| 1 | no | 4/4 | [1, -1, -1] | [2.00, -2.00, -2.00] |"
    assert "| 0 | yes | 4/4 |" in lines[2]
    plain = kmmn.key_state_table(markdown=False)
    assert "|" not in plain and plain.splitlines()[0].split() == ["key", "initial", "attention", "action", "code",
                                                                  "action"]
    manual = KeyMooreMachine([KeyState(0, 0, 1, True, None, None)], attention=[1], initial_states=[0], episodes=[0],
                             threshold=1.0, episode_key_visits=[[0]], episode_key_steps=[[0]], observed_transitions=[])
    assert manual.key_state_table().splitlines()[2] == "| 0 | yes | 1/1 | - | - |"


@pytest.mark.parametrize("threshold", [0, 0.0, 1.5, -0.2])
def test_bad_threshold(hand_built, threshold):
    machine, _ = hand_built
    with pytest.raises(ValueError, match=rf"threshold must be in \(0, 1\].*got {threshold}"):
        KeyMooreMachine.from_machine(machine, threshold=threshold)
    kmmn = KeyMooreMachine.from_machine(machine)
    with pytest.raises(ValueError, match="threshold must be in"):
        kmmn.threshold_sweep([0.5, threshold])


def test_bad_episodes(hand_built):
    machine, _ = hand_built
    with pytest.raises(ValueError, match="episode list is empty"):
        KeyMooreMachine.from_machine(machine, [])
    with pytest.raises(ValueError, match=r"episode index 9 is out of range: the machine has 5 episodes \(0..4\)"):
        KeyMooreMachine.from_machine(machine, [0, 9])
    with pytest.raises(ValueError, match="episode index -1 is out of range"):
        KeyMooreMachine.from_machine(machine, [-1])
    with pytest.raises(ValueError, match="episode 1 is listed twice"):
        KeyMooreMachine.from_machine(machine, [1, 1])
    with pytest.raises(ValueError, match="cannot study the first 6 episodes: the machine has 5"):
        KeyMooreMachine.from_machine(machine, 6)
    with pytest.raises(TypeError, match="MooreMachine or a ReducedMooreMachine"):
        KeyMooreMachine.from_machine({"not": "a machine"})
    assert KeyMooreMachine.from_machine(machine).n_episodes == 5  # default: first 20, or all when fewer
