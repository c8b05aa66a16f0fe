"""The reduced machine as a closed-loop TorchRL policy: replay, fallbacks, primer, rollouts."""
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, InitTracker, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_a2.explain.machine_policy import MachinePolicy, action_agreement
from torchrl_a2.analysis.minimize import minimize
from torchrl_a2.analysis.moore import MooreMachine
from torchrl_a2.analysis.synthetic import synthetic_machine_data

torch.set_num_threads(1)

N_EPISODES, N_STEPS = 30, 30


@pytest.fixture(scope="module")
def setup():
    synth = synthetic_machine_data(n_states=6, n_actions=4, n_symbols=4, n_episodes=N_EPISODES, n_steps=N_STEPS,
                                   hidden_codes_per_state=5, observation_codes_per_symbol=5, seed=0)
    reduced = minimize(MooreMachine.from_rollouts(synth.data))
    return synth, reduced


def identity_encoder(obs):
    return obs


def make_policy(setup):
    synth, reduced = setup
    return MachinePolicy(reduced, identity_encoder, synth.decode_action)


class ReplayEnv(EnvBase):
    """A batched env whose observation at step t is a fixed table row: codes[:, t] (the last row repeats).

    Each row is an episode of ``T`` steps, truncated at the end, with partial resets.
    """

    def __init__(self, codes: torch.Tensor):
        n, t, d = codes.shape
        super().__init__(device="cpu", batch_size=torch.Size([n]))
        self.codes = codes.float()
        self.n_steps = t
        self.step_count = torch.zeros(n, dtype=torch.long)
        self.observation_spec = Composite(observation=Unbounded(shape=(n, d)), shape=(n,))
        self.action_spec = Unbounded(shape=(n, 3))
        self.reward_spec = Unbounded(shape=(n, 1))
        flag = Categorical(2, shape=(n, 1), dtype=torch.bool)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=(n,))

    def _observation(self):
        rows = torch.arange(self.batch_size[0])
        return self.codes[rows, self.step_count.clamp(max=self.n_steps - 1)]

    def _reset(self, tensordict=None):
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None:
            self.step_count.zero_()
        else:
            self.step_count[reset.reshape(-1)] = 0
        false = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict(observation=self._observation(), done=false, terminated=false.clone(),
                          truncated=false.clone(), batch_size=self.batch_size)

    def _step(self, tensordict):
        self.step_count += 1
        truncated = (self.step_count >= self.n_steps).unsqueeze(-1)
        reward = -tensordict["action"].norm(dim=-1, keepdim=True)
        return TensorDict(observation=self._observation(), reward=reward, done=truncated.clone(),
                          terminated=torch.zeros_like(truncated), truncated=truncated,
                          batch_size=self.batch_size)

    def _set_seed(self, seed):
        return seed


def test_replays_recorded_episodes_step_by_step(setup):
    synth, reduced = setup
    policy = make_policy(setup)
    assert policy.in_keys == ["observation", "is_init", "machine_state"]
    assert policy.out_keys == ["action", ("next", "machine_state"), "machine_fallback"]
    assert policy.initial_group == 0 == int(reduced.episode_states(0)[0])
    obs = synth.data["observation_code"].float()
    state = None
    for t in range(N_STEPS):
        td = TensorDict(observation=obs[:, t], is_init=torch.full((N_EPISODES, 1), t == 0), batch_size=[N_EPISODES])
        if state is not None:
            td["machine_state"] = state
        policy(td)
        assert torch.equal(td["action"], synth.data["action"][:, t])
        state = td["next", "machine_state"]
        assert state.dtype == torch.long and state.shape == (N_EPISODES,)
        expected = torch.as_tensor(np.stack([reduced.episode_states(e)[t + 1] for e in range(N_EPISODES)]))
        assert torch.equal(state, expected)
    stats = policy.stats()
    assert stats["steps"] == N_EPISODES * N_STEPS
    assert stats["observation_fallbacks"] == stats["transition_fallbacks"] == 0
    assert stats["observation_fallback_fraction"] == 0.0


def test_rollout_in_torchrl_env(setup):
    synth, reduced = setup
    policy = make_policy(setup)
    base = ReplayEnv(synth.data["observation_code"])
    env = TransformedEnv(base, Compose(InitTracker(), policy.make_tensordict_primer()))
    check_env_specs(env)
    spec = env.observation_spec["machine_state"]
    assert spec.shape == (N_EPISODES,) and spec.dtype == torch.long
    reset = env.reset()
    assert (reset["machine_state"] == policy.initial_group).all() and reset["is_init"].all()
    policy.reset_stats()
    rollout = env.rollout(N_STEPS, policy)
    assert rollout.batch_size == (N_EPISODES, N_STEPS)
    assert action_agreement(rollout["action"], synth.data["action"]) == 1.0
    groups = np.stack([reduced.episode_states(e)[1:] for e in range(N_EPISODES)])
    assert torch.equal(rollout["next", "machine_state"], torch.as_tensor(groups))
    # The state read at step t is the one written at step t - 1 (carried by the env).
    assert torch.equal(rollout["machine_state"][:, 1:], rollout["next", "machine_state"][:, :-1])
    assert policy.stats()["steps"] == N_EPISODES * N_STEPS
    assert policy.stats()["transition_fallbacks"] == 0


def test_is_init_and_missing_state_start_in_initial_group(setup):
    synth, reduced = setup
    policy = make_policy(setup)
    obs = synth.data["observation_code"][:4, 0].float()
    other = torch.full((4,), 3, dtype=torch.long)
    is_init = torch.tensor([[True], [False], [True], [False]])
    td = policy(TensorDict(observation=obs, is_init=is_init, machine_state=other, batch_size=[4]))
    x = reduced.observation_group_of(synth.data["observation_code"][:4, 0])
    for i in range(4):
        start = policy.initial_group if is_init[i] else 3
        expected = int(reduced.transition[start, x[i]])
        expected = start if expected < 0 else expected
        assert int(td["next", "machine_state"][i]) == expected
    no_state = policy(TensorDict(observation=obs, batch_size=[4]))  # neither is_init nor machine_state
    assert torch.equal(no_state["next", "machine_state"][[0, 2]], td["next", "machine_state"][[0, 2]])


def test_unseen_observation_codes_fall_back_with_group_fallback(setup):
    synth, reduced = setup
    policy = MachinePolicy(reduced, identity_encoder, synth.decode_action, fallback="group")
    rng = np.random.default_rng(0)
    known = {row.tobytes() for row in reduced.observation_codes}
    unseen = [c for c in rng.integers(-1, 2, size=(20, reduced.observation_codes.shape[1]), dtype=np.int8)
              if c.tobytes() not in known][:8]
    obs = torch.as_tensor(np.stack(unseen)).float()
    td = policy(TensorDict(observation=obs, is_init=torch.ones(len(unseen), 1, dtype=torch.bool),
                           batch_size=[len(unseen)]))
    stats = policy.stats()
    assert stats["observation_fallbacks"] == len(unseen) and stats["steps"] == len(unseen)
    assert stats["observation_fallback_fraction"] == 1.0
    # The nearest code is taken among codes with a recorded transition: no transition fallback.
    assert stats["transition_fallbacks"] == 0
    assert (reduced.transition[policy.initial_group] >= 0).any()
    assert td["action"].shape == (len(unseen), 3)

    # One flipped trit of a recorded code maps to that code's group.
    g0 = policy.initial_group
    reachable = np.flatnonzero(reduced.transition[g0, reduced.observation_group] >= 0)
    code = reduced.observation_codes[reachable[0]].copy()
    code[0] = 1 if code[0] != 1 else 0
    assert code.tobytes() not in known
    policy.reset_stats()
    assert policy.stats()["steps"] == 0
    td = policy(TensorDict(observation=torch.as_tensor(code[None]).float(), is_init=torch.ones(1, 1, dtype=torch.bool),
                           batch_size=[1]))
    assert int(td["next", "machine_state"][0]) == reduced.transition[g0, reduced.observation_group[reachable[0]]]
    assert policy.stats()["observation_fallbacks"] == 1


def test_unrecorded_transition_keeps_the_group_with_group_fallback(setup):
    synth, reduced = setup
    policy = MachinePolicy(reduced, identity_encoder, synth.decode_action, fallback="group")
    groups, obs_groups = np.nonzero(reduced.transition < 0)
    assert len(groups), "the synthetic machine should be incompletely specified"
    g, x = int(groups[0]), int(obs_groups[0])
    raw = np.flatnonzero(reduced.observation_group == x)[0]
    obs = torch.as_tensor(reduced.observation_codes[raw][None]).float()
    td = policy(TensorDict(observation=obs, is_init=torch.zeros(1, 1, dtype=torch.bool),
                           machine_state=torch.tensor([g]), batch_size=[1]))
    assert int(td["next", "machine_state"][0]) == g
    assert policy.transition_fallbacks == 1 and policy.observation_fallbacks == 0
    assert policy.stats()["transition_fallback_fraction"] == 1.0
    expected = synth.decode_action(torch.as_tensor(reduced.action_codes[reduced.group_action[g]]).float())
    assert torch.equal(td["action"][0], expected)


def test_several_initial_groups_pick_the_most_common():
    # Recorded without an initial state, episodes start in the group of their h_0.
    synth = synthetic_machine_data(n_states=6, n_actions=4, n_symbols=4, n_episodes=30, n_steps=10,
                                   hidden_codes_per_state=5, observation_codes_per_symbol=5, initial_state=False,
                                   seed=2)
    reduced = minimize(MooreMachine.from_rollouts(synth.data))
    first = np.array([reduced.episode_states(e)[0] for e in range(reduced.n_episodes)])
    assert len(reduced.initial_groups) > 1
    policy = MachinePolicy(reduced, identity_encoder, synth.decode_action)
    counts = np.bincount(first)
    assert policy.initial_group == int(np.argmax(counts)) and counts[policy.initial_group] == counts.max()


def test_bad_inputs(setup):
    synth, reduced = setup
    policy = make_policy(setup)
    obs = synth.data["observation_code"][:2, 0].float()
    with pytest.raises(ValueError, match="outside 0.."):
        policy(TensorDict(observation=obs, machine_state=torch.tensor([0, 99]), batch_size=[2]))
    with pytest.raises(ValueError, match="codes of width"):
        policy(TensorDict(observation=obs[:, :5], batch_size=[2]))
    with pytest.raises(ValueError, match="ternary"):
        policy(TensorDict(observation=obs * 3, batch_size=[2]))
    with pytest.raises(TypeError, match="ReducedMooreMachine"):
        MachinePolicy(reduced.source, identity_encoder, synth.decode_action)


def test_action_agreement():
    a = torch.tensor([[2.0, 0.0, 0.0], [2.0, -2.0, 0.0], [0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    b = torch.tensor([[2.0, 0.0, 0.0], [2.0, 2.0, 0.0], [0.0, 0.0, 0.01], [1.0, 1.0, 1.0]])
    assert action_agreement(a, b) == 0.5
    assert action_agreement(a, b, atol=0.05) == 0.75
    assert action_agreement(a.numpy(), b.numpy(), mask=torch.tensor([True, False, False, True])) == 1.0
    assert action_agreement(a[None], b[None]) == 0.5
    with pytest.raises(ValueError, match="shapes differ"):
        action_agreement(a, b[:2])
    with pytest.raises(ValueError, match="no steps"):
        action_agreement(a, b, mask=torch.zeros(4, dtype=torch.bool))


def test_observation_width_and_nan_refused(setup):
    synth, reduced = setup
    width = synth.data["observation_code"].shape[-1]
    policy = MachinePolicy(reduced, identity_encoder, synth.decode_action, observation_width=width)
    is_init = torch.ones(2, 1, dtype=torch.bool)
    with pytest.raises(ValueError, match=rf"'observation' must have width {width}.*\[2, {width + 1}\]"):
        policy(TensorDict(observation=torch.zeros(2, width + 1), is_init=is_init, batch_size=[2]))
    bad = torch.zeros(2, width)
    bad[1, 0] = float("nan")
    with pytest.raises(ValueError, match="'observation' holds NaN"):
        policy(TensorDict(observation=bad, is_init=is_init, batch_size=[2]))


def test_decoded_value_fallback_picks_nearest_decoded_code(setup):
    synth, reduced = setup
    known = reduced.observation_index.codes
    # A decoder under which the recorded code known[3] is the nearest to an unseen code of all zeros... by fiat:
    target = torch.as_tensor(known[3], dtype=torch.float32)

    def decode(code):
        code = torch.as_tensor(code, dtype=torch.float32)
        unseen = (code == 0).all(-1, keepdim=True)
        far = code + 10.0
        return torch.where(unseen, target.expand_as(code), torch.where((code == target).all(-1, keepdim=True), target, far))

    if (known == 0).all(1).any():
        pytest.skip("the all-zero code was recorded")
    policy = MachinePolicy(reduced, identity_encoder, synth.decode_action, observation_decoder=decode,
                           fallback="group")
    td = TensorDict(observation=torch.zeros(1, known.shape[1]), is_init=torch.ones(1, 1, dtype=torch.bool),
                    batch_size=[1])
    policy(td)
    assert policy.stats()["observation_fallbacks"] == 1
    # the same step taken with the code it fell back to gives the same next group
    ref = MachinePolicy(reduced, identity_encoder, synth.decode_action, fallback="group")
    td_ref = TensorDict(observation=target[None], is_init=torch.ones(1, 1, dtype=torch.bool), batch_size=[1])
    if reduced.transition[ref.initial_group, reduced.observation_group[reduced.observation_index.lookup(known[3:4])[0]]] >= 0:
        assert torch.equal(ref(td_ref)["next", "machine_state"], td["next", "machine_state"])


def test_from_quantized_refuses_other_code_widths(setup):
    from torchrl_a2.modules import action_quantizer, observation_quantizer
    from torchrl_a2.modules import DOBNet, DOBNetConfig
    from torchrl_a2.modules.quantized import QuantizedDOBNet

    synth, reduced = setup
    width = reduced.observation_index.width
    net = DOBNet(DOBNetConfig(hidden_size=4, head_cells=(4,)))
    qnet = QuantizedDOBNet(net, observation_quantizer(code_width=width + 2, seed=0),
                           action_quantizer(code_width=reduced.action_codes.shape[1], seed=0))
    with pytest.raises(ValueError, match=rf"observation codes have width {width} but .* width {width + 2}"):
        MachinePolicy.from_quantized(reduced, qnet)


def test_decoded_fallback_equals_the_exhaustive_search(setup):
    synth, reduced = setup
    width = reduced.observation_index.width
    weights = torch.randn(width, 3, generator=torch.Generator().manual_seed(0))
    policy = MachinePolicy(reduced, identity_encoder, synth.decode_action, observation_decoder=lambda c: c @ weights)
    rng = np.random.default_rng(1)
    codes = rng.integers(-1, 2, (200, width)).astype(np.int8)
    groups = rng.integers(0, reduced.n_states, 200)
    fast = policy._nearest_decoded(codes, groups)
    known = (torch.as_tensor(reduced.observation_index.codes, dtype=torch.float32) @ weights).double().numpy()
    query = (torch.as_tensor(codes, dtype=torch.float32) @ weights).double().numpy()
    dist = ((query[:, None] - known[None]) ** 2).sum(-1)
    allowed = (reduced.transition[groups] >= 0)[:, reduced.observation_group]
    best = np.where(allowed, dist, np.inf).min(1)
    none = ~allowed.any(1)
    best[none] = dist[none].min(1)
    np.testing.assert_allclose(dist[np.arange(200), fast], best)
    assert allowed[np.arange(200), fast][~none].all()


def _recorded_from(reduced, group):
    lo, hi = reduced.recorded_offsets[group], reduced.recorded_offsets[group + 1]
    return reduced.recorded_observations[lo:hi]


def test_recorded_pairs_are_the_raw_transitions(setup):
    synth, reduced = setup
    raw = reduced.source
    pairs = {(int(reduced.state_group[s]), int(o)) for s, o in zip(raw.transition_state, raw.transition_observation)}
    stored = {(g, int(o)) for g in range(reduced.n_states) for o in _recorded_from(reduced, g)}
    assert stored == pairs
    # each recorded pair has its transition in the group table (the closure of the cover)
    assert all(reduced.transition[g, reduced.observation_group[o]] >= 0 for g, o in pairs)


def test_recorded_fallback_follows_the_nearest_code_recorded_from_the_group(setup):
    synth, reduced = setup
    width = reduced.observation_index.width
    weights = torch.randn(width, 3, generator=torch.Generator().manual_seed(0))
    decode = lambda c: torch.as_tensor(c, dtype=torch.float32) @ weights
    for decoder in (None, decode):
        policy = MachinePolicy(reduced, identity_encoder, synth.decode_action, observation_decoder=decoder)
        assert policy.fallback == "recorded"
        rng = np.random.default_rng(2)
        codes = rng.integers(-1, 2, (300, width)).astype(np.int8)
        codes[:200] = reduced.observation_codes[rng.integers(0, len(reduced.observation_codes), 200)]  # recorded
        groups = rng.integers(0, reduced.n_states, 300)
        td = policy(TensorDict(observation=torch.as_tensor(codes).float(), is_init=torch.zeros(300, 1, dtype=torch.bool),
                               machine_state=torch.as_tensor(groups), batch_size=[300]))
        nxt = td["next", "machine_state"].numpy()
        raw = reduced.observation_index.lookup(codes)
        n_unknown = n_unrecorded = n_exact = 0
        for row in range(300):
            g, rec = groups[row], _recorded_from(reduced, groups[row])
            if raw[row] >= 0 and raw[row] in rec:
                assert nxt[row] == reduced.transition[g, reduced.observation_group[raw[row]]]
                n_exact += 1
                continue
            n_unknown += raw[row] < 0
            n_unrecorded += raw[row] >= 0
            if len(rec) == 0:
                assert nxt[row] == g
                continue
            if decoder is None:
                dist = np.abs(reduced.observation_codes[rec].astype(int) - codes[row].astype(int)).sum(1)
            else:
                dist = ((decode(reduced.observation_codes[rec]) - decode(codes[row:row + 1])) ** 2).sum(1).numpy()
            # the step followed one of the nearest recorded codes' transitions
            targets = {int(reduced.transition[g, reduced.observation_group[o]]) for o in rec[np.isclose(dist, dist.min())]}
            assert int(nxt[row]) in targets
        assert policy.observation_fallbacks == n_unknown and policy.transition_fallbacks == n_unrecorded
        assert n_unknown > 0 and n_unrecorded > 0 and n_exact > 0


def test_recorded_fallback_survives_json_and_older_files_use_group_tables(setup, tmp_path):
    from torchrl_a2.analysis.reduced import ReducedMooreMachine

    synth, reduced = setup
    back = ReducedMooreMachine.from_json(reduced.to_json())
    np.testing.assert_array_equal(back.recorded_offsets, reduced.recorded_offsets)
    np.testing.assert_array_equal(back.recorded_observations, reduced.recorded_observations)
    d = reduced.to_dict()
    del d["recorded_observations"]  # a reduced.json of an older version
    old = ReducedMooreMachine.from_dict(d)
    assert MachinePolicy(old, identity_encoder, synth.decode_action).fallback == "group"
    with pytest.raises(ValueError, match="fallback='recorded' needs the codes recorded from each group"):
        MachinePolicy(old, identity_encoder, synth.decode_action, fallback="recorded")
    with pytest.raises(ValueError, match="fallback must be 'recorded' or 'group'"):
        MachinePolicy(reduced, identity_encoder, synth.decode_action, fallback="nearest")


def test_nearest_code_fallback_survives_flush_to_zero(flush_to_zero):
    """Both nearest-code fallbacks run with denormals flushed to zero; with SciPy's k-d tree such a
    process died of SIGSEGV (exit 139)."""
    synth = synthetic_machine_data(n_states=6, n_actions=4, n_symbols=8, n_episodes=60, n_steps=40,
                                   hidden_codes_per_state=5, observation_codes_per_symbol=20, observation_width=16,
                                   seed=0)
    reduced = minimize(MooreMachine.from_rollouts(synth.data))
    unseen = torch.as_tensor(np.random.default_rng(0).integers(-1, 2, size=(64, 16)), dtype=torch.float32)
    for fallback in ("recorded", "group"):  # 0/1 coordinates: thermometer codes, and a 0/1 decoder
        decoder = None if fallback == "recorded" else (lambda c: (c > 0).float())
        policy = MachinePolicy(reduced, lambda o: o, synth.decode_action, observation_decoder=decoder,
                               fallback=fallback)
        td = policy(TensorDict(observation=unseen, is_init=torch.ones(64, 1, dtype=torch.bool), batch_size=[64]))
        policy(TensorDict(observation=unseen.flip(0), machine_state=td["next", "machine_state"],
                          is_init=torch.zeros(64, 1, dtype=torch.bool), batch_size=[64]))
        assert policy.stats()["observation_fallbacks"] > 0, policy.stats()


def test_nearest_rows_is_the_exhaustive_argmin():
    from torchrl_a2.explain.machine_policy import nearest_rows

    rng = np.random.default_rng(1)
    points, query = rng.normal(size=(300, 5)), rng.normal(size=(50, 5))
    allowed = rng.random((50, 300)) < 0.3
    allowed[:, 0] = True
    expect = np.where(allowed, ((query[:, None] - points[None]) ** 2).sum(-1), np.inf).argmin(1)
    assert np.array_equal(nearest_rows(query, points, allowed, block=1000), expect)
    assert np.array_equal(nearest_rows(points[:7], points), np.arange(7))
    with pytest.raises(ValueError, match="no points"):
        nearest_rows(query, points[:0])
