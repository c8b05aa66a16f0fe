"""Minimization: soundness (closed cover, verify), proven bounds, planted recovery, exactness."""
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_a2.analysis import (
    MooreMachine,
    ReducedMooreMachine,
    closed_partition_is_valid,
    incompatible_pairs,
    minimize,
    state_lower_bound,
    synthetic_machine_data,
)
from torchrl_a2.analysis._codes import CodeIndex


def label_codes(labels, width=6):
    """A distinct ternary code per non-negative label (its base-3 digits, shifted)."""
    labels = np.asarray(labels) + 1
    digits = np.stack([(labels // 3 ** k) % 3 for k in range(width)], -1) - 1
    return torch.from_numpy(digits.astype(np.float32))


def rollouts(episodes, actions):
    """TensorDict from episodes given as [(state, observation read to enter it), ...].

    ``actions[state]`` is the action label of each state. No initial state: the first
    observation of an episode is not a transition.
    """
    n_t = max(len(e) for e in episodes)
    states = np.zeros((len(episodes), n_t), dtype=np.int64)
    obs = np.zeros_like(states)
    mask = np.zeros(states.shape, dtype=bool)
    for i, e in enumerate(episodes):
        for t, (s, o) in enumerate(e):
            states[i, t], obs[i, t], mask[i, t] = s, o, True
    act = np.asarray([actions[s] for s in states.reshape(-1)]).reshape(states.shape)
    return TensorDict({"hidden_code": label_codes(states), "observation_code": label_codes(obs),
                       "action_code": label_codes(act), "mask": torch.from_numpy(mask)},
                      batch_size=list(states.shape))


def naive_pairwise_merge(machine: MooreMachine) -> np.ndarray:
    """The rejected heuristic: first-fit merging of same-action states that agree one step
    ahead (their successors on a shared observation have the same action), no closure."""
    act, n = machine.state_action, machine.n_states
    succ = {}
    for s, o, d in zip(machine.transition_state, machine.transition_observation, machine.transition_next):
        succ[(int(s), int(o))] = int(d)

    def looks_compatible(p, q):
        if act[p] != act[q]:
            return False
        for (s, o), d in succ.items():
            if s == p and (q, o) in succ and act[d] != act[succ[(q, o)]]:
                return False
        return True

    groups: list[list[int]] = []
    for s in range(n):
        for g in groups:
            if all(looks_compatible(s, t) for t in g):
                g.append(s)
                break
        else:
            groups.append([s])
    labels = np.zeros(n, dtype=np.int64)
    for k, g in enumerate(groups):
        labels[g] = k
    return labels


@pytest.fixture(scope="module")
def trap():
    """A, B, C, D emit action 0, E action 1, F action 2. A -x-> C, B -x-> D, C -y-> E, D -y-> F.

    A and B look alike one step ahead (C and D share an action) but C and D differ on y, so
    A and B must stay apart; A may join C and B may join D. Minimum: 4 states.
    """
    A, B, C, D, E, F = range(6)
    x, y = 0, 1
    actions = {A: 0, B: 0, C: 0, D: 0, E: 1, F: 2}
    data = rollouts([[(A, x), (C, x), (E, y)], [(B, x), (D, x), (F, y)]], actions)
    return data, MooreMachine.from_rollouts(data)


def test_naive_merging_is_inconsistent_where_closure_is_not(trap):
    data, mmn = trap
    naive = naive_pairwise_merge(mmn)
    assert not closed_partition_is_valid(mmn, naive)  # {A, B, C} on x goes to C and to D
    reduced = minimize(mmn)
    assert reduced.n_states == 4 and reduced.lower_bound == 4 and reduced.proven_minimal
    assert reduced.verify(data).ok and reduced.verify().ok
    groups = reduced.state_group_of(label_codes(np.arange(6)))
    assert groups[0] != groups[1] and groups[2] != groups[3]  # A|B apart, C|D apart
    ip, iq = incompatible_pairs(mmn)
    rows = CodeIndex(mmn.hidden_codes).lookup(label_codes(np.arange(6)).numpy().astype(np.int8))
    found = {(int(p), int(q)) for p, q in zip(ip, iq)}
    a, b, c, d = rows[:4]
    assert (min(a, b), max(a, b)) in found and (min(c, d), max(c, d)) in found


def test_group_maps_cover_every_recorded_code(trap):
    data, mmn = trap
    reduced = minimize(mmn)
    as_tensor = reduced.state_group_of(data["hidden_code"])
    assert isinstance(as_tensor, torch.Tensor) and as_tensor.shape == data.batch_size
    assert (as_tensor[data["mask"]] >= 0).all()
    assert (reduced.observation_group_of(data["observation_code"])[data["mask"]] >= 0).all()
    assert set(reduced.state_groups().values()) == set(range(reduced.n_states))
    assert len(reduced.observation_groups()) == mmn.n_observations
    assert reduced.state_group_of(np.ones((2, 6))).tolist() == [-1, -1]  # never recorded
    with pytest.raises(ValueError, match="width 6"):
        reduced.state_group_of(np.ones((2, 5)))


def test_verify_detects_a_wrong_machine(trap):
    data, mmn = trap
    reduced = minimize(mmn)
    broken = ReducedMooreMachine.from_json(reduced.to_json())
    g, x = np.argwhere(broken.transition >= 0)[0]
    broken.transition[g, x] = (broken.transition[g, x] + 1) % broken.n_states
    report = broken.verify(data)
    assert not report.ok and report.transition_mismatches >= 1 and "NOT verified" in str(report)
    broken = ReducedMooreMachine.from_json(reduced.to_json())
    broken.group_action[0] = (broken.group_action[0] + 1) % broken.n_actions
    assert broken.verify(data).action_mismatches >= 1
    with pytest.raises(ValueError, match="needs data"):
        broken.verify()
    other = rollouts([[(9, 9), (10, 9)]], {9: 0, 10: 0})
    assert broken.verify(other).unknown_codes > 0


def _partitions(items):
    if not items:
        yield []
        return
    head, rest = items[0], items[1:]
    for p in _partitions(rest):
        for i in range(len(p)):
            yield p[:i] + [[head] + p[i]] + p[i + 1:]
        yield [[head]] + p


def _brute_force_minimum(mmn: MooreMachine) -> int:
    best = mmn.n_states
    for p in _partitions(list(range(mmn.n_states))):
        if len(p) < best:
            labels = np.zeros(mmn.n_states, dtype=np.int64)
            for k, block in enumerate(p):
                labels[block] = k
            if closed_partition_is_valid(mmn, labels):
                best = len(p)
    return best


def _random_machine(rng, n_states, n_obs, n_actions, n_transitions, dont_care):
    act = rng.integers(0, n_actions, n_states)
    if dont_care:
        act[0] = -1
    pairs = rng.permutation(n_states * n_obs)[: min(n_transitions, n_states * n_obs)]
    src, obs = pairs // n_obs, pairs % n_obs
    dst = rng.integers(0, n_states, len(src))
    eye = lambda k: np.eye(k, dtype=np.int8)  # noqa: E731
    return MooreMachine(hidden_codes=eye(n_states), observation_codes=eye(n_obs), action_codes=eye(n_actions),
                        state_action=act, state_count=np.ones(n_states), transition_state=src,
                        transition_observation=obs, transition_next=dst, transition_count=np.ones(len(src)),
                        episode_state_index=np.arange(n_states), episode_observation_index=np.zeros(n_states - 1),
                        episode_offsets=[0, n_states])


def test_exact_on_small_random_machines():
    """On machines small enough to enumerate every partition, the result is the minimum."""
    rng = np.random.default_rng(0)
    for _ in range(40):
        n = int(rng.integers(4, 8))
        mmn = _random_machine(rng, n, int(rng.integers(2, 4)), int(rng.integers(1, 3)),
                              int(rng.integers(n, 2 * n)), bool(rng.integers(2)))
        reduced = minimize(mmn)
        best = _brute_force_minimum(mmn)
        assert reduced.n_states == best
        assert reduced.lower_bound <= best and reduced.verify().ok
        assert state_lower_bound(mmn) <= best


def test_planted_machine_is_recovered_and_proven():
    synth = synthetic_machine_data(n_states=12, n_actions=8, n_symbols=4, n_episodes=60, n_steps=50,
                                   hidden_codes_per_state=40, observation_codes_per_symbol=60, seed=0)
    mmn = MooreMachine.from_rollouts(synth.data)
    assert mmn.n_states > 200  # many raw codes per logical state
    reduced = minimize(mmn)
    assert reduced.n_states == 12 and reduced.lower_bound == 12 and reduced.proven_minimal
    assert reduced.verify(synth.data).ok
    # Groups are the planted states: visits of each group come from one logical state.
    logical = synth.hidden_pool_state[CodeIndex(synth.hidden_pool).lookup(mmn.hidden_codes)]
    counts = np.zeros((reduced.n_states, synth.n_states))
    known = logical >= 0
    np.add.at(counts, (reduced.state_group[known], logical[known]), mmn.state_count[known])
    assert counts.max(1).sum() / counts.sum() > 0.99
    # Observation groups are sound and at least the proven bound.
    assert reduced.n_observations >= reduced.observation_lower_bound >= 1
    assert reduced.initial_groups.tolist() == [0]


def test_exact_stage_closes_the_greedy_gap():
    synth = synthetic_machine_data(n_states=30, n_actions=20, n_symbols=6, n_episodes=40, n_steps=60,
                                   hidden_codes_per_state=80, observation_codes_per_symbol=200, seed=7)
    mmn = MooreMachine.from_rollouts(synth.data)
    greedy = minimize(mmn, exact=False)
    assert greedy.verify().ok and greedy.n_states > greedy.lower_bound
    reduced = minimize(mmn)
    assert reduced.stats["greedy_states"] == greedy.n_states and reduced.stats["sat"][0]["status"] == "sat"
    assert reduced.n_states == reduced.lower_bound < greedy.n_states
    assert reduced.proven_minimal and reduced.verify(synth.data).ok


def test_an_encoding_over_its_clause_budget_is_skipped_and_the_greedy_cover_stands():
    synth = synthetic_machine_data(n_states=30, n_actions=20, n_symbols=6, n_episodes=40, n_steps=60,
                                   hidden_codes_per_state=80, observation_codes_per_symbol=200, seed=7)
    mmn = MooreMachine.from_rollouts(synth.data)
    reduced = minimize(mmn, max_clauses=1000)  # the full model needs far more
    assert [e["status"] for e in reduced.stats["sat"]] == ["skipped (encoding too large)"]
    assert reduced.stats["sat"][0]["clauses_estimate"] > 1000 == reduced.stats["sat"][0]["clause_limit"]
    assert reduced.n_states == reduced.stats["greedy_states"] > reduced.lower_bound
    assert not reduced.proven_minimal and reduced.verify(synth.data).ok


def test_the_clause_estimate_tracks_the_model_it_guards(monkeypatch):
    """The budget is checked before any clause is built, so the estimate has to be near the count."""
    from torchrl_a2.analysis.minimize import exact

    seen = []
    build = exact._CoverModel.__init__

    def recorded(self, machine, ip, iq, cliques, gap, deadline, max_clauses):
        build(self, machine, ip, iq, cliques, gap, deadline, max_clauses)
        seen.append((self._clause_estimate(machine, ip, iq), len(self.clauses)))

    monkeypatch.setattr(exact._CoverModel, "__init__", recorded)
    synth = synthetic_machine_data(n_states=30, n_actions=20, n_symbols=6, n_episodes=40, n_steps=60,
                                   hidden_codes_per_state=80, observation_codes_per_symbol=200, seed=7)
    minimize(MooreMachine.from_rollouts(synth.data))
    assert seen
    for estimate, built in seen:
        assert 0.5 * built <= estimate <= 2 * built, (estimate, built)


def test_reduced_json_round_trip_and_summary(tmp_path):
    synth = synthetic_machine_data(n_states=6, n_actions=4, n_symbols=3, n_episodes=20, n_steps=20, seed=1)
    reduced = minimize(MooreMachine.from_rollouts(synth.data))
    again = ReducedMooreMachine.from_json(reduced.to_json(tmp_path / "reduced.json"))
    assert again == reduced and again.source is None
    assert ReducedMooreMachine.from_json(tmp_path / "reduced.json") == reduced
    assert again.verify(synth.data).ok
    assert "proven minimal" in reduced.summary()
    with pytest.raises(ValueError, match="expected JSON of a ReducedMooreMachine"):
        ReducedMooreMachine.from_json(MooreMachine.from_rollouts(synth.data).to_json())


def test_minimize_refuses_bad_input():
    with pytest.raises(TypeError, match="MooreMachine"):
        minimize("not a machine")


def _outs(refiner, r):
    return [(int(refiner.colour[refiner.obs[t]]), int(refiner.obs[t]), int(refiner.labels[refiner.dst[t]]))
            for t in refiner.out_of[r]]


def test_observation_refinement_only_makes_moves_that_keep_the_cover_closed():
    from torchrl_a2.analysis.minimize.observations import _ObservationRefiner
    eye = lambda k: np.eye(k, dtype=np.int8)  # noqa: E731
    # s -o-> r, r -o-> d, one action; blocks {s} and {r, d}. r may not join s's block: the
    # transition into r would follow it there, and that block on o would lead to two blocks.
    trap = MooreMachine(hidden_codes=eye(3), observation_codes=eye(1), action_codes=eye(1), state_action=[0, 0, 0],
                        state_count=np.ones(3), transition_state=[0, 1], transition_observation=[0, 0],
                        transition_next=[1, 2], transition_count=[1, 1], episode_state_index=[0, 1, 2],
                        episode_observation_index=[0, 0], episode_offsets=[0, 3])
    refiner = _ObservationRefiner(trap, np.array([0, 1, 1]))
    refiner._tables()
    incoming = refiner._incoming(1)
    assert incoming is not None and not refiner._fits(1, 0, incoming, _outs(refiner, 1))
    assert not closed_partition_is_valid(trap, np.array([0, 0, 1]))
    # Every move the refiner allows on sparse random machines keeps the cover closed.
    rng, allowed = np.random.default_rng(1), 0
    for _ in range(150):
        n = int(rng.integers(4, 12))
        mmn = _random_machine(rng, n, int(rng.integers(1, 4)), int(rng.integers(1, 3)), int(rng.integers(2, n + 2)),
                              False)
        for labels in (np.arange(n), rng.integers(0, 3, n) * 10 + mmn.state_action):
            if not closed_partition_is_valid(mmn, labels):
                continue
            _, labels = np.unique(labels, return_inverse=True)
            refiner = _ObservationRefiner(mmn, labels)
            refiner._tables()
            for r in range(n):
                incoming = None if refiner.self_loop[r] else refiner._incoming(r)
                if incoming is None:
                    continue
                for b in refiner.by_action.get(int(mmn.state_action[r]), []):
                    if b != labels[r] and refiner._fits(int(labels[r]), b, incoming, _outs(refiner, r)):
                        moved = labels.copy()
                        moved[r] = b
                        assert closed_partition_is_valid(mmn, moved), (r, b, labels)
                        allowed += 1
    assert allowed > 100


def test_observation_entries_without_integer_keys_are_the_same(monkeypatch):
    """Millions of observations and blocks overflow one int64 key per entry: the sorted-columns path
    gives the same entries (forced here on a small case)."""
    import numpy as np
    import importlib
    observations = importlib.import_module("torchrl_a2.analysis.minimize.observations")
    rng = np.random.default_rng(0)
    t_obs, g_src, g_dst = rng.integers(0, 50, 500), rng.integers(0, 9, 500), rng.integers(0, 9, 500)
    keyed = observations._observation_entries(50, t_obs, g_src, g_dst, 9)
    monkeypatch.setattr(observations, "_MAX_KEY", 0)
    sorted_columns = observations._observation_entries(50, t_obs, g_src, g_dst, 9)
    assert all(np.array_equal(a, b) for a, b in zip(keyed, sorted_columns))


@pytest.mark.parametrize("bad", [0, -5, 2.5, True, "4000000"])
def test_a_clause_budget_that_is_not_a_positive_integer_is_refused(bad):
    from torchrl_a2.explain.extraction import ExtractConfig

    synth = synthetic_machine_data(n_states=4, n_actions=3, n_episodes=4, n_steps=10, seed=0)
    with pytest.raises(ValueError, match="max_clauses must be a positive integer"):
        minimize(MooreMachine.from_rollouts(synth.data), max_clauses=bad)
    with pytest.raises(ValueError, match="extract.minimize_max_clauses must be a positive int"):
        ExtractConfig.from_dict({"minimize_max_clauses": bad})


def test_a_work_budget_binds_at_the_same_point_whatever_the_clock():
    """Counted in operations (merge attempts, SAT conflicts), a budget gives the same machine on a
    fast or a slow machine: a small one binds, the result says so, and a rerun matches it."""
    synth = synthetic_machine_data(n_states=30, n_actions=20, n_symbols=6, n_episodes=40, n_steps=60,
                                   hidden_codes_per_state=80, observation_codes_per_symbol=200, seed=7)
    mmn = MooreMachine.from_rollouts(synth.data)
    full = minimize(mmn, time_limit=600.0)
    assert full.stats["budget_bound"] is None and full.proven_minimal
    assert all(r["operations"] <= r["operation_limit"] and r["bound"] is None for r in full.stats["budget"].values())
    assert full.stats["budget"]["sat"]["operations"] > 5  # the exact stage needed conflicts
    assert full.stats["budget"]["repair"]["operations"] > 100
    runs = [minimize(mmn, time_limit=600.0, work_limit=20) for _ in range(2)]
    assert runs[0] == runs[1] and runs[0].observation_lower_bound == runs[1].observation_lower_bound
    assert runs[0].stats["budget_bound"] == "operations"
    assert runs[0].stats["budget"]["repair"] == {"operations": 21, "operation_limit": 20, "seconds_limit": 600.0,
                                                 "bound": "operations"}
    assert runs[0].verify(synth.data).ok and runs[0].n_states == full.n_states


@pytest.mark.parametrize("bad", [0, -5, 2.5, True, "many"])
def test_work_limit_is_refused_unless_a_positive_integer(bad):
    synth = synthetic_machine_data(n_states=4, n_actions=3, n_symbols=3, n_episodes=5, n_steps=10, seed=1)
    with pytest.raises(ValueError, match="work_limit must be a positive integer"):
        minimize(MooreMachine.from_rollouts(synth.data), work_limit=bad)
