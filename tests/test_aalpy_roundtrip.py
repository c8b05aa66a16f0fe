"""Every machine class to AALpy's MooreMachine and back: the same outputs on the recorded sequences,
the same transition table."""
import numpy as np
import pytest

pytest.importorskip("aalpy")
from aalpy.automata import MooreMachine as AalpyMooreMachine  # noqa: E402

from torchrl_a2.analysis import (KeyMooreMachine, MooreMachine, ReducedMooreMachine, minimize,  # noqa: E402
                                 synthetic_machine_data)
from torchrl_a2.analysis._codes import codes_to_strs  # noqa: E402


@pytest.fixture(scope="module")
def machines():
    synth = synthetic_machine_data(n_states=5, n_actions=3, n_symbols=12, n_episodes=24, n_steps=25,
                                   hidden_codes_per_state=3, observation_codes_per_symbol=2, seed=1)
    raw = MooreMachine.from_rollouts(synth.data)
    reduced = minimize(raw)
    return raw, reduced, KeyMooreMachine.from_machine(reduced, threshold=0.5, structural=True)


def _outputs(automaton, symbols):
    """AALpy's own run of ``symbols`` from its initial state: the output after each."""
    automaton.reset_to_initial()
    return [automaton.step(x) for x in symbols]


def test_moore_machine_round_trip(machines):
    raw = machines[0]
    automaton = raw.to_aalpy()
    assert isinstance(automaton, AalpyMooreMachine) and automaton.size == raw.n_states
    back = MooreMachine.from_aalpy(automaton)
    obs_names, actions = codes_to_strs(raw.observation_codes), codes_to_strs(raw.action_codes)
    back_obs = {tuple(c): j for j, c in enumerate(back.observation_codes)}
    for e in range(raw.n_episodes):
        states, observations = raw.episode_states(e), raw.episode_observations(e)
        expected = [actions[raw.state_actions[s]] for s in states[1:]]
        assert _outputs(automaton, [obs_names[o] for o in observations]) == expected
        state = int(back.initial_states[0])  # the machine from AALpy, run on the same recorded codes
        for o, want in zip(observations, expected):
            state = back.successor(state, back_obs[tuple(raw.observation_codes[o])])
            assert codes_to_strs(back.state_action_code(state)[None])[0] == want
    assert back.n_transitions == raw.n_transitions


def _group_run(machine, groups):
    state, out = 0, []
    for x in groups:
        state = int(machine.transition[state, x])
        out.append(tuple(machine.action_codes[machine.group_action[state]]))
    return out


def test_reduced_machine_round_trip(machines):
    raw, reduced, _ = machines
    automaton = reduced.to_aalpy()
    back = ReducedMooreMachine.from_aalpy(automaton)
    assert isinstance(back, ReducedMooreMachine) and back.n_states == reduced.n_states
    np.testing.assert_array_equal(back.transition, reduced.transition)  # the same table, the same numbers
    for g in range(reduced.n_states):
        a, b = int(reduced.group_action[g]), int(back.group_action[g])  # -1: the group never acted
        assert (a < 0) == (b < 0) and (a < 0 or np.array_equal(reduced.action_codes[a], back.action_codes[b]))
    actions = codes_to_strs(reduced.action_codes)
    for e in range(raw.n_episodes):
        groups = reduced.observation_group[raw.episode_observations(e)]
        expected = _group_run(reduced, groups)
        assert _group_run(back, groups) == expected
        assert _outputs(automaton, [f"o{x}" for x in groups]) == [
            actions[reduced.action_index.lookup(np.asarray([c], np.int8))[0]] for c in expected]


def test_key_machine_round_trip(machines):
    kmmn = machines[2]
    automaton = kmmn.to_aalpy()  # raised a TypeError before
    assert isinstance(automaton, AalpyMooreMachine) and automaton.size == kmmn.n_key_states
    back = KeyMooreMachine.from_aalpy(automaton)
    assert isinstance(back, KeyMooreMachine) and back.n_key_states == kmmn.n_key_states
    assert {(t.source, t.target) for t in back.transitions} == {(t.source, t.target) for t in kmmn.transitions}
    assert [k.action_code for k in back.key_states] == [k.action_code for k in kmmn.key_states]
    # AALpy runs the recorded key sequences: each key transition's symbol names its target.
    actions = {k.index: k.action_code for k in kmmn.key_states}
    for seq in kmmn.key_sequences(collapse=False):
        outs = _outputs(automaton, [f"k{k}" for k in seq[1:]])
        assert [None if o is None else tuple("-0+".index(c) - 1 for c in o) for o in outs] == \
               [actions[k] for k in seq[1:]]
    assert back.to_aalpy().to_state_setup() == automaton.to_state_setup()


def test_to_aalpy_refuses_other_objects():
    from torchrl_a2.analysis import to_aalpy
    with pytest.raises(TypeError, match="MooreMachine, ReducedMooreMachine or KeyMooreMachine"):
        to_aalpy({"states": 1})
    with pytest.raises(TypeError, match="aalpy MooreMachine"):
        KeyMooreMachine.from_aalpy("not a machine")
