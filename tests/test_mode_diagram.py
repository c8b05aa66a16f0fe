"""The readable mode diagram (issue 29, item 3): guards recovered from planted machines, prediction,
round trips, and the DOT and matplotlib drawings."""
import json

import numpy as np
import pytest

from torchrl_a2.analysis.modes import CYCLE_COLOR, GuardTree, ModeDiagram, dwell_counts

NAMES, UNITS = ["q", "v"], ["m", "m/s"]
LAWS = {0: "-2 N", 1: "u = -1.6 q - 3.0 v", 2: "+2 N"}


def threshold_machine(episodes: int, seed: int, steps: int = 50):
    """Mode 0 -> 1 when v >= 0.5 m/s, 1 -> 0 when q < -0.25 m; features i.i.d. uniform in [-1, 1]."""
    x = np.random.default_rng(seed).uniform(-1, 1, (episodes, steps, 2))
    modes = np.zeros((episodes, steps), dtype=np.int64)
    for t in range(1, steps):
        up, down = x[:, t, 1] >= 0.5, x[:, t, 0] < -0.25
        modes[:, t] = np.where(modes[:, t - 1] == 0, up, ~down).astype(np.int64)
    return modes, x


def dwell_machine(episodes: int, seed: int, steps: int = 60, stays=(4, 6, 3)):
    """Modes 0 -> 1 -> 2 -> 0 after exactly 4, 6 and 3 steps; features are noise. Key states: one per
    (mode, dwell 1 or 2 or more), as a key machine that counts its dwell would have."""
    period = np.concatenate([np.full(n, m) for m, n in enumerate(stays)])
    modes = np.tile(np.resize(period, steps), (episodes, 1)).astype(np.int64)
    keys = 3 * modes + np.minimum(dwell_counts(modes), 2) - 1
    return modes, np.random.default_rng(seed).normal(size=(episodes, steps, 2)), keys


@pytest.fixture(scope="module")
def threshold_diagram():
    modes, x = threshold_machine(40, seed=0)
    return ModeDiagram.fit(modes, x, NAMES, UNITS, dt=0.05, laws=LAWS, mode_names=["saturated low", "linear"])


@pytest.fixture(scope="module")
def dwell_diagram():
    modes, x, keys = dwell_machine(30, seed=1)
    return ModeDiagram.fit(modes, x, NAMES, UNITS, dt=0.05, key_states=keys, laws=LAWS)


def test_dwell_counts_restart_on_each_switch():
    assert dwell_counts(np.array([[2, 2, 2, 1, 0, 0]])).tolist() == [[1, 2, 3, 1, 1, 2]]


def test_guard_tree_recovers_a_two_level_rule():
    x = np.random.default_rng(3).uniform(-1, 1, (4000, 2))
    y = ((x[:, 0] >= 0.3) & (x[:, 1] < -0.2)).astype(int)
    tree = GuardTree.fit(x, y, default=0, min_leaf=5)
    assert (tree.predict(x) == y).all()
    [(conds, leaf)] = [(c, leaf) for c, leaf in tree.paths() if leaf["mode"] == 1]
    assert sorted(conds) == [(0, ">=", 0.3), (1, "<", -0.2)]


def test_threshold_guards_are_recovered_in_units(threshold_diagram):
    guards = {(e.source, e.target): e.guard for e in threshold_diagram.edges}
    assert guards == {(0, 1): "v >= 0.5 m/s", (1, 0): "q < -0.25 m"}
    assert threshold_diagram.trees[0].root["threshold"] == 0.5
    assert threshold_diagram.coverage == 1.0 and threshold_diagram.modes == [0, 1]


def test_threshold_diagram_predicts_held_out_episodes(threshold_diagram):
    modes, x = threshold_machine(20, seed=7)
    assert (threshold_diagram.predict(modes[:, 0], x) == modes).all()
    agreement = threshold_diagram.agreement(modes, x)
    assert agreement["one_step"] == agreement["free_running"] == agreement["switch_recall"] == 1.0
    assert agreement["persistence"] < 0.9 and agreement["steps"] == 20 * 49


def test_dwell_guards_and_dwell_ranges(dwell_diagram):
    guards = {(e.source, e.target): e.guard for e in dwell_diagram.edges}
    assert guards == {(0, 1): "after 4 steps (0.2 s)", (1, 2): "after 6 steps (0.3 s)",
                      (2, 0): "after 3 steps (0.15 s)"}
    node = dwell_diagram.node(1)
    assert node.dwell == [6, 6, 6, 6] and node.law == LAWS[1]
    assert node.dwell_text(0.05).startswith("dwell 6-6 steps (0.3-0.3 s)")
    assert [k for k, _ in dwell_diagram.node(0).key_states] == [0, 1]  # dwell 1 and dwell >= 2, merged
    modes, x, _ = dwell_machine(10, seed=9)
    assert (dwell_diagram.predict(modes[:, 0], x) == modes).all()
    assert dwell_diagram.agreement(modes, x)["free_running"] == 1.0


def test_round_trip_through_json(dwell_diagram, tmp_path):
    data = json.loads(json.dumps(dwell_diagram.to_dict()))
    again = ModeDiagram.from_dict(data)
    assert again.to_dict() == dwell_diagram.to_dict()
    modes, x, _ = dwell_machine(5, seed=2)
    assert (again.predict(modes[:, 0], x) == dwell_diagram.predict(modes[:, 0], x)).all()
    loaded = ModeDiagram.load(dwell_diagram.save(tmp_path / "modes.json"))
    assert loaded.to_dict() == dwell_diagram.to_dict() and loaded.coverage == 1.0
    with pytest.raises(ValueError, match="not a mode diagram"):
        ModeDiagram.from_dict({**data, "kind": "kmmn"})
    with pytest.raises(ValueError, match="lacks the fields"):
        ModeDiagram.from_dict({k: v for k, v in data.items() if k != "trees"})
    broken = json.loads(json.dumps(data))
    broken["trees"]["0"] = {"feature": 9, "threshold": 1.0, "below": {"mode": 0}, "above": {"mode": 1}}
    with pytest.raises(ValueError, match="feature in"):
        ModeDiagram.from_dict(broken)


def test_dot_names_units_laws_and_draws_the_cycle_red(dwell_diagram, threshold_diagram):
    dot = dwell_diagram.to_dot(title="x axis", cycle=[0, 1, 2])
    text = dot.to_string()
    assert "after 4 steps (0.2 s)" in text and "-2 N" in text and "merges K0, K1" in text
    assert "dwell 4-4 steps (0.2-0.2 s)" in text and "share 33.3% of steps" in text
    edges = {(e.get_source(), e.get_destination()): e for e in dot.get_edges()}
    assert set(edges) == {("m0", "m1"), ("m1", "m2"), ("m2", "m0")}
    assert all(e.get("color") == CYCLE_COLOR and float(e.get("penwidth")) == 3 for e in edges.values())
    caption = dwell_diagram.caption([0, 1, 2])
    assert "mode 0 -> mode 1 -> mode 2 -> mode 0 is drawn in red (edges of width 3)" in caption
    assert "K0, K1" in caption and "covering 100.0%" in caption
    plain = threshold_diagram.to_dot()
    assert "v >= 0.5 m/s" in plain.to_string() and "q < -0.25 m" in plain.to_string()
    assert all(e.get("color") == "black" for e in plain.get_edges())
    assert threshold_diagram.caption().endswith("No cycle found.")


def test_cycle_must_follow_drawn_modes(dwell_diagram):
    with pytest.raises(ValueError, match="cycle must list"):
        dwell_diagram.to_dot(cycle=[0, 0, 1])
    with pytest.raises(ValueError, match="cycle must list"):
        dwell_diagram.caption([0, 5])
    dot = dwell_diagram.to_dot(cycle=[0, 2])  # 0 -> 2 never observed: drawn, dashed and said so
    unseen = [e for e in dot.get_edges() if (e.get_source(), e.get_destination()) == ("m0", "m2")]
    assert len(unseen) == 1 and unseen[0].get("style") == "dashed" and "not observed" in unseen[0].get("label")


def test_matplotlib_drawing_without_graphviz(threshold_diagram, tmp_path):
    path = tmp_path / "modes.png"
    fig = threshold_diagram.plot(path, title="x axis", cycle=[0, 1])
    assert path.stat().st_size > 10_000
    texts = " ".join(t.get_text() for t in fig.axes[0].texts)
    assert "v >= 0.5 m/s" in texts and "-2 N" in texts and "saturated low" in texts
    legend = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert any("cycle saturated low -> linear" in t for t in legend)
    assert fig.get_suptitle() == "x axis"
    assert any("drawn in red" in t.get_text() for t in fig.texts)  # the caption


def test_five_modes_drawn_on_a_circle(tmp_path):
    modes, x, _ = dwell_machine(10, seed=8, stays=(2, 3, 2, 3, 4))
    diagram = ModeDiagram.fit(modes, x, NAMES, UNITS, dt=0.1)
    assert diagram.modes == [0, 1, 2, 3, 4] and len(diagram.edges) == 5
    fig = diagram.plot(tmp_path / "five.svg", cycle=[0, 1, 2, 3, 4])
    assert (tmp_path / "five.svg").read_text().count("after") >= 5
    assert "after 4 steps (0.4 s)" in " ".join(t.get_text() for t in fig.axes[0].texts)


def test_max_nodes_leaves_out_the_rarest_mode_and_says_so():
    modes, x = threshold_machine(30, seed=4)
    modes[:, 10:13] = np.where(modes[:, 9:10] == 0, 3, modes[:, 10:13])  # a rare mode 3, after mode 0
    diagram = ModeDiagram.fit(modes, x, NAMES, UNITS, dt=0.05, max_nodes=2)
    share3 = float((modes == 3).mean())
    assert diagram.modes == [0, 1] and diagram.coverage == pytest.approx(1 - share3)
    assert 3 not in diagram.predict(modes[:, 0], x)
    start3 = modes.copy()
    start3[0, :3] = 3  # an episode that starts in the mode not drawn: never predicted, counted as missed
    assert (diagram.predict(start3[:, 0], x)[0] == -1).all()
    assert diagram.agreement(start3, x)["free_running"] < diagram.agreement(modes, x)["free_running"]
    assert f"covering {100 * (1 - share3):.1f}%" in diagram.caption()


def test_rare_switch_without_guard_is_dashed():
    modes, x = threshold_machine(30, seed=5)
    modes[0, 20:] = 2  # one switch into mode 2, never predicted
    diagram = ModeDiagram.fit(modes, x, NAMES, UNITS, dt=0.05)
    [rare] = [e for e in diagram.edges if e.target == 2]
    assert rare.guard is None and rare.count == 1
    [edge] = [e for e in diagram.to_dot().get_edges() if e.get_destination() == "m2"]
    assert edge.get("style") == "dashed" and "no guard learned" in edge.get("label")
    assert "dashed grey edges are switches that no guard predicts" in diagram.caption()


def test_dwell_false_guards_read_features_only():
    modes, x, _ = dwell_machine(20, seed=6)
    diagram = ModeDiagram.fit(modes, x, NAMES, UNITS, dt=0.05, dwell=False)
    split_on = {j for tree in diagram.trees.values() for conds, _ in tree.paths() for j, _, _ in conds}
    assert split_on <= {0, 1} and all(e.guard is None or "steps" not in e.guard for e in diagram.edges)


def test_bad_inputs_are_refused():
    modes, x = threshold_machine(4, seed=0, steps=10)
    with pytest.raises(ValueError, match="features must be"):
        ModeDiagram.fit(modes, x[:, :5], NAMES, UNITS, dt=0.05)
    with pytest.raises(ValueError, match="NaN"):
        ModeDiagram.fit(modes, np.where(x > 0.9, np.nan, x), NAMES, UNITS, dt=0.05)
    with pytest.raises(ValueError, match="feature_units"):
        ModeDiagram.fit(modes, x, NAMES, ["m"], dt=0.05)
    with pytest.raises(ValueError, match="int array"):
        ModeDiagram.fit(modes.astype(float), x, NAMES, UNITS, dt=0.05)
    with pytest.raises(ValueError, match="max_nodes"):
        ModeDiagram.fit(modes, x, NAMES, UNITS, dt=0.05, max_nodes=0)


@pytest.mark.slow
def test_dobnet_modes_on_held_out_episodes():
    """The shipped DOB-net: the guards on the linear law's output predict held-out mode sequences."""
    import torch
    from torchrl_a2.controllers.hybrid import AXIS_MODES, axis_modes, hybrid_features
    from torchrl_a2.evaluation import evaluate
    from torchrl_a2.core.pretrained import load_pretrained

    td = evaluate(load_pretrained("dobnet").policy, episodes=100, seed=5, return_trajectories=True).rollout
    action = td["action"].clamp(-2, 2)
    per_axis = lambda t: t.movedim(2, 1).flatten(0, 1).numpy()  # noqa: E731 - [E, T, 3, ...] -> [3E, T, ...]
    modes, feats, act = (per_axis(t) for t in (axis_modes(action), hybrid_features(td["observation"],
                                                                                    td["prev_action"]), action))
    fit, held = slice(0, 180), slice(180, 300)  # axis-episodes of episodes 0-59 and 60-99
    lin = modes[fit] == 1
    law = np.linalg.lstsq(np.c_[feats[fit][lin], np.ones(lin.sum())], act[fit][lin], rcond=None)[0]
    u_lin = (feats @ law[:4] + law[4])[..., None]
    diagram = ModeDiagram.fit(modes[fit], u_lin[fit], ["u_lin"], ["N"], dt=0.05, mode_names=AXIS_MODES, dwell=False)
    agreement = diagram.agreement(modes[held], u_lin[held])
    assert len(diagram.nodes) == 3 and diagram.coverage == 1.0
    assert agreement["free_running"] > 0.75 and agreement["one_step"] > agreement["persistence"]
    assert torch.get_num_threads() == 1
