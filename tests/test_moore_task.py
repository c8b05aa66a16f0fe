"""MooreTaskEnv: the memory task of any Moore machine, with the count of its minimal machine and an oracle."""
import itertools

import numpy as np
import pytest
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.envs import InitTracker, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_a2.envs.memory import (ModularCountEnv, MooreTaskEnv, MooreTaskOracle, minimal_moore_states,
                                    minimal_task_states, random_moore_task)


def brute_force_states(t, out, initial, length=7) -> int:
    """States told apart by the answers after every sequence of up to ``length`` symbols, initial state
    merged where its moves agree with a reachable state's (the brute-force count of the minimal machine)."""
    t, out = np.asarray(t), np.asarray(out)
    n_symbols = t.shape[1]
    words = [w for k in range(length) for w in itertools.product(range(n_symbols), repeat=k)]

    def answers(q):
        row = []
        for w in words:
            s = q
            for o in w:
                s = t[s, o]
            row.append(out[s])
        return tuple(row)

    reach, frontier = set(), set(t[initial].tolist())
    while frontier:
        reach |= frontier
        frontier = {int(t[q, o]) for q in frontier for o in range(n_symbols)} - reach
    behaviour = {q: answers(q) for q in reach}
    classes = set(behaviour.values())
    moves = lambda q: tuple(behaviour[int(t[q, o])] for o in range(n_symbols))  # noqa: E731
    return len(classes) + (moves(initial) not in {moves(q) for q in reach})


@pytest.mark.parametrize("seed", range(40))
def test_minimal_task_states_is_the_brute_force_count(seed):
    rng = np.random.default_rng(seed)
    n, n_symbols = int(rng.integers(1, 7)), int(rng.integers(1, 4))
    t, out = rng.integers(n, size=(n, n_symbols)), rng.integers(int(rng.integers(1, 4)), size=n)
    initial = int(rng.integers(n))
    assert minimal_task_states(t, out, initial) == brute_force_states(t, out, initial)


def test_the_count_task_is_a_moore_task_with_its_known_count():
    for n_symbols, modulus in [(2, 2), (3, 4), (1, 5), (5, 3), (4, 6)]:
        env = ModularCountEnv(1, n_symbols=n_symbols, modulus=modulus)
        assert minimal_task_states(env.transitions.numpy(), env.outputs.numpy()) == \
            minimal_moore_states(n_symbols, modulus)


@pytest.mark.parametrize("n_states,n_symbols,n_outputs", [(1, 2, 1), (3, 2, 2), (5, 3, 2), (6, 2, 3)])
def test_random_tasks_are_minimal_and_seeded(n_states, n_symbols, n_outputs):
    t, out = random_moore_task(n_states, n_symbols, n_outputs, seed=4)
    assert t.shape == (n_states, n_symbols) and out.shape == (n_states,)
    assert minimal_task_states(t, out) == brute_force_states(t, out, 0) == n_states
    again = random_moore_task(n_states, n_symbols, n_outputs, seed=4)
    assert np.array_equal(t, again[0]) and np.array_equal(out, again[1])


def test_the_oracle_is_right_on_every_step_and_the_env_is_a_torchrl_env():
    t, out = random_moore_task(5, 3, 2, seed=0)
    env = MooreTaskEnv(t, out, batch_size=8, steps=12, seed=3)
    check_env_specs(env)
    oracle = MooreTaskOracle(t, out)
    env = TransformedEnv(env, InitTracker())
    env.append_transform(oracle.make_tensordict_primer())
    td = env.rollout(40, oracle, break_when_any_done=False)  # three episodes a row, reset as they end
    assert bool((td["next", "reward"] == 1).all())
    # the answers are the machine's outputs along the symbols of each episode
    symbols = td["observation"].argmax(-1)[0, :12].tolist()
    q, expect = 0, []
    for o in symbols:
        q = t[q, o]
        expect.append(out[q])
    assert td["action"].argmax(-1)[0, :12].tolist() == expect
    flipped = TensorDictSequential(oracle, TensorDictModule(lambda a: 1 - a, ["action"], ["action"]))  # 2 outputs
    wrong = env.rollout(12, flipped, break_when_any_done=False)
    assert bool((wrong["next", "reward"] == 0).all())


def test_bad_tables_are_refused_by_name():
    with pytest.raises(ValueError, match="transitions must be an integer"):
        MooreTaskEnv([[0.5, 1]], [0])
    with pytest.raises(ValueError, match=r"outputs must be an integer \[states\] = \[2\]"):
        MooreTaskEnv([[0, 1], [1, 0]], [0])
    with pytest.raises(ValueError, match=r"transitions must name states in \[0, 2\)"):
        minimal_task_states([[0, 2], [1, 0]], [0, 1])
    with pytest.raises(ValueError, match="initial must be an int state"):
        MooreTaskOracle([[0, 1], [1, 0]], [0, 1], initial=2)
    with pytest.raises(ValueError, match="n_outputs must be >= 2"):
        random_moore_task(3, 2, 1, seed=0)
    with pytest.raises(ValueError, match=r"n_actions must be an int > max\(outputs\) = 1, got 1"):
        MooreTaskEnv([[0, 1], [1, 0]], [0, 1], n_actions=1)
    with pytest.raises(ValueError, match="n_actions must be an int"):
        MooreTaskOracle([[0, 1], [1, 0]], [0, 1], n_actions=1)
    with pytest.raises(ValueError, match="steps must be >= 1, got 0"):
        MooreTaskEnv([[0, 1], [1, 0]], [0, 1], steps=0)
    with pytest.raises(ValueError, match=r"initial must be an int state in \[0, 2\), got 1.5"):
        minimal_task_states([[0, 1], [1, 0]], [0, 1], initial=1.5)
